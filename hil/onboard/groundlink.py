"""The vehicle's side of the ground-station link: heartbeat, telemetry, modes, parameters.

Speaks to any MAVLink ground station (MAVProxy, ``hil gcs``) through
:class:`hil.ground.mav.MavLink`. Mode changes arrive as SET_MODE or COMMAND_LONG
MAV_CMD_DO_SET_MODE (param2 = custom mode) and go to the supervisor's
``request_mode``; every COMMAND_LONG is answered with a COMMAND_ACK, refusals
also with a STATUSTEXT saying why. Parameters are range-checked: an
out-of-range PARAM_SET changes nothing and is answered with the unchanged
PARAM_VALUE and a STATUSTEXT.

Nothing a stranger sends makes the state grow with the number of strangers: one
parameter list per link (a request from anyone joins the one in progress), answers
and STATUSTEXTs through token buckets, at most :attr:`GroundLink.CAN_CLIENTS_MAX`
CAN-forwarding clients, each with its own filter that lapses when its client falls
silent. Everything queued to send is bounded (:meth:`GroundLink.queued`).
"""

from __future__ import annotations

import math
import time
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from pymavlink.dialects.v20 import all as mavlink

from hil.ground.mav import MavLink
from hil.onboard import vehicleinfo
from hil.onboard.canforward import CanForwarding
from hil.onboard.logserver import LOG_MESSAGES, LogServer
from hil.onboard.paramlink import Param, ParamLink, ParamStore, TokenBucket

#: re-exported: the parameters were defined here before hil.onboard.paramlink
__all__ = ["GroundLink", "Param", "ParamStore", "Telemetry", "TokenBucket"]
from protocols.modes import MODE_NAMES, Mode

SEVERITY = {
    "critical": mavlink.MAV_SEVERITY_CRITICAL,
    "warning": mavlink.MAV_SEVERITY_WARNING,
    "notice": mavlink.MAV_SEVERITY_NOTICE,
    "info": mavlink.MAV_SEVERITY_INFO,
}


def _mode_name(number: int) -> str:
    return MODE_NAMES.get(number, f"mode {number}")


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
    #: the mode the operator asked for (CURRENT_MODE's intended_custom_mode): kept while a
    #: failsafe or the health monitor's fallback holds another
    intended_mode: int = 0
    #: hil.onboard.vehicleinfo's judgement: MAV_STATE_*, SYS_STATUS's bits
    system_state: int = mavlink.MAV_STATE_BOOT
    sensors_present: int = 0
    sensors_enabled: int = 0
    sensors_health: int = 0
    #: the loop's busy share of its period (SYS_STATUS load, per mille)
    load_permille: int = 0


#: What the link ignored or refused, by reason (``GroundLink.counts``).
COUNT_CATEGORIES = (
    "handled",
    "not_for_us",  # addressed to another system or component
    "own_system_id",  # a packet claiming to come from this vehicle's system id
    "unsupported_command",
    "refused_value",  # NaN, inf, out of range, wrong flag
    "handler_error",  # an exception in a handler: counted, reported once, the link goes on
    "param_list_in_flight",  # a PARAM_REQUEST_LIST joined the list already streaming
    "can_forward_dropped",  # CAN frames not forwarded: the rate limit or a full queue
    "param_answer_coalesced",  # a PARAM_VALUE answer folded into the paced stream
    "param_error_dropped",  # a PARAM_ERROR past the answers' rate limit, not sent
    "statustext_suppressed",  # a STATUSTEXT the rate limit held back (summarised later)
    "statustext_dropped",  # a queued STATUSTEXT pushed out of the full queue
    "can_clients_full",  # a CAN forward or filter request from a client beyond the limit
    "can_filter_expired",  # a CAN client's filter lapsed: the client fell silent
    "ticks_dropped",  # lockstep ticks whose periodic sends were lost (the link far behind)
    "log_request_refused",  # a LOG_REQUEST_* with a field out of range (id, offset, count)
    "log_busy",  # a log request from another ground station while a transfer is under way
    "log_ranges_dropped",  # a range of a transfer pushed out of its full queue
    "log_erase_refused",  # LOG_ERASE: run folders are not erased over the link
)


#: lockstep ticks waiting for the ground link's thread at most (a loop far ahead of it);
#: an overflow is counted in ``counts["ticks_dropped"]``
DUE_MAX = 100_000
#: the link's thread's wait for input while something is queued or streaming (s)
POLL_S = 0.02
#: its longest wait when nothing is (s): a text or a landed PARAM_SET from the loop's
#: thread goes out at most this late
IDLE_WAIT_S = 0.1


#: A mode as AVAILABLE_MODES describes it: (custom_mode number, name, user-selectable).
ModeInfo = tuple[int, str, bool]


def all_modes() -> list[ModeInfo]:
    """Every mode of protocols.modes, all selectable (FAILSAFE too: an operator may park)."""
    return [(int(m), m.name, True) for m in Mode]


#: Messages whose targets say who must act on them.
_TARGETED = {
    "SET_MODE",
    "CAN_FILTER_MODIFY",
    "COMMAND_LONG",
    "COMMAND_INT",
    "PARAM_SET",
    "PARAM_REQUEST_LIST",
    "PARAM_REQUEST_READ",
    "FILE_TRANSFER_PROTOCOL",
    *LOG_MESSAGES,
}


class GroundLink:
    """Runs the vehicle's MAVLink protocol; call :meth:`service` often (off the control path).

    Routing follows the MAVLink routing rules: a message is acted on only when its
    target system (and component, where it has one) is this vehicle's or 0 (broadcast);
    a packet claiming this vehicle's own system id is never obeyed. Every value is
    checked before use. Nothing a packet carries can raise out of :meth:`service`: a
    handler's exception is counted, reported once per kind, and the link goes on.
    """

    #: the parameter protocol's rates (hil.onboard.paramlink.ParamLink)
    PARAM_RATE_HZ = ParamLink.PARAM_RATE_HZ
    ANSWER_RATE_HZ = ParamLink.ANSWER_RATE_HZ
    ANSWER_BURST = ParamLink.ANSWER_BURST
    #: STATUSTEXTs sent a second, bursts of :attr:`TEXT_BURST`; past that they are
    #: counted and summarised in one line when the bucket refills (critical ones pass).
    TEXT_RATE_HZ = 2.0
    TEXT_BURST = 10.0
    #: the most chunks one STATUSTEXT is sent in (a reason of up to 199 bytes)
    TEXT_CHUNKS_MAX = 4
    #: STATUSTEXTs waiting to be sent (from other threads) at most: the oldest goes.
    TEXT_QUEUE = 32
    #: CAN forwarding's limits (hil.onboard.canforward.CanForwarding)
    CAN_FORWARD_RATE_HZ = CanForwarding.RATE_HZ
    CAN_FORWARD_KEEPALIVE_S = CanForwarding.KEEPALIVE_S
    CAN_CLIENTS_MAX = CanForwarding.CLIENTS_MAX
    CAN_CLIENT_EXPIRE_S = CanForwarding.CLIENT_EXPIRE_S

    def __init__(
        self,
        link: MavLink,
        *,
        request_mode: Callable[[int], tuple[bool, str]],
        params: ParamStore,
        telemetry: Callable[[], Telemetry],
        attitude_rate_hz: float = 10.0,
        modes: Callable[[], list[ModeInfo]] = all_modes,
        can_forward: bool = False,
        clock: Callable[[], float] = time.monotonic,
        unsigned_warning: tuple[str, float] | None = None,
        driven: bool = False,
        logs: dict[str, Any] | None = None,
    ) -> None:
        self.link = link
        #: lockstep: the periodic telemetry timed by the loop's ticks (:meth:`due`), not
        #: by :meth:`service`'s ``now``; (loop time, telemetry) of those still to send
        self.driven = driven
        self._due: deque[tuple[float, Telemetry]] = deque(maxlen=DUE_MAX)
        #: (text, period in s): a STATUSTEXT warning repeated while the link is unsigned
        self.unsigned_warning = unsigned_warning
        self._next_warning = 0.0
        self.modes = modes
        self.clock = clock
        self.counts: Counter[str] = Counter()
        #: CAN over MAVLink: its clients, their filters and frames
        self.can = CanForwarding(self.link.send, self.counts, clock, allowed=can_forward)
        #: the run folders over the log protocol; ``logs``: LogServer's keywords (root,
        #: required, exclude, rate_bytes_s); None: no logs (a listing says there are none)
        self.logs = LogServer(
            self.link.send,
            lambda: self.link.bytes_sent,
            self.counts,
            clock,
            **(logs if logs is not None else {"root": None, "required": ()}),
        )
        self._last_mode_sent: int | None = None
        self._modes_seen: list[ModeInfo] | None = None
        self.modes_seq = 0
        self._tlog_failing = False
        self.request_mode = request_mode
        self.params = params
        self.telemetry = telemetry
        self.system_id = int(link.tx.srcSystem)
        self.component_id = int(link.tx.srcComponent)
        self.attitude_period_s = 1.0 / min(max(attitude_rate_hz, 0.1), 10.0)
        self._next_hb = 0.0
        self._next_att = 0.0
        self._next_nv = 0.0
        self.handled: Counter[str] = Counter()  # by message type (bounded: one key a type)
        self.errors_reported: set[str] = set()
        self._texts: deque[tuple[str, str]] = deque(maxlen=self.TEXT_QUEUE)  # sent in order
        #: the parameter protocol (its list, answers and refusals)
        self.param_link = ParamLink(self.link.send, params, self.counts, clock, self._send_text)
        now = clock()
        self._text_bucket = TokenBucket(self.TEXT_RATE_HZ, self.TEXT_BURST, now)
        self._texts_held = 0  # suppressed since the last summary
        self._text_id = 0  # the last chunked STATUSTEXT's id
        self._last_service = now
        self.last_rx = now

    def wait_s(self, now: float) -> float:
        """How long the link's thread may wait for input (which wakes it at once) at
        ``now``: :data:`POLL_S` while anything is queued or streaming, else until the next
        periodic message, at most :data:`IDLE_WAIT_S` (an idle link at 10 Hz wakes 10 times
        a second, not 50)."""
        if (
            self.driven
            or self.queued()
            or self._texts_held
            or self.param_link.has_landed()
            or self.can.clients
        ):
            return POLL_S
        warn = self._next_warning if self.unsigned_warning is not None else math.inf
        due = min(self._next_hb, self._next_att, self._next_nv, warn)
        return min(IDLE_WAIT_S, max(0.0, due - now))

    def due(self, now: float, telemetry: Telemetry) -> None:
        """A lockstep tick at loop time ``now`` with its telemetry (from the loop's
        thread): its periodic sends are made by the next :meth:`service`, in order."""
        if len(self._due) == self._due.maxlen:
            self.counts["ticks_dropped"] += 1
        self._due.append((now, telemetry))

    def flush_due(self) -> None:
        """Make the periodic sends of every tick still waiting (once this link's thread
        has stopped: a lockstep run's last ticks are sent, not lost). Never raises:
        what cannot be sent (a closed link) is counted as a handler error."""
        try:
            while self._due:
                self._periodic(*self._due.popleft())
        except Exception as exc:
            self._due.clear()
            self._handler_failed("send", exc)

    def statustext(self, severity: str, text: str) -> None:
        """Queue a STATUSTEXT (from any thread); :meth:`service` sends it before anything
        else but the HEARTBEAT. A full queue drops the oldest (counted)."""
        if len(self._texts) == self._texts.maxlen:
            self.counts["statustext_dropped"] += 1
        self._texts.append((severity, text))

    def queued(self) -> int:
        """Messages waiting to be sent: at most TEXT_QUEUE + the parameters +
        CAN_CLIENTS_MAX * 64 frames + the log listing and ranges
        (:meth:`LogServer.queued`), whatever arrives."""
        return len(self._texts) + self.param_link.queued() + self.can.queued() + self.logs.queued()

    def _send_text(self, severity: str, text: str) -> None:
        """Send a STATUSTEXT now if the rate limit allows (critical ones always)."""
        now = self.clock()
        if not self._text_bucket.take(now) and severity != "critical":
            self.counts["statustext_suppressed"] += 1
            self._texts_held += 1
            return
        if self._texts_held and self._text_bucket.take(now):
            held, self._texts_held = self._texts_held, 0
            self._emit_text("notice", f"{held} messages suppressed (rate limit)")
        self._emit_text(severity, text)

    def _emit_text(self, severity: str, text: str) -> None:
        """One STATUSTEXT, or a text longer than 50 bytes in chunks as MAVLink 2 sends it
        (a non-zero ``id``, ``chunk_seq`` from 0, the last chunk shorter than 50 bytes: an
        empty one after a text of a whole number of chunks); at most
        :attr:`TEXT_CHUNKS_MAX` chunks, so a reason is never cut at 50 characters."""
        sev = SEVERITY.get(severity, mavlink.MAV_SEVERITY_INFO)
        raw = text.encode()[: 50 * self.TEXT_CHUNKS_MAX - 1]
        if len(raw) <= 50:
            self.link.send(mavlink.MAVLink_statustext_message(sev, raw, 0, 0))
            return
        self._text_id = self._text_id % 0xFFFF + 1  # 1..65535: 0 means "not chunked"
        for seq, at in enumerate(range(0, len(raw) + 1, 50)):
            self.link.send(
                mavlink.MAVLink_statustext_message(sev, raw[at : at + 50], self._text_id, seq)
            )

    def _heartbeat(self, tm: Telemetry) -> None:
        status = tm.system_state  # BOOT, STANDBY, ACTIVE or CRITICAL (hil.onboard.vehicleinfo)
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

    def _tlog_health(self) -> None:
        """A failing telemetry log is said once, and once more when it resumes."""
        link = self.link
        failing = link.tlog_failing
        if failing and not self._tlog_failing:
            self._tlog_failing = True
            self._send_text("warning", f"tlog not written: {link.tlog_last_error}")
        elif self._tlog_failing and not failing:
            self._tlog_failing = False
            self._send_text("notice", f"tlog resumed ({link.tlog_errors} errors)")

    def _periodic(self, now: float, tm: Telemetry | None = None) -> None:
        tm = tm if tm is not None else self.telemetry()
        if now >= self._next_hb:
            self._heartbeat(tm)
            self._next_hb = now + 1.0
        if self.unsigned_warning is not None and now >= self._next_warning:
            self._send_text("warning", self.unsigned_warning[0])
            self._next_warning = now + self.unsigned_warning[1]
        while self._texts:
            self._send_text(*self._texts.popleft())
        if self._texts_held and self._text_bucket.take(self.clock()):
            held, self._texts_held = self._texts_held, 0
            self._emit_text("notice", f"{held} messages suppressed (rate limit)")
        self._tlog_health()
        if now >= self._next_att:
            self.link.send(
                mavlink.MAVLink_attitude_message(
                    tm.boot_ms % 2**32, 0.0, tm.pitch_rad, 0.0, 0.0, tm.pitch_rate_rad_s, 0.0
                )
            )
            self._next_att = now + self.attitude_period_s
        if tm.mode != self._last_mode_sent:  # CURRENT_MODE on every change, and at 1 Hz
            self._current_mode(tm)
        if now >= self._next_nv:
            self._current_mode(tm)
            self._modes_monitor()
            self._sys_status(tm)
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

    def _sys_status(self, tm: Telemetry) -> None:
        """SYS_STATUS at 1 Hz: the sensor bits (hil.onboard.vehicleinfo), the loop's load,
        the CAN link's error frames as the communication errors; no battery (-1)."""
        self.link.send(
            mavlink.MAVLink_sys_status_message(
                tm.sensors_present,
                tm.sensors_enabled,
                tm.sensors_health,
                tm.load_permille,
                0xFFFF,  # voltage unknown
                -1,
                -1,
                0,
                min(tm.can_errors, 0xFFFF),
                0,
                0,
                0,
                0,
            )
        )

    def _current_mode(self, tm: Telemetry) -> None:
        self.link.send(
            mavlink.MAVLink_current_mode_message(
                mavlink.MAV_STANDARD_MODE_NON_STANDARD, tm.mode, tm.intended_mode
            )
        )
        self._last_mode_sent = tm.mode

    def _modes_monitor(self) -> None:
        modes = self.modes()
        if modes != self._modes_seen:  # the set changed (a design became unavailable)
            if self._modes_seen is not None:
                self.modes_seq = (self.modes_seq + 1) % 256
            self._modes_seen = modes
        self.link.send(mavlink.MAVLink_available_modes_monitor_message(self.modes_seq))

    def _available_modes(self, index: int) -> bool:
        """AVAILABLE_MODES for mode ``index`` (1-based), or all of them for 0."""
        msgs = available_modes_messages(self.modes(), index)
        for m in msgs or []:
            self.link.send(m)
        return msgs is not None

    def _request_message(self, msg: Any) -> None:
        """MAV_CMD_REQUEST_MESSAGE: AUTOPILOT_VERSION, the standard-mode messages; anything
        else unsupported (answered once, no STATUSTEXT: MAVSDK asks for HOME_POSITION
        2.5 times a second). The unused parameters are not read: MAVSDK sends NaN there;
        only AVAILABLE_MODES reads param2 (the mode's index; NaN, like 0, means all)."""
        want = float(msg.param1)
        cmd = int(msg.command)
        if not math.isfinite(want):
            self._refuse(msg, cmd, mavlink.MAV_RESULT_DENIED, "REQUEST_MESSAGE: message id NaN")
            return
        if want == mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            self._ack(msg, cmd, mavlink.MAV_RESULT_ACCEPTED)
            self.link.send(vehicleinfo.autopilot_version())
        elif want == mavlink.MAVLINK_MSG_ID_AVAILABLE_MODES:
            arg = float(msg.param2)
            arg = 0.0 if math.isnan(arg) else arg
            ok = arg == int(arg) and self._available_modes(int(arg)) if 0 <= arg < 256 else False
            self._ack(msg, cmd, mavlink.MAV_RESULT_ACCEPTED if ok else mavlink.MAV_RESULT_DENIED)
        elif want == mavlink.MAVLINK_MSG_ID_CURRENT_MODE:
            self._ack(msg, cmd, mavlink.MAV_RESULT_ACCEPTED)
            self._current_mode(self.telemetry())
        elif want == mavlink.MAVLINK_MSG_ID_AVAILABLE_MODES_MONITOR:
            self._ack(msg, cmd, mavlink.MAV_RESULT_ACCEPTED)
            self._modes_monitor()
        else:
            self.counts["unsupported_command"] += 1
            self._ack(msg, cmd, mavlink.MAV_RESULT_UNSUPPORTED)

    # --- CAN over MAVLink (MAV_CMD_CAN_FORWARD, CAN_FRAME, CAN_FILTER_MODIFY)
    def _can_forward(self, msg: Any) -> None:
        result, why = self.can.command(msg)
        if why:
            self._refuse(msg, int(msg.command), result, why)
        else:
            self._ack(msg, int(msg.command), result)

    def forward_can(self, arbitration_id: int, data: bytes) -> None:
        """A frame seen on the vehicle's bus (called from the control loop: never blocks);
        see :meth:`CanForwarding.forward`."""
        self.can.forward(arbitration_id, data)

    def _ack(self, msg: Any, command: int, result: int) -> None:
        self.link.send(
            mavlink.MAVLink_command_ack_message(
                command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()
            )
        )

    def _for_us(self, msg: Any) -> bool:
        """The routing rules: our system id and component id, or broadcast (0)."""
        if msg.get_srcSystem() == self.system_id:
            self.counts["own_system_id"] += 1
            return False
        kind = msg.get_type()
        if kind not in _TARGETED:
            return True
        ts = getattr(msg, "target_system", 0)
        tc = getattr(msg, "target_component", 0)
        if ts not in (0, self.system_id) or tc not in (0, self.component_id):
            self.counts["not_for_us"] += 1
            return False
        return True

    def _heard(self, msg: Any) -> None:
        """Keep a CAN client's place while it talks (only known clients: bounded)."""
        self.can.heard((msg.get_srcSystem(), msg.get_srcComponent()), self.clock())

    def _refuse(self, msg: Any, command: int, result: int, text: str) -> None:
        self.counts["refused_value"] += 1
        self._send_text("warning", text)  # the reason first, so it is in when the ACK is read
        self._ack(msg, command, result)

    def _set_mode(self, msg: Any, command: int, flags: float, mode: float) -> None:
        """DO_SET_MODE or SET_MODE: custom mode ``mode`` with ``flags`` (base mode)."""
        name = "SET_MODE" if command == mavlink.MAVLINK_MSG_ID_SET_MODE else "DO_SET_MODE"
        if not (math.isfinite(flags) and math.isfinite(mode)):
            self._refuse(msg, command, mavlink.MAV_RESULT_DENIED, f"{name} refused: not a number")
            return
        if not int(flags) & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            self._refuse(
                msg, command, mavlink.MAV_RESULT_DENIED, f"{name} refused: custom mode flag unset"
            )
            return
        if mode != int(mode) or not 0 <= mode <= 255:
            self._refuse(
                msg, command, mavlink.MAV_RESULT_DENIED, f"{name} refused: mode {mode:g} invalid"
            )
            return
        ok, why = self.request_mode(int(mode))
        if not ok:  # the reason first, so it is in when the ACK is read
            self._send_text("warning", f"{_mode_name(int(mode))} {why}")
        self._ack(msg, command, mavlink.MAV_RESULT_ACCEPTED if ok else mavlink.MAV_RESULT_DENIED)

    def handle(self, msg: Any) -> None:
        """Act on one message (routing and value checks first)."""
        if not self._for_us(msg):
            return
        self._heard(msg)
        kind = msg.get_type()
        self.handled[kind] += 1
        self.counts["handled"] += 1
        if kind == "SET_MODE":
            self._set_mode(
                msg, mavlink.MAVLINK_MSG_ID_SET_MODE, float(msg.base_mode), float(msg.custom_mode)
            )
        elif kind == "COMMAND_LONG":
            command = int(msg.command)
            if command == mavlink.MAV_CMD_DO_SET_MODE:
                self._set_mode(msg, command, float(msg.param1), float(msg.param2))
            elif command == mavlink.MAV_CMD_REQUEST_MESSAGE:
                self._request_message(msg)
            elif command == mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
                self._ack(msg, command, mavlink.MAV_RESULT_ACCEPTED)  # param1 1: the only use
                self.link.send(vehicleinfo.autopilot_version())
            elif command == mavlink.MAV_CMD_CAN_FORWARD:
                self._can_forward(msg)
            else:
                self.counts["unsupported_command"] += 1
                self._ack(msg, int(msg.command), mavlink.MAV_RESULT_UNSUPPORTED)
        elif kind == "FILE_TRANSFER_PROTOCOL":
            self.link.send(_ftp_nak(msg))
        elif kind == "CAN_FILTER_MODIFY":
            self.can.filter_modify(msg)
        elif kind in LOG_MESSAGES:
            self.logs.handle(msg)
        elif kind == "PARAM_REQUEST_LIST":
            self.param_link.request_list()
        elif kind == "PARAM_REQUEST_READ":
            self.param_link.request_read(msg, _text(msg.param_id))
        elif kind == "PARAM_SET":
            self.param_link.param_set(msg, _text(msg.param_id))

    def param_landed(self, name: str, value: float, ok: bool, why: str) -> None:
        """A pending PARAM_SET's outcome (from the loop's thread): saved, if accepted,
        and answered by :meth:`service` (:meth:`ParamLink.landed`)."""
        self.param_link.landed(name, value, ok, why)

    def _handler_failed(self, where: str, exc: Exception) -> None:
        self.counts["handler_error"] += 1
        key = f"{where}:{type(exc).__name__}"
        if key not in self.errors_reported:  # reported once per kind, then only counted
            self.errors_reported.add(key)
            self.statustext("critical", f"MAVLink {where} error: {type(exc).__name__}")

    def service(self, now: float) -> None:
        """Handle everything that arrived, then send what is due. Never raises."""
        try:
            msgs = self.link.poll()
        except Exception as exc:
            msgs = []
            self._handler_failed("receive", exc)
        for msg in msgs:
            self.last_rx = self.clock()
            try:
                self.handle(msg)
            except Exception as exc:
                self._handler_failed(msg.get_type(), exc)
        self.param_link.answer_landed()
        try:
            if self.driven:
                self.flush_due()
            else:
                self._periodic(now)
            mono = self.clock()
            self.param_link.stream(mono - self._last_service)
            self.can.stream(mono - self._last_service)
            self.can.expire(mono)
            self.logs.service()
            self._last_service = mono
        except Exception as exc:
            self._handler_failed("send", exc)


def _ftp_nak(msg: Any) -> Any:
    """No MAVLink FTP here: the answer to any FILE_TRANSFER_PROTOCOL is a NAK (opcode 129)
    with "unknown command" (9), so a ground station falls back to the parameter protocol
    at once."""
    req = bytes(msg.payload)
    nak = bytearray(251)
    nak[0:2] = req[0:2] if len(req) >= 2 else b"\x00\x00"
    nak[2] = req[2] if len(req) > 2 else 0
    nak[3], nak[4], nak[5], nak[12] = 129, 1, req[3] if len(req) > 3 else 0, 9
    return mavlink.MAVLink_file_transfer_protocol_message(
        0, msg.get_srcSystem(), msg.get_srcComponent(), list(nak)
    )


def available_modes_messages(modes: list[ModeInfo], index: int) -> list[Any] | None:
    """The AVAILABLE_MODES messages for mode ``index`` (1-based) of ``modes``, or of all of
    them for 0; None for an index past them."""
    if not 0 <= index <= len(modes):
        return None
    out = []
    for i, (number, name, selectable) in enumerate(modes, start=1):
        if index in (0, i):
            props = 0 if selectable else mavlink.MAV_MODE_PROPERTY_NOT_USER_SELECTABLE
            out.append(
                mavlink.MAVLink_available_modes_message(
                    len(modes),
                    i,
                    mavlink.MAV_STANDARD_MODE_NON_STANDARD,
                    number,
                    props,
                    name.encode(),
                )
            )
    return out


def _text(raw: Any) -> str:
    """A char[] field as text (pymavlink gives str or bytes)."""
    text = raw if isinstance(raw, str) else bytes(raw).decode("utf-8", errors="replace")
    return text.rstrip("\x00")
