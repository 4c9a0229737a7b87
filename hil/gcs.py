"""``hil gcs``: a small operator client for the vehicle's MAVLink link.

It listens where the vehicle sends (``udpin:127.0.0.1:14550`` by default),
learns the vehicle's address from its HEARTBEAT, and then asks: the status,
a mode change (COMMAND_LONG MAV_CMD_DO_SET_MODE, answered by COMMAND_ACK), a
parameter read or write, or a stream of what the vehicle says.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass, field
from typing import Any

from pymavlink.dialects.v20 import common as mavlink

from hil.mav import MavLink, load_key

MODE_NAMES = {0: "FAILSAFE", 1: "PID", 2: "RS", 3: "ADAPTIVE_RS"}
MODE_NUMBERS = {v: k for k, v in MODE_NAMES.items()}


class GcsError(RuntimeError):
    """The vehicle did not answer, or refused."""


@dataclass(slots=True)
class GroundStation:
    """The client side: one MavLink plus what it has heard."""

    link: MavLink
    target_system: int = 0
    target_component: int = 0
    heartbeat: Any = None
    named: dict[str, float] = field(default_factory=dict)
    attitude: Any = None
    texts: list[str] = field(default_factory=list)

    @classmethod
    def open(cls, url: str, *, key_file: str | None = None, system_id: int = 255) -> GroundStation:
        key = load_key(key_file) if key_file else None
        return cls(MavLink(url, system_id=system_id, component_id=190, key=key, link_id=1))

    def _absorb(self, msg: Any) -> None:
        kind = msg.get_type()
        if kind == "HEARTBEAT":
            self.heartbeat = msg
            self.target_system, self.target_component = msg.get_srcSystem(), msg.get_srcComponent()
        elif kind == "NAMED_VALUE_FLOAT":
            name = msg.name if isinstance(msg.name, str) else msg.name.decode()
            self.named[name.rstrip("\x00")] = float(msg.value)
        elif kind == "ATTITUDE":
            self.attitude = msg
        elif kind == "STATUSTEXT":
            text = msg.text if isinstance(msg.text, str) else msg.text.decode(errors="replace")
            self.texts.append(text.rstrip("\x00"))

    def pump(self, timeout_s: float, until: Any = None) -> Any:
        """Receive for up to ``timeout_s``; return the first message ``until(msg)`` accepts."""
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            for msg in self.link.wait(end - time.monotonic()):
                self._absorb(msg)
                if until is not None and until(msg):
                    return msg
        return None

    def connect(self, timeout_s: float = 5.0) -> Any:
        hb = self.pump(timeout_s, lambda m: m.get_type() == "HEARTBEAT")
        if hb is None:
            raise GcsError(f"no HEARTBEAT from the vehicle within {timeout_s:g} s")
        return hb

    def status(self, timeout_s: float = 5.0) -> dict[str, Any]:
        self.connect(timeout_s)
        self.pump(1.2)  # one round of named values
        hb = self.heartbeat
        return {
            "mode": MODE_NAMES.get(int(hb.custom_mode), str(hb.custom_mode)),
            "custom_mode": int(hb.custom_mode),
            "system_status": int(hb.system_status),
            "failsafe": int(hb.system_status) == mavlink.MAV_STATE_CRITICAL,
            "pitch_deg": math.degrees(self.attitude.pitch) if self.attitude is not None else None,
            "values": dict(self.named),
            "texts": list(self.texts),
        }

    def set_mode(self, mode: int, timeout_s: float = 5.0) -> tuple[bool, str]:
        if self.heartbeat is None:
            self.connect(timeout_s)
        self.texts.clear()
        self.link.send(
            mavlink.MAVLink_command_long_message(
                self.target_system,
                self.target_component,
                mavlink.MAV_CMD_DO_SET_MODE,
                0,
                float(mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED),
                float(mode),
                0,
                0,
                0,
                0,
                0,
            )
        )
        ack = self.pump(
            timeout_s,
            lambda m: (
                m.get_type() == "COMMAND_ACK" and int(m.command) == mavlink.MAV_CMD_DO_SET_MODE
            ),
        )
        if ack is None:
            raise GcsError("no COMMAND_ACK for DO_SET_MODE")
        ok = int(ack.result) == mavlink.MAV_RESULT_ACCEPTED
        if not ok:
            self.pump(0.3)
        return ok, "ACCEPTED" if ok else "; ".join(self.texts) or f"result {int(ack.result)}"

    def param_get(self, name: str, timeout_s: float = 5.0) -> float:
        if self.heartbeat is None:
            self.connect(timeout_s)
        self.link.send(
            mavlink.MAVLink_param_request_read_message(
                self.target_system, self.target_component, name.encode(), -1
            )
        )
        pv = self.pump(timeout_s, lambda m: m.get_type() == "PARAM_VALUE" and _pid(m) == name)
        if pv is None:
            raise GcsError(f"no PARAM_VALUE for {name}")
        return float(pv.param_value)

    def param_set(self, name: str, value: float, timeout_s: float = 5.0) -> tuple[bool, float, str]:
        if self.heartbeat is None:
            self.connect(timeout_s)
        self.texts.clear()
        self.link.send(
            mavlink.MAVLink_param_set_message(
                self.target_system,
                self.target_component,
                name.encode(),
                float(value),
                mavlink.MAV_PARAM_TYPE_REAL32,
            )
        )
        pv = self.pump(timeout_s, lambda m: m.get_type() == "PARAM_VALUE" and _pid(m) == name)
        if pv is None:
            raise GcsError(f"no PARAM_VALUE for {name}")
        got = float(pv.param_value)
        ok = math.isclose(got, float(value), rel_tol=1e-6, abs_tol=1e-6)
        if not ok:
            self.pump(0.3)
        return ok, got, "; ".join(self.texts)

    def close(self) -> None:
        self.link.close()


def _pid(msg: Any) -> str:
    pid = msg.param_id if isinstance(msg.param_id, str) else msg.param_id.decode()
    return pid.rstrip("\x00")


def run_cli(args: Any) -> int:
    gs = GroundStation.open(args.url, key_file=args.key_file)
    try:
        if args.action == "status":
            print(json.dumps(gs.status(args.timeout_s), indent=2))
            return 0
        if args.action == "mode":
            name = args.args[0].upper() if args.args else ""
            if name not in MODE_NUMBERS and not name.isdigit():
                raise GcsError(f"mode must be one of {', '.join(MODE_NUMBERS)}")
            ok, why = gs.set_mode(
                MODE_NUMBERS.get(name, int(name) if name.isdigit() else 0), args.timeout_s
            )
            print(f"{name}: {why}")
            return 0 if ok else 1
        if args.action == "param":
            if len(args.args) == 2 and args.args[0] == "get":
                print(f"{args.args[1]} = {gs.param_get(args.args[1], args.timeout_s):g}")
                return 0
            if len(args.args) == 3 and args.args[0] == "set":
                ok, got, why = gs.param_set(args.args[1], float(args.args[2]), args.timeout_s)
                print(f"{args.args[1]} = {got:g}" + ("" if ok else f"  (refused: {why})"))
                return 0 if ok else 1
            raise GcsError("usage: hil gcs param get NAME | param set NAME VALUE")
        if args.action == "watch":
            end = time.monotonic() + args.seconds
            while time.monotonic() < end:
                for msg in gs.link.wait(min(0.5, end - time.monotonic())):
                    gs._absorb(msg)
                    print(msg)
            return 0
        raise GcsError(f"unknown action {args.action}")
    except GcsError as exc:
        print(f"hil gcs: {exc}")
        return 1
    finally:
        gs.close()


def add_parser(sub: Any) -> None:
    g = sub.add_parser("gcs", help="operator client: status | mode NAME | param get/set | watch")
    g.add_argument("--url", default="udpin:127.0.0.1:14550")
    g.add_argument("--key-file", default=None, help="MAVLink 2 signing key (32 bytes or 64 hex)")
    g.add_argument("--timeout-s", type=float, default=5.0)
    g.add_argument("--seconds", type=float, default=10.0, help="how long 'watch' listens")
    g.add_argument("action", choices=["status", "mode", "param", "watch"])
    g.add_argument("args", nargs="*")
    g.set_defaults(func=run_cli)
