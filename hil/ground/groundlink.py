"""The vehicle's side of the ground-station link: heartbeat, telemetry, modes, parameters.

Speaks to any MAVLink ground station (MAVProxy, ``hil gcs``) through
:class:`hil.ground.mav.MavLink`. Mode changes arrive as SET_MODE or COMMAND_LONG
MAV_CMD_DO_SET_MODE (param2 = custom mode) and go to the supervisor's
``request_mode``; every COMMAND_LONG is answered with a COMMAND_ACK, refusals
also with a STATUSTEXT saying why. Parameters are range-checked: an
out-of-range PARAM_SET changes nothing and is answered with the unchanged
PARAM_VALUE and a STATUSTEXT.
"""

from __future__ import annotations

import contextlib
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from pymavlink.dialects.v20 import common as mavlink

from hil.ground.mav import MavLink
from protocols.modes import MODE_NAMES

SEVERITY = {
    "critical": mavlink.MAV_SEVERITY_CRITICAL,
    "warning": mavlink.MAV_SEVERITY_WARNING,
    "notice": mavlink.MAV_SEVERITY_NOTICE,
    "info": mavlink.MAV_SEVERITY_INFO,
}


def _mode_name(number: int) -> str:
    return MODE_NAMES.get(number, f"mode {number}")


@dataclass(slots=True)
class Param:
    """One tunable: value, admissible range, and what applying it does."""

    name: str
    value: float
    lo: float
    hi: float
    apply: Callable[[float], None] = lambda v: None
    doc: str = ""

    def __post_init__(self) -> None:
        if len(self.name) > 16:
            raise ValueError(f"parameter name {self.name!r} is longer than 16 characters")


@dataclass(slots=True)
class ParamStore:
    """Named parameters in a fixed order (PARAM_VALUE's index)."""

    params: list[Param] = field(default_factory=list)
    lock: threading.Lock | None = None  # held while a value is applied (the loop's lock)
    on_change: Callable[[str, float], None] | None = None  # after a value is accepted

    def add(self, p: Param) -> None:
        self.params.append(p)

    def get(self, name: str) -> Param | None:
        return next((p for p in self.params if p.name == name), None)

    def set(self, name: str, value: float) -> tuple[bool, str]:
        """Range-checked set; (changed, reason)."""
        p = self.get(name)
        if p is None:
            return False, f"no parameter {name}"
        if not math.isfinite(value) or not p.lo <= value <= p.hi:
            return False, f"{name} {value:g} outside [{p.lo:g}, {p.hi:g}]"
        with self.lock if self.lock is not None else contextlib.nullcontext():
            try:
                p.apply(value)
            except ValueError as exc:
                return False, f"{name}: {exc}"
            p.value = value
        if self.on_change is not None:
            self.on_change(name, value)
        return True, ""

    def values(self) -> dict[str, float]:
        return {p.name: p.value for p in self.params}


@dataclass(slots=True)
class Telemetry:
    """A snapshot the control loop publishes each tick (read by this thread)."""

    mode: int = 0
    failsafe: bool = True
    boot_ms: int = 0
    pitch_rad: float = 0.0
    pitch_rate_rad_s: float = 0.0
    reference_rad: float = 0.0
    command_m: float = 0.0
    f_est_hz: float = math.nan
    a_est_deg: float = math.nan
    can_state: int = 0  # protocols.canerr.STATES index: active, warning, passive, bus_off
    can_errors: int = 0


class GroundLink:
    """Runs the vehicle's MAVLink protocol; call :meth:`service` often (off the control path)."""

    def __init__(
        self,
        link: MavLink,
        *,
        request_mode: Callable[[int], tuple[bool, str]],
        params: ParamStore,
        telemetry: Callable[[], Telemetry],
        attitude_rate_hz: float = 10.0,
    ) -> None:
        self.link = link
        self.request_mode = request_mode
        self.params = params
        self.telemetry = telemetry
        self.attitude_period_s = 1.0 / min(max(attitude_rate_hz, 0.1), 10.0)
        self._next_hb = 0.0
        self._next_att = 0.0
        self._next_nv = 0.0
        self.handled: list[str] = []
        self.last_rx = time.monotonic()

    def statustext(self, severity: str, text: str) -> None:
        self.link.send(
            mavlink.MAVLink_statustext_message(
                SEVERITY.get(severity, mavlink.MAV_SEVERITY_INFO), text[:50].encode(), 0, 0
            )
        )

    def _heartbeat(self, tm: Telemetry) -> None:
        status = mavlink.MAV_STATE_CRITICAL if tm.failsafe else mavlink.MAV_STATE_ACTIVE
        self.link.send(
            mavlink.MAVLink_heartbeat_message(
                mavlink.MAV_TYPE_SUBMARINE,
                mavlink.MAV_AUTOPILOT_GENERIC,
                mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                tm.mode,
                status,
                3,
            )
        )

    def _periodic(self, now: float) -> None:
        tm = self.telemetry()
        if now >= self._next_hb:
            self._heartbeat(tm)
            self._next_hb = now + 1.0
        if now >= self._next_att:
            self.link.send(
                mavlink.MAVLink_attitude_message(
                    tm.boot_ms % 2**32, 0.0, tm.pitch_rad, 0.0, 0.0, tm.pitch_rate_rad_s, 0.0
                )
            )
            self._next_att = now + self.attitude_period_s
        if now >= self._next_nv:
            for name, v in (
                ("dist_f_hz", tm.f_est_hz),
                ("dist_a_deg", tm.a_est_deg),
                ("slider_mm", tm.command_m * 1e3),
                ("pitch_ref", math.degrees(tm.reference_rad)),
                ("can_state", float(tm.can_state)),
                ("can_errs", float(tm.can_errors)),
            ):
                self.link.send(
                    mavlink.MAVLink_named_value_float_message(tm.boot_ms % 2**32, name.encode(), v)
                )
            self._next_nv = now + 1.0

    def _param_value(self, index: int) -> None:
        p = self.params.params[index]
        self.link.send(
            mavlink.MAVLink_param_value_message(
                p.name.encode(),
                p.value,
                mavlink.MAV_PARAM_TYPE_REAL32,
                len(self.params.params),
                index,
            )
        )

    def _ack(self, command: int, result: int) -> None:
        self.link.send(mavlink.MAVLink_command_ack_message(command, result))

    def handle(self, msg: Any) -> None:
        kind = msg.get_type()
        self.handled.append(kind)
        if kind == "SET_MODE":
            ok, why = self.request_mode(int(msg.custom_mode))
            if not ok:
                self.statustext("warning", f"{_mode_name(int(msg.custom_mode))} {why}")
        elif kind == "COMMAND_LONG":
            if int(msg.command) == mavlink.MAV_CMD_DO_SET_MODE:
                ok, why = self.request_mode(int(msg.param2))
                if not ok:  # the reason first, so it is in when the ACK is read
                    self.statustext("warning", f"{_mode_name(int(msg.param2))} {why}")
                self._ack(
                    msg.command, mavlink.MAV_RESULT_ACCEPTED if ok else mavlink.MAV_RESULT_DENIED
                )
            else:
                self._ack(msg.command, mavlink.MAV_RESULT_UNSUPPORTED)
                self.statustext("info", f"command {int(msg.command)} unsupported")
        elif kind == "FILE_TRANSFER_PROTOCOL":
            # no MAVLink FTP here: NAK (opcode 129) with "unknown command" (9), so a
            # ground station falls back to the parameter protocol at once
            req = bytes(msg.payload)
            nak = bytearray(251)
            nak[0:2] = req[0:2] if len(req) >= 2 else b"\x00\x00"
            nak[2] = req[2] if len(req) > 2 else 0
            nak[3], nak[4], nak[5], nak[12] = 129, 1, req[3] if len(req) > 3 else 0, 9
            self.link.send(
                mavlink.MAVLink_file_transfer_protocol_message(
                    0, msg.get_srcSystem(), msg.get_srcComponent(), list(nak)
                )
            )
        elif kind == "PARAM_REQUEST_LIST":
            for i in range(len(self.params.params)):
                self._param_value(i)
        elif kind == "PARAM_REQUEST_READ":
            name = msg.param_id if isinstance(msg.param_id, str) else msg.param_id.decode()
            idx = int(msg.param_index)
            if idx < 0:
                p = self.params.get(name.rstrip("\x00"))
                idx = self.params.params.index(p) if p is not None else -1
            if 0 <= idx < len(self.params.params):
                self._param_value(idx)
        elif kind == "PARAM_SET":
            name = (
                msg.param_id if isinstance(msg.param_id, str) else msg.param_id.decode()
            ).rstrip("\x00")
            p = self.params.get(name)
            ok, why = self.params.set(name, float(msg.param_value))
            if not ok:
                self.statustext("warning", f"refused {why}")
            if p is not None:
                self._param_value(self.params.params.index(p))

    def service(self, now: float) -> None:
        """Handle everything that arrived, then send what is due."""
        for msg in self.link.poll():
            self.last_rx = time.monotonic()
            self.handle(msg)
        self._periodic(now)
