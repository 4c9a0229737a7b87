"""The operator's client for the vehicle's MAVLink link (``hil gcs``, ``hil demo``).

It listens where the vehicle sends (``udpin:127.0.0.1:14550`` by default),
learns the vehicle's address from its HEARTBEAT, and then asks: the status,
a mode change (COMMAND_LONG MAV_CMD_DO_SET_MODE, answered by COMMAND_ACK), a
parameter read or write, or a stream of what the vehicle says.
"""

from __future__ import annotations

import math
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any, ClassVar

from pymavlink.dialects.v20 import all as mavlink

from hil.ground.mav import MavLink, load_key
from protocols.modes import MODE_NAMES


class GcsError(RuntimeError):
    """The vehicle did not answer, or refused."""


@dataclass(slots=True)
class GroundStation:
    """The client side: one MavLink plus what it has heard."""

    TEXTS_MAX: ClassVar[int] = 256
    #: distinct NAMED_VALUE_FLOAT names kept (the vehicle sends about ten; a stranger on the
    #: link cannot grow the table past this: a new name beyond it is not kept)
    NAMES_MAX: ClassVar[int] = 256

    link: MavLink
    target_system: int = 0
    target_component: int = 0
    heartbeat: Any = None
    named: dict[str, float] = field(default_factory=dict)
    attitude: Any = None
    sys_status: Any = None  # the last SYS_STATUS
    current_mode: Any = None  # the last CURRENT_MODE
    #: the STATUSTEXTs heard, the newest TEXTS_MAX (a long watch keeps a bounded history)
    texts: deque[str] = field(default_factory=lambda: deque(maxlen=GroundStation.TEXTS_MAX))
    backlog: deque[Any] = field(default_factory=deque)  # received, not yet looked at
    #: the chunked STATUSTEXT being put together: (its id, the last chunk_seq taken)
    chunk: tuple[int, int] = (0, -1)

    @classmethod
    def open(cls, url: str, *, key_file: str | None = None, system_id: int = 255) -> GroundStation:
        key = load_key(key_file) if key_file else None
        return cls(MavLink(url, system_id=system_id, component_id=190, key=key, link_id=1))

    def absorb(self, msg: Any) -> None:
        """Take in what ``msg`` says: the vehicle's HEARTBEAT (and so its address), its
        named values, its attitude and its STATUSTEXTs; other messages change nothing."""
        kind = msg.get_type()
        if kind == "HEARTBEAT":
            self.heartbeat = msg
            self.target_system, self.target_component = msg.get_srcSystem(), msg.get_srcComponent()
        elif kind == "NAMED_VALUE_FLOAT":
            name = msg.name if isinstance(msg.name, str) else msg.name.decode()
            name = name.rstrip("\x00")
            if name in self.named or len(self.named) < self.NAMES_MAX:
                self.named[name] = float(msg.value)
        elif kind == "ATTITUDE":
            self.attitude = msg
        elif kind == "SYS_STATUS":
            self.sys_status = msg
        elif kind == "CURRENT_MODE":
            self.current_mode = msg
        elif kind == "STATUSTEXT":
            text = msg.text if isinstance(msg.text, str) else msg.text.decode(errors="replace")
            text = text.rstrip("\x00")
            cid, seq = int(getattr(msg, "id", 0) or 0), int(getattr(msg, "chunk_seq", 0) or 0)
            if cid and seq > 0 and self.chunk == (cid, seq - 1) and self.texts:
                self.texts[-1] += text  # the next chunk of the text being put together
            else:
                self.texts.append(text)
            self.chunk = (cid, seq) if cid else (0, -1)

    def pump(self, timeout_s: float, until: Any = None) -> Any:
        """Receive for up to ``timeout_s``; return the first message ``until(msg)`` accepts.

        What arrived with it and after it stays queued for the next call."""
        end = time.monotonic() + timeout_s
        while True:
            while self.backlog:
                msg = self.backlog.popleft()
                self.absorb(msg)
                if until is not None and until(msg):
                    return msg
            remaining = end - time.monotonic()
            if remaining <= 0:
                return None
            self.backlog.extend(self.link.wait(remaining))

    def connect(self, timeout_s: float = 5.0) -> Any:
        hb = self.pump(timeout_s, lambda m: m.get_type() == "HEARTBEAT")
        if hb is None:
            raise GcsError(f"no HEARTBEAT from the vehicle within {timeout_s:g} s")
        return hb

    def status(self, timeout_s: float = 5.0) -> dict[str, Any]:
        self.connect(timeout_s)
        self.pump(1.2)  # one round of named values
        hb = self.heartbeat
        cm, ss = self.current_mode, self.sys_status
        intended = int(cm.intended_custom_mode) if cm is not None else None
        return {
            "mode": MODE_NAMES.get(int(hb.custom_mode), str(hb.custom_mode)),
            "custom_mode": int(hb.custom_mode),
            "system_status": int(hb.system_status),
            "state": STATE_NAMES.get(int(hb.system_status), str(int(hb.system_status))),
            "failsafe": int(hb.custom_mode) == 0,  # FAILSAFE, chosen or forced
            "intended_mode": None if intended is None else MODE_NAMES.get(intended, str(intended)),
            "unhealthy": None if ss is None else _unhealthy(ss),
            "pitch_deg": math.degrees(self.attitude.pitch) if self.attitude is not None else None,
            "values": {k: (v if math.isfinite(v) else None) for k, v in self.named.items()},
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
        if ok:
            return True, "ACCEPTED"
        if not self.texts:  # the reason comes as a STATUSTEXT beside the ACK
            self.pump(0.5, lambda m: m.get_type() == "STATUSTEXT")
        result = _RESULTS.get(int(ack.result), f"result {int(ack.result)}")
        return False, self.texts[-1] if self.texts else result

    def param_get(self, name: str, timeout_s: float = 5.0) -> float:
        if self.heartbeat is None:
            self.connect(timeout_s)
        self.link.send(
            mavlink.MAVLink_param_request_read_message(
                self.target_system, self.target_component, name.encode(), -1
            )
        )
        answer = lambda m: _answers(m, name)  # noqa: E731
        pv = self.pump(timeout_s, lambda m: answer(m) or _pending(m, name))
        if pv is not None and pv.get_type() == "STATUSTEXT":  # checked and designed first:
            pv = self.pump(max(timeout_s, self.PENDING_TIMEOUT_S), answer)  # answered then
        if pv is None:
            raise GcsError(f"no PARAM_VALUE for {name}")
        if pv.get_type() == "PARAM_ERROR":  # the vehicle said why at once
            raise GcsError(f"{name}: {_param_error(pv)}")
        return float(pv.param_value)

    def param_list(self, timeout_s: float = 10.0) -> list[tuple[str, float]]:
        """Every parameter the vehicle has, in its order (PARAM_REQUEST_LIST; an index
        still missing when the stream goes quiet is asked for by PARAM_REQUEST_READ).
        GcsError if the list is not whole within ``timeout_s``."""
        if self.heartbeat is None:
            self.connect(timeout_s)
        self.link.send(
            mavlink.MAVLink_param_request_list_message(self.target_system, self.target_component)
        )
        got: dict[int, tuple[str, float]] = {}
        count: int | None = None
        end = time.monotonic() + timeout_s
        asked_missing = False
        while time.monotonic() < end and (count is None or len(got) < count):
            pv = self.pump(min(1.0, max(0.0, end - time.monotonic())), _is_param_value)
            if pv is None:
                if count is not None and not asked_missing:  # the stream went quiet
                    asked_missing = True
                    for i in sorted(set(range(count)) - set(got)):
                        self.link.send(
                            mavlink.MAVLink_param_request_read_message(
                                self.target_system, self.target_component, b"", i
                            )
                        )
                continue
            n, i = int(pv.param_count), int(pv.param_index)
            if not 0 < n <= 65535 or not 0 <= i < n or not math.isfinite(float(pv.param_value)):
                continue  # not a value of the vehicle's list
            count = n
            got[i] = (_pid(pv), float(pv.param_value))
        if count is None or len(got) < count:
            have = "none" if count is None else f"{len(got)} of {count}"
            raise GcsError(f"the parameter list is not whole after {timeout_s:g} s ({have})")
        return [got[i] for i in range(count)]

    #: how long a PARAM_SET the vehicle says is pending (a redesign: checked and designed
    #: off its loop, seconds of CPU) is waited for
    PENDING_TIMEOUT_S = 60.0

    def param_set(self, name: str, value: float, timeout_s: float = 5.0) -> tuple[bool, float, str]:
        """Set ``name``; (the vehicle took ``value``, the value in force, its texts). A
        redesign is answered once it is in force or refused: the vehicle says it is
        pending (one STATUSTEXT) and this waits up to :attr:`PENDING_TIMEOUT_S` then."""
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
        answer = lambda m: _answers(m, name)  # noqa: E731
        pv = self.pump(timeout_s, lambda m: answer(m) or _pending(m, name))
        if pv is not None and pv.get_type() == "STATUSTEXT":  # checked and designed first:
            pv = self.pump(max(timeout_s, self.PENDING_TIMEOUT_S), answer)  # answered then
        if pv is not None and pv.get_type() == "PARAM_ERROR":  # the value in force follows
            error = _param_error(pv)
            if int(pv.error) == mavlink.MAV_PARAM_ERROR_DOES_NOT_EXIST:
                raise GcsError(f"{name}: {error}")
            pv = self.pump(timeout_s, lambda m: m.get_type() == "PARAM_VALUE" and _pid(m) == name)
            if pv is None:
                raise GcsError(f"{name}: {error}, and no PARAM_VALUE followed")
        if pv is None:
            raise GcsError(f"no PARAM_VALUE for {name}")
        got = float(pv.param_value)
        ok = math.isclose(got, float(value), rel_tol=1e-6, abs_tol=1e-6)
        if not ok:
            self.pump(0.3)
        return ok, got, "; ".join(self.texts)

    def can_monitor(self, seconds: float, on_frame: Any, *, ids: list[int] | None = None) -> int:
        """Ask the vehicle to forward its CAN bus (MAV_CMD_CAN_FORWARD, renewed every 2 s,
        as ArduPilot's forwarding lapses after 5 s), optionally filtered to ``ids``;
        call ``on_frame(arbitration_id, data)`` for each CAN_FRAME; the frames seen."""
        if self.heartbeat is None:
            self.connect(5.0)
        if ids:
            self.link.send(
                mavlink.MAVLink_can_filter_modify_message(
                    self.target_system, self.target_component, 0,
                    mavlink.CAN_FILTER_REPLACE, len(ids[:16]), (ids[:16] + [0] * 16)[:16],
                )
            )  # fmt: skip
        ack = self._command(mavlink.MAV_CMD_CAN_FORWARD, 1.0)
        if ack is None or int(ack.result) != mavlink.MAV_RESULT_ACCEPTED:
            why = self.texts[-1] if self.texts else "no answer"
            raise GcsError(f"CAN forwarding refused: {why}")
        seen, end, renew = 0, time.monotonic() + seconds, time.monotonic() + 2.0
        try:
            while (left := end - time.monotonic()) > 0:
                if time.monotonic() >= renew:
                    self.link.send(self._command_msg(mavlink.MAV_CMD_CAN_FORWARD, 1.0))
                    renew = time.monotonic() + 2.0
                msg = self.pump(min(left, 0.5), lambda m: m.get_type() == "CAN_FRAME")
                if msg is not None:
                    seen += 1
                    on_frame(int(msg.id), bytes(msg.data[: int(msg.len)]))
        finally:
            self.link.send(self._command_msg(mavlink.MAV_CMD_CAN_FORWARD, 0.0))
        return seen

    def _command_msg(self, command: int, p1: float) -> Any:
        return mavlink.MAVLink_command_long_message(
            self.target_system, self.target_component, command, 0, p1, 0, 0, 0, 0, 0, 0
        )

    def _command(self, command: int, p1: float, timeout_s: float = 5.0) -> Any:
        self.texts.clear()
        self.link.send(self._command_msg(command, p1))
        return self.pump(
            timeout_s, lambda m: m.get_type() == "COMMAND_ACK" and int(m.command) == command
        )

    def close(self) -> None:
        self.link.close()


_RESULTS = {
    mavlink.MAV_RESULT_DENIED: "denied",
    mavlink.MAV_RESULT_UNSUPPORTED: "unsupported",
    mavlink.MAV_RESULT_FAILED: "failed",
    mavlink.MAV_RESULT_TEMPORARILY_REJECTED: "temporarily rejected",
}


def _pid(msg: Any) -> str:
    pid = msg.param_id if isinstance(msg.param_id, str) else msg.param_id.decode()
    return pid.rstrip("\x00")


def _is_param_value(msg: Any) -> bool:
    return bool(msg.get_type() == "PARAM_VALUE")


def _answers(msg: Any, name: str) -> bool:
    """A PARAM_VALUE or PARAM_ERROR for ``name``."""
    return msg.get_type() in ("PARAM_VALUE", "PARAM_ERROR") and _pid(msg) == name


#: MAV_PARAM_ERROR in words
PARAM_ERRORS = {
    mavlink.MAV_PARAM_ERROR_DOES_NOT_EXIST: "the vehicle has no such parameter",
    mavlink.MAV_PARAM_ERROR_VALUE_OUT_OF_RANGE: "value refused",
    mavlink.MAV_PARAM_ERROR_PERMISSION_DENIED: "permission denied",
    mavlink.MAV_PARAM_ERROR_COMPONENT_NOT_FOUND: "no such component",
    mavlink.MAV_PARAM_ERROR_READ_ONLY: "read-only",
}

#: MAV_STATE in words (the HEARTBEAT's system_status): "BOOT", "STANDBY", "ACTIVE", ...
STATE_NAMES = {
    k: e.name.removeprefix("MAV_STATE_")
    for k, e in mavlink.enums["MAV_STATE"].items()
    if not e.name.endswith("ENUM_END")
}

#: SYS_STATUS bits the vehicle uses, in words (hil.onboard.vehicleinfo)
SENSOR_NAMES = {
    mavlink.MAV_SYS_STATUS_AHRS: "pitch sensor",
    mavlink.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS: "actuator board",
    mavlink.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION: "controller",
    mavlink.MAV_SYS_STATUS_PREARM_CHECK: "ready to control",
}


def _param_error(msg: Any) -> str:
    return PARAM_ERRORS.get(int(msg.error), f"parameter error {int(msg.error)}")


def _unhealthy(ss: Any) -> list[str]:
    """What SYS_STATUS says is present and enabled but not healthy, in words."""
    bad = int(ss.onboard_control_sensors_present) & int(ss.onboard_control_sensors_enabled)
    bad &= ~int(ss.onboard_control_sensors_health)
    return [name for bit, name in SENSOR_NAMES.items() if bad & bit]


def _pending(msg: Any, name: str) -> bool:
    """The vehicle's word that a PARAM_SET of ``name`` is being checked and designed."""
    if msg.get_type() != "STATUSTEXT":
        return False
    text = msg.text if isinstance(msg.text, str) else msg.text.decode(errors="replace")
    return text.startswith(f"{name} ") and " pending: " in text
