"""The MAVLink link: UDP transport, MAVLink 2 framing, signing gate, telemetry log.

pymavlink is kept behind this module (dialect chosen explicitly: ``common``).
Incoming datagrams are split into packets here, and when signing is on each
packet is verified *before* pymavlink sees it: the signature first, then the
timestamp against the stream's last one, and only a packet that passes both
updates any state. (pymavlink 2.4.50 records a packet's timestamp before it
checks the signature, so a forged packet could advance a stream's clock.)

Malformed input is counted by category and dropped; nothing raises into the
caller.
"""

from __future__ import annotations

import hashlib
import select
import socket
import struct
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Any, BinaryIO

from pymavlink.dialects.v20 import common as mavlink

STX_V2, STX_V1 = 0xFD, 0xFE
SIGNED_FLAG = 0x01
SIGNATURE_LEN = 13
#: 2015-01-01T00:00:00Z, MAVLink's signing epoch.
SIGNING_EPOCH_S = 1420070400

MAV_DROP_CATEGORIES = (
    "garbage",
    "truncated",
    "bad_crc",
    "unknown_message",
    "unsigned",
    "bad_signature",
    "replay",
)


class MavError(ValueError):
    """Invalid link configuration (URL, key file)."""


def parse_url(url: str) -> tuple[str, str, int]:
    """``udpout:HOST:PORT`` (send to a ground station) or ``udpin:HOST:PORT`` (listen;
    port 0 picks a free one)."""
    try:
        kind, host, port_s = url.split(":")
        port = int(port_s)
    except ValueError as exc:
        raise MavError(
            f"mavlink url {url!r}: expected udpin:HOST:PORT or udpout:HOST:PORT"
        ) from exc
    if kind not in ("udpin", "udpout") or not 0 <= port < 65536 or (kind == "udpout" and port == 0):
        raise MavError(f"mavlink url {url!r}: expected udpin:HOST:PORT or udpout:HOST:PORT")
    return kind, host, port


def load_key(path: str | Path) -> bytes:
    """A 32-byte signing key: the file holds 64 hex digits or 32 raw bytes."""
    raw = Path(path).read_bytes()
    text = raw.strip()
    try:
        key = bytes.fromhex(text.decode("ascii"))
    except (UnicodeDecodeError, ValueError):
        key = raw
    if len(key) != 32:
        raise MavError(f"signing key {path}: must be 32 bytes (or 64 hex digits)")
    return key


def signing_timestamp(now_s: float | None = None) -> int:
    """MAVLink 2 signing time: 10 us units since 2015-01-01."""
    t = time.time() if now_s is None else now_s
    return int(max(0.0, t - SIGNING_EPOCH_S) * 100_000)


def split_packets(buf: bytes) -> tuple[list[bytes], Counter[str]]:
    """The MAVLink packets in ``buf`` (v1 or v2), and what was skipped."""
    out: list[bytes] = []
    bad: Counter[str] = Counter()
    i, n = 0, len(buf)
    while i < n:
        b = buf[i]
        if b == STX_V2:
            if i + 10 > n:
                bad["truncated"] += 1
                break
            plen, incompat = buf[i + 1], buf[i + 2]
            total = 10 + plen + 2 + (SIGNATURE_LEN if incompat & SIGNED_FLAG else 0)
        elif b == STX_V1:
            if i + 6 > n:
                bad["truncated"] += 1
                break
            total = 6 + buf[i + 1] + 2
        else:
            j = i + 1
            while j < n and buf[j] not in (STX_V1, STX_V2):
                j += 1
            bad["garbage"] += 1
            i = j
            continue
        if i + total > n:
            bad["truncated"] += 1
            break
        out.append(bytes(buf[i : i + total]))
        i += total
    return out, bad


@dataclass(slots=True)
class _Writer:
    """The file-like pymavlink sends through: to the socket and the tlog."""

    link: MavLink

    def write(self, buf: bytes) -> None:
        self.link._transmit(bytes(buf))


class MavLink:
    """One MAVLink 2 endpoint over UDP.

    ``udpout:HOST:PORT`` sends to the ground station there (and hears its
    replies on the same socket); ``udpin:HOST:PORT`` listens there and replies
    to whoever spoke last. ``key`` turns signing on: outgoing packets are
    signed and unsigned or badly signed incoming packets are refused.
    """

    def __init__(
        self,
        url: str,
        *,
        system_id: int = 1,
        component_id: int = 1,
        key: bytes | None = None,
        link_id: int = 0,
        tlog: str | Path | None = None,
    ) -> None:
        kind, host, port = parse_url(url)
        self.kind = kind
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setblocking(False)
        if kind == "udpout":
            self.remote: tuple[str, int] | None = (host, port)
            self.sock.bind((host if host.startswith("127.") else "0.0.0.0", 0))
        else:
            self.remote = None
            self.sock.bind((host, port))
        self.tx = mavlink.MAVLink(_Writer(self), srcSystem=system_id, srcComponent=component_id)
        self.rx = mavlink.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
        self.rx.robust_parsing = True
        self.key = key
        if key is not None:
            self.tx.signing.secret_key = key
            self.tx.signing.sign_outgoing = True
            self.tx.signing.link_id = link_id
            self.tx.signing.timestamp = signing_timestamp()
        self.stream_timestamps: dict[tuple[int, int, int], int] = {}
        self.drops: Counter[str] = Counter()
        self.received: Counter[str] = Counter()
        self.sent: Counter[str] = Counter()
        self.on_message: Any = None  # called with ("in"|"out", message) off the control path
        self._tlog: BinaryIO | None = None
        if tlog is not None:
            Path(tlog).parent.mkdir(parents=True, exist_ok=True)
            self._tlog = open(tlog, "ab")

    @property
    def local_port(self) -> int:
        return int(self.sock.getsockname()[1])

    # --- out
    def _transmit(self, buf: bytes) -> None:
        if self.remote is None:
            return
        try:
            self.sock.sendto(buf, self.remote)
        except OSError:
            self.drops["send_error"] += 1
            return
        self._log(buf)

    def send(self, msg: Any) -> None:
        """Pack (and sign) ``msg`` and send it."""
        self.tx.send(msg)
        self.sent[msg.get_type()] += 1
        if self.on_message is not None:
            self.on_message("out", msg)

    def _log(self, buf: bytes) -> None:
        if self._tlog is not None:
            usec = int(time.time() * 1e6) & ~3
            self._tlog.write(struct.pack(">Q", usec) + buf)

    # --- in
    def _verify(self, pkt: bytes) -> bool:
        """The signing gate: True if the packet may be handed to the parser."""
        if self.key is None:
            return True
        if pkt[0] != STX_V2 or not pkt[2] & SIGNED_FLAG:
            self.drops["unsigned"] += 1
            return False
        sig = pkt[-6:]
        if hashlib.sha256(self.key + pkt[:-6]).digest()[:6] != sig:
            self.drops["bad_signature"] += 1
            return False
        link_id = pkt[-13]
        tlow, thigh = struct.unpack("<IH", pkt[-12:-6])
        ts = tlow + (thigh << 32)
        stream = (link_id, pkt[5], pkt[6])
        last = self.stream_timestamps.get(stream)
        if last is not None and ts <= last:
            self.drops["replay"] += 1
            return False
        if last is None and ts + 6_000_000 < signing_timestamp():
            self.drops["replay"] += 1  # a new stream more than a minute in the past
            return False
        self.stream_timestamps[stream] = ts
        return True

    def _parse(self, pkt: bytes) -> Any | None:
        try:
            msg = self.rx.parse_char(bytearray(pkt))
        except Exception:  # pymavlink raises assorted errors on hostile bytes
            self.drops["bad_crc"] += 1
            return None
        if msg is None:
            self.drops["truncated"] += 1
            return None
        if msg.get_type() == "BAD_DATA":
            reason = str(getattr(msg, "reason", ""))
            self.drops["unknown_message" if "unknown" in reason.lower() else "bad_crc"] += 1
            return None
        return msg

    def poll(self) -> list[Any]:
        """Every message that arrived since the last poll (never raises on bad input)."""
        out: list[Any] = []
        while True:
            try:
                data, addr = self.sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                self.drops["receive_error"] += 1
                break
            packets, bad = split_packets(data)
            self.drops.update(bad)
            for pkt in packets:
                if not self._verify(pkt):
                    continue
                msg = self._parse(pkt)
                if msg is None:
                    continue
                if self.kind == "udpin":
                    self.remote = addr  # reply to whoever spoke last
                self._log(pkt)
                self.received[msg.get_type()] += 1
                if self.on_message is not None:
                    self.on_message("in", msg)
                out.append(msg)
        return out

    def wait(self, timeout_s: float) -> list[Any]:
        """Poll until something arrives or ``timeout_s`` passes."""
        end = time.monotonic() + timeout_s
        while True:
            msgs = self.poll()
            remaining = end - time.monotonic()
            if msgs or remaining <= 0:
                return msgs
            select.select([self.sock], [], [], remaining)

    def readable(self, timeout_s: float) -> bool:
        """Block until a datagram is waiting (without reading it) or ``timeout_s`` passes."""
        r, _, _ = select.select([self.sock], [], [], max(0.0, timeout_s))
        return bool(r)

    def close(self) -> None:
        self.sock.close()
        if self._tlog is not None:
            self._tlog.close()
            self._tlog = None
