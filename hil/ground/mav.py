"""The MAVLink link: UDP or serial transport, MAVLink 2 framing, signing gate, telemetry log.

pymavlink is kept behind this module (dialect chosen explicitly: ``all``, which is
``common`` plus the messages still in development there, among them the standard-mode
messages AVAILABLE_MODES, CURRENT_MODE and AVAILABLE_MODES_MONITOR; on the wire the common
messages are the same).
Incoming datagrams are split into packets here, and when signing is on each
packet is verified *before* pymavlink sees it: the signature first, then the
timestamp against the stream's last one, and only a packet that passes both
updates any state. (pymavlink 2.4.50 records a packet's timestamp before it
checks the signature, so a forged packet could advance a stream's clock.) The
timestamps' rules, own and incoming, are :mod:`hil.ground.signing`'s; this module
keeps their state in ``timestamp_file``.

Malformed input is counted by category and dropped; nothing raises into the
caller.
"""

from __future__ import annotations

import contextlib
import hashlib
import math
import os
import select
import socket
import struct
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, BinaryIO

from pymavlink.dialects.v20 import all as mavlink

from hil.atomic import write_atomic
from hil.ground import signing
from hil.ground.signing import SIGNING_EPOCH_S, SavedState, SigningClock
from hil.mavurl import BAUD_RATES, URL_FORMS, MavError, parse_url

__all__ = [
    "BAUD_RATES",
    "SIGNING_EPOCH_S",
    "URL_FORMS",
    "MavError",
    "MavLink",
    "check_key_private",
    "load_key",
    "parse_url",
]

STX_V2, STX_V1 = 0xFD, 0xFE
SIGNED_FLAG = 0x01
SIGNATURE_LEN = 13
#: How often the signing state is persisted while packets are sent (s, monotonic).
TIMESTAMP_SAVE_PERIOD_S = signing.SAVE_PERIOD_S

MAV_DROP_CATEGORIES = (
    "garbage",
    "truncated",
    "bad_crc",
    "unknown_incompat_flag",  # MAVLink 2: a flag we do not implement (the spec: drop it)
    "unknown_message",
    "unsigned",
    "bad_signature",
    "replay",
    "stale_stream",  # a stream never seen, more than a minute behind the newest accepted
)


def open_serial(device: str, baud: int) -> int:
    """A serial port in raw 8N1 mode at ``baud``, non-blocking (termios; Linux)."""
    import termios
    import tty

    try:
        fd = os.open(device, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK | os.O_CLOEXEC)
    except OSError as exc:
        raise MavError(f"mavlink serial {device}: {exc.strerror}") from exc
    try:
        tty.setraw(fd)
        attrs = termios.tcgetattr(fd)
        speed = getattr(termios, f"B{baud}")
        attrs[4] = attrs[5] = speed  # ispeed, ospeed
        attrs[2] |= termios.CLOCAL | termios.CREAD
        termios.tcsetattr(fd, termios.TCSANOW, attrs)
    except (termios.error, OSError) as exc:
        os.close(fd)
        raise MavError(f"mavlink serial {device}: not a serial port ({exc})") from exc
    return fd


def load_key(path: str | Path) -> bytes:
    """A 32-byte signing key: the file holds 64 hex digits or 32 raw bytes."""
    try:
        raw = Path(path).read_bytes()
    except OSError as exc:
        raise MavError(f"signing key {path}: {exc.strerror}") from exc
    text = raw.strip()
    try:
        key = bytes.fromhex(text.decode("ascii"))
    except (UnicodeDecodeError, ValueError):
        key = raw
    if len(key) != 32:
        raise MavError(f"signing key {path}: must be 32 bytes (or 64 hex digits)")
    return key


def check_key_private(path: str | Path) -> None:
    """Raise MavError unless the key file at ``path`` is readable by its owner alone
    (no group or other permission bits), naming the mode and the chmod that fixes it."""
    try:
        mode = Path(path).stat().st_mode & 0o777
    except OSError as exc:
        raise MavError(f"signing key {path}: {exc.strerror}") from exc
    if mode & 0o077:
        raise MavError(
            f"signing key {path} has mode {mode:04o}: group or others can read it;"
            f" fix it with: chmod 600 {path}"
        )


def signing_timestamp(now_s: float | None = None) -> int:
    """MAVLink 2 signing time: 10 us units since 2015-01-01 (``now_s``: Unix time,
    default the wall clock's)."""
    return signing.signing_timestamp(time.time() if now_s is None else now_s)


def _msgid(pkt: bytes) -> int:
    """The message id of one packed packet (MAVLink 2 or 1; -1 if too short)."""
    if len(pkt) >= 10 and pkt[0] == STX_V2:
        return pkt[7] | pkt[8] << 8 | pkt[9] << 16
    return pkt[5] if len(pkt) >= 6 else -1


def split_packets(buf: bytes) -> tuple[list[bytes], Counter[str]]:
    """The MAVLink packets in ``buf`` (v1 or v2, one datagram), and what was skipped."""
    out, bad, rest = split_stream(buf)
    if rest:
        bad["truncated"] += 1
    return out, bad


def split_stream(buf: bytes) -> tuple[list[bytes], Counter[str], bytes]:
    """Like :func:`split_packets` for a byte stream: an incomplete packet at the end
    is returned as the rest (to be completed by the next read), not counted."""
    out: list[bytes] = []
    bad: Counter[str] = Counter()
    i, n = 0, len(buf)
    while i < n:
        b = buf[i]
        if b == STX_V2:
            if i + 10 > n:
                return out, bad, bytes(buf[i:])
            plen, incompat = buf[i + 1], buf[i + 2]
            total = 10 + plen + 2 + (SIGNATURE_LEN if incompat & SIGNED_FLAG else 0)
        elif b == STX_V1:
            if i + 6 > n:
                return out, bad, bytes(buf[i:])
            total = 6 + buf[i + 1] + 2
        else:
            j = i + 1
            while j < n and buf[j] not in (STX_V1, STX_V2):
                j += 1
            bad["garbage"] += 1
            i = j
            continue
        if i + total > n:
            return out, bad, bytes(buf[i:])
        out.append(bytes(buf[i : i + total]))
        i += total
    return out, bad, b""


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
    signed and unsigned, badly signed or replayed incoming packets are refused.

    ``clock`` (the wall clock) is read once, for the first signing timestamp when
    ``timestamp_file`` holds none; ``monotonic`` moves the timestamps on.
    ``follow_incoming`` takes over a correctly signed incoming timestamp ahead of
    the own one (the vehicle; see :mod:`hil.ground.signing`). What was found in
    the state file at start is said in :attr:`notes`.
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
        clock: Callable[[], float] = time.time,
        monotonic: Callable[[], float] = time.monotonic,
        timestamp_file: str | Path | None = None,
        follow_incoming: bool = False,
    ) -> None:
        self.clock = clock
        self.monotonic = monotonic
        self.timestamp_file = Path(timestamp_file) if timestamp_file is not None else None
        self._timestamp_saved_at = -math.inf
        self.timestamp_errors = 0
        #: What the start found worth saying (a corrupt or future state file).
        self.notes: list[str] = []
        self.tlog_errors = 0
        #: message ids sent but not written to the tlog (the vehicle: LOG_DATA, a
        #: run's download is not part of the run)
        self.tlog_skip: frozenset[int] = frozenset()
        kind, host, port = parse_url(url)
        self.kind = kind
        self.serial_fd: int | None = None
        self._stream = b""  # a serial stream's incomplete last packet
        self.remote: tuple[str, int] | None = None
        self.sock: socket.socket | None = None
        if kind == "serial":
            self.serial_fd = open_serial(host, port)
        else:
            sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            sock.setblocking(False)
            try:
                if kind == "udpout":
                    self.remote = (socket.gethostbyname(host), port)
                    sock.bind((host if host.startswith("127.") else "0.0.0.0", 0))
                else:
                    sock.bind((host, port))
            except OSError as exc:  # unknown host, address in use, not ours
                sock.close()
                why = exc.strerror or str(exc)
                raise MavError(f"mavlink url {url!r}: cannot use {host}:{port}: {why}") from exc
            self.sock = sock
        self.tx = mavlink.MAVLink(_Writer(self), srcSystem=system_id, srcComponent=component_id)
        self.rx = mavlink.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
        self.rx.robust_parsing = True
        self.key = key
        self.signing: SigningClock | None = None
        if key is not None:
            self.signing = SigningClock(
                key,
                wall_s=self.clock(),
                mono_s=self.monotonic(),
                saved=self._saved_state(),
                follow_incoming=follow_incoming,
            )
            self.tx.signing.secret_key = key
            self.tx.signing.sign_outgoing = True
            self.tx.signing.link_id = link_id
            self.tx.signing.timestamp = self.signing.now(self.monotonic())
        self.drops: Counter[str] = Counter()
        self.received: Counter[str] = Counter()
        self.sent: Counter[str] = Counter()
        self.bytes_sent = 0  # packed bytes of every message sent (signature included)
        self.on_message: Any = None  # called with ("in"|"out", message) off the control path
        self._tlog: BinaryIO | None = None
        self.tlog_path = Path(tlog) if tlog is not None else None
        self.tlog_files = 0  # files opened again after a failure
        self.tlog_last_error = ""
        self._tlog_retry_s = 0.0
        self._tlog_retry_at = math.inf
        if tlog is not None:
            try:
                Path(tlog).parent.mkdir(parents=True, exist_ok=True)
                self._tlog = open(tlog, "ab", buffering=0)  # each packet on disk at once
            except OSError as exc:
                self.close()
                raise MavError(f"telemetry log {tlog}: {exc.strerror}") from exc

    @property
    def local_port(self) -> int:
        if self.sock is None:
            raise MavError("a serial link has no local port")
        return int(self.sock.getsockname()[1])

    @property
    def tlog_failing(self) -> bool:
        """True while a telemetry log was asked for and no file of it is open: a write
        failed, and a new file is tried after the backoff (see :meth:`_log`)."""
        return self.tlog_path is not None and self._tlog is None

    # --- out
    def _transmit(self, buf: bytes) -> None:
        if self._send_raw(buf) and not (self.tlog_skip and _msgid(buf) in self.tlog_skip):
            self._log(buf)

    def _send_raw(self, buf: bytes) -> bool:
        """Put ``buf`` on the wire; False when it could not be (counted)."""
        if self.serial_fd is not None:
            try:
                os.write(self.serial_fd, buf)
            except BlockingIOError:
                self.drops["send_overflow"] += 1  # the radio is slower than we talk
                return False
            except OSError:
                self.drops["send_error"] += 1
                return False
            return True
        if self.remote is None or self.sock is None:
            return False
        try:
            self.sock.sendto(buf, self.remote)
        except OSError:
            self.drops["send_error"] += 1
            return False
        return True

    @property
    def stream_timestamps(self) -> dict[tuple[int, int, int], int]:
        """The incoming streams (link id, system, component) and their last timestamps."""
        return self.signing.streams if self.signing is not None else {}

    def _saved_state(self) -> SavedState | None:
        """The persisted signing state; None when there is none or it cannot be used
        (said in :attr:`notes`: the timestamps then start from the wall clock)."""
        path = self.timestamp_file
        if path is None:
            return None
        try:
            text = path.read_text()
        except FileNotFoundError:
            return None
        except (OSError, UnicodeDecodeError) as exc:
            why = getattr(exc, "strerror", None) or str(exc)
            self.notes.append(f"signing state {path} unreadable ({why}): starting from the clock")
            return None
        try:
            saved = signing.parse_state(text)
        except ValueError as exc:
            self.notes.append(f"signing state {path} corrupt ({exc}): starting from the clock")
            return None
        ahead_s = (saved.timestamp - signing.signing_timestamp(self.clock())) / signing.TS_PER_S
        if ahead_s > 60:
            self.notes.append(
                f"signing timestamp continues from {path}, {ahead_s / 3600:.1f} h ahead of"
                " the wall clock (it never goes back)"
            )
        return saved

    def save_timestamp(self, *, clean: bool = False) -> None:
        """Persist the signing state (the own timestamp, reserved ahead unless ``clean``,
        and the incoming streams), so a restart never sends an old timestamp nor accepts
        an old packet again. Failures are counted, never raised."""
        if self.timestamp_file is None or self.signing is None:
            return
        self._timestamp_saved_at = self.monotonic()
        state = self.signing.snapshot(self.monotonic(), clean=clean)
        try:
            write_atomic(self.timestamp_file, signing.format_state(state).encode())
        except OSError:
            self.timestamp_errors += 1

    def send(self, msg: Any) -> None:
        """Pack (and sign) ``msg`` and send it.

        Signed packets carry the own signing timestamp (:mod:`hil.ground.signing`):
        strictly increasing, moved on by the monotonic clock from the persisted one."""
        if self.signing is not None:
            mono = self.monotonic()
            self.tx.signing.timestamp = self.signing.next_timestamp(mono)
            if self.signing.needs_save(mono, self._timestamp_saved_at):
                self.save_timestamp()
        self.tx.send(msg)
        if self.signing is not None:
            self.signing.note_sent(int(self.tx.signing.timestamp) - 1)
        self.sent[msg.get_type()] += 1
        self.bytes_sent += len(msg.get_msgbuf())
        if self.on_message is not None:
            self.on_message("out", msg)

    def _log(self, buf: bytes) -> None:
        """Append to the tlog. A full disk or a failing file is counted, never raised: the
        file is closed and a new one (``NAME-0001.tlog``, ...) is tried after a backoff
        that doubles from 1 s to 60 s, so a disk that frees up resumes the log."""
        if self._tlog is None:
            if time.monotonic() < self._tlog_retry_at:
                return
            self._reopen_tlog()
            if self._tlog is None:
                return
        usec = int(time.time() * 1e6) & ~3
        try:
            self._tlog.write(struct.pack(">Q", usec) + buf)
        except (OSError, ValueError) as exc:
            self._tlog_failed(exc)

    def _tlog_failed(self, exc: Exception) -> None:
        self.tlog_errors += 1
        self.tlog_last_error = getattr(exc, "strerror", None) or str(exc)
        with contextlib.suppress(OSError, ValueError):
            if self._tlog is not None:
                self._tlog.close()
        self._tlog = None
        self._tlog_retry_s = min(max(1.0, 2 * self._tlog_retry_s), 60.0)
        self._tlog_retry_at = time.monotonic() + self._tlog_retry_s

    def _reopen_tlog(self) -> None:
        assert self.tlog_path is not None
        self.tlog_files += 1
        p = self.tlog_path
        nxt = p.with_name(f"{p.stem}-{self.tlog_files:04d}{p.suffix}")
        try:
            self._tlog = open(nxt, "ab", buffering=0)
            self._tlog_retry_s = 0.0
        except OSError as exc:
            self._tlog_failed(exc)

    # --- in
    def _verify(self, pkt: bytes) -> bool:
        """The signing gate: True if the packet may be handed to the parser."""
        if self.key is None or self.signing is None:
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
        refused = self.signing.check((link_id, pkt[5], pkt[6]), ts, self.monotonic())
        if refused is not None:
            self.drops[refused] += 1
            return False
        return True

    def _parse(self, pkt: bytes) -> Any | None:
        if pkt[0] == STX_V2 and pkt[2] & ~SIGNED_FLAG:
            self.drops["unknown_incompat_flag"] += 1
            return None
        try:
            msg = self.rx.parse_char(bytearray(pkt))
        except Exception:  # pymavlink raises assorted errors on hostile bytes
            self.drops["bad_crc"] += 1
            return None
        if msg is None:
            self.drops["truncated"] += 1
            return None
        kind = msg.get_type()
        if kind == "BAD_DATA":
            reason = str(getattr(msg, "reason", ""))
            self.drops["unknown_message" if "unknown" in reason.lower() else "bad_crc"] += 1
            return None
        if kind.startswith("UNKNOWN_"):  # pymavlink passes ids it has no definition for
            self.drops["unknown_message"] += 1
            return None
        return msg

    def _read_serial(self) -> list[tuple[list[bytes], Any]]:
        assert self.serial_fd is not None
        chunks = []
        while True:
            try:
                data = os.read(self.serial_fd, 4096)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:  # e.g. EIO when the other end of a pty is gone
                self.drops["receive_error"] += 1
                break
            if not data:
                break
            chunks.append(data)
        if not chunks:
            return []
        packets, bad, self._stream = split_stream(self._stream + b"".join(chunks))
        self.drops.update(bad)
        return [(packets, None)]

    def _read_udp(self) -> list[tuple[list[bytes], Any]]:
        assert self.sock is not None
        got = []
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
            got.append((packets, addr))
        return got

    def poll(self) -> list[Any]:
        """Every message that arrived since the last poll (never raises on bad input)."""
        out: list[Any] = []
        reads = self._read_serial() if self.serial_fd is not None else self._read_udp()
        for packets, addr in reads:
            out += self._accept(packets, addr)
        return out

    def receive_datagram(self, data: bytes, addr: Any = None) -> list[Any]:
        """The messages in one datagram, as :meth:`poll` would take them (for tests and
        bridges): every packet is either counted in one drop category or returned."""
        packets, bad = split_packets(data)
        self.drops.update(bad)
        return self._accept(packets, addr)

    def _accept(self, packets: list[bytes], addr: Any) -> list[Any]:
        out: list[Any] = []
        for pkt in packets:
            if not self._verify(pkt):
                continue
            msg = self._parse(pkt)
            if msg is None:
                continue
            if self.kind == "udpin" and addr is not None:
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
            self.readable(remaining)

    def _waitable(self) -> Any:
        return self.serial_fd if self.serial_fd is not None else self.sock

    def readable(self, timeout_s: float) -> bool:
        """Block until input is waiting (without reading it) or ``timeout_s`` passes."""
        r, _, _ = select.select([self._waitable()], [], [], max(0.0, timeout_s))
        return bool(r)

    def close(self) -> None:
        if getattr(self, "signing", None) is not None:
            self.save_timestamp(clean=True)
        if self.serial_fd is not None:
            os.close(self.serial_fd)
            self.serial_fd = None
        if self.sock is not None:
            self.sock.close()
        if self._tlog is not None:
            with contextlib.suppress(OSError, ValueError):
                self._tlog.close()
            self._tlog = None
