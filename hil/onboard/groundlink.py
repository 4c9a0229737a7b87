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

import contextlib
import math
import struct
import threading
import time
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from pymavlink.dialects.v20 import all as mavlink

from hil.ground.mav import MavLink
from hil.onboard.canforward import CanForwarding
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
class Param:
    """One tunable: value, admissible range, and what applying it does."""

    name: str
    value: float
    lo: float
    hi: float
    apply: Callable[[float], None] = lambda v: None
    doc: str = ""
    #: set by the vehicle only (a status shown in the list); a PARAM_SET is refused
    readonly: bool = False
    #: a slow check made off the loop's lock before the value applies: raises ValueError
    #: to refuse, else returns what applies it (quick, under the lock; instead of apply)
    prepare: Callable[[float], Callable[[], None]] | None = None
    #: a change checked and designed in the background (the ground link's PARAM_SET):
    #: asks for it under the lock and says what became of the request; the outcome comes
    #: back through :meth:`ParamStore.landed` at the tick it is installed or refused
    request: Callable[[float], str] | None = None

    def __post_init__(self) -> None:
        if len(self.name) > 16:
            raise ValueError(f"parameter name {self.name!r} is longer than 16 characters")


def _real32(x: float) -> float:
    """``x`` as MAVLink's REAL32 carries it (``x`` itself past REAL32's range)."""
    try:
        return float(struct.unpack("<f", struct.pack("<f", x))[0])
    except OverflowError:
        return x


@dataclass(slots=True)
class ParamStore:
    """Named parameters in a fixed order (PARAM_VALUE's index)."""

    params: list[Param] = field(default_factory=list)
    lock: threading.Lock | None = None  # held while a value is applied (the loop's lock)
    on_change: Callable[[str, float], None] | None = None  # after a value is accepted
    #: told, under the lock, each value as it is applied (name, value, "set") and each
    #: redesign as it is asked (name, value, "request"): the tick record's hook
    on_applied: Callable[[str, float, str], None] | None = None

    def add(self, p: Param) -> None:
        self.params.append(p)

    def get(self, name: str) -> Param | None:
        return next((p for p in self.params if p.name == name), None)

    def _admit(self, name: str, value: float) -> tuple[Param | None, str, float]:
        """(the parameter, "", the value to apply) or (None, the reason, value). PARAM_SET
        carries a REAL32: a limit sent as one (RS_TONE_HZ 1e-4 arrives as 9.99999975e-05)
        is the limit, not a value outside it."""
        p = self.get(name)
        if p is None:
            return None, f"no parameter {name}", value
        if p.readonly:
            return None, f"{name} is read-only", value
        if math.isfinite(value):
            for lim in (p.lo, p.hi):
                if math.isfinite(lim) and _real32(value) == _real32(lim):
                    value = lim
        if not math.isfinite(value) or not p.lo <= value <= p.hi:
            return None, f"{name} {value:g} outside [{p.lo:g}, {p.hi:g}]", value
        return p, "", value

    def set(self, name: str, value: float) -> tuple[bool, str]:
        """Range-checked set, applied before it returns; (changed, reason). A parameter's
        slow check (:attr:`Param.prepare`) runs off the lock."""
        p, why, value = self._admit(name, value)
        if p is None:
            return False, why
        try:
            commit = p.prepare(value) if p.prepare is not None else None
            with self.lock if self.lock is not None else contextlib.nullcontext():
                commit() if commit is not None else p.apply(value)
                p.value = value
                if self.on_applied is not None:
                    self.on_applied(name, value, "set")
        except ValueError as exc:
            return False, f"{name}: {exc}"
        if self.on_change is not None:
            self.on_change(name, value)
        return True, ""

    def request(self, name: str, value: float) -> tuple[bool, str, bool]:
        """A PARAM_SET from the ground: (accepted so far, reason, pending). A parameter
        with :attr:`Param.request` is pending (its outcome comes at a later tick, to
        :meth:`landed`); any other is :meth:`set` at once."""
        p, why, value = self._admit(name, value)
        if p is None:
            return False, why, False
        if p.request is None:
            ok, why = self.set(name, value)
            return ok, why, False
        if value == p.value:  # the value in force: nothing to design
            return True, "", False
        try:
            with self.lock if self.lock is not None else contextlib.nullcontext():
                note = p.request(value)
                if self.on_applied is not None:
                    self.on_applied(name, value, "request")
        except ValueError as exc:
            return False, f"{name}: {exc}", False
        return True, note, True

    def landed(self, name: str, value: float, ok: bool) -> None:
        """A requested change was installed (``ok``) or refused at a tick: the value in
        force follows. Called on the loop's thread, under its lock."""
        p = self.get(name)
        if p is not None and ok:
            p.value = value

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
    intended_mode: int = 0  # the mode a pending switch is taking it to (else the mode)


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
    "statustext_suppressed",  # a STATUSTEXT the rate limit held back (summarised later)
    "statustext_dropped",  # a queued STATUSTEXT pushed out of the full queue
    "can_clients_full",  # a CAN forward or filter request from a client beyond the limit
    "can_filter_expired",  # a CAN client's filter lapsed: the client fell silent
    "ticks_dropped",  # lockstep ticks whose periodic sends were lost (the link far behind)
)


#: lockstep ticks waiting for the ground link's thread at most (a loop far ahead of it);
#: an overflow is counted in ``counts["ticks_dropped"]``
DUE_MAX = 100_000
#: the link's thread's wait for input while something is queued or streaming (s)
POLL_S = 0.02
#: its longest wait when nothing is (s): a text or a landed PARAM_SET from the loop's
#: thread goes out at most this late
IDLE_WAIT_S = 0.1


class TokenBucket:
    """``rate_hz`` tokens a second, at most ``burst`` saved; time from the caller."""

    __slots__ = ("_at", "burst", "rate_hz", "tokens")

    def __init__(self, rate_hz: float, burst: float, now: float) -> None:
        self.rate_hz = rate_hz
        self.burst = burst
        self.tokens = burst
        self._at = now

    def take(self, now: float) -> bool:
        """One token if there is one (True), else False."""
        self.tokens = min(self.burst, self.tokens + max(0.0, now - self._at) * self.rate_hz)
        self._at = now
        if self.tokens >= 1.0:
            self.tokens -= 1.0
            return True
        return False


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
}


class GroundLink:
    """Runs the vehicle's MAVLink protocol; call :meth:`service` often (off the control path).

    Routing follows the MAVLink routing rules: a message is acted on only when its
    target system (and component, where it has one) is this vehicle's or 0 (broadcast);
    a packet claiming this vehicle's own system id is never obeyed. Every value is
    checked before use. Nothing a packet carries can raise out of :meth:`service`: a
    handler's exception is counted, reported once per kind, and the link goes on.
    """

    #: PARAM_VALUEs sent per second while lists are streaming (telemetry goes first).
    PARAM_RATE_HZ = 50.0
    #: PARAM_VALUE answers (PARAM_SET, PARAM_REQUEST_READ) sent at once: this many a
    #: second, bursts of :attr:`ANSWER_BURST`; past that an answer is coalesced into the
    #: paced stream (one PARAM_VALUE per parameter however often it was asked).
    ANSWER_RATE_HZ = 10.0
    ANSWER_BURST = 20.0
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
        #: pending PARAM_SETs' outcomes, to answer (one per parameter at most is pending)
        self._landed: deque[tuple[str, float, bool, str]] = deque(
            maxlen=max(8, 2 * len(self.params.params))
        )
        #: the one parameter stream of the link: which indexes are still to be sent, and
        #: where the stream is (a request joining it resets every index to pending)
        self._param_pending = bytearray()
        self._param_cursor = 0
        self._param_credit = 0.0
        now = clock()
        self._answers = TokenBucket(self.ANSWER_RATE_HZ, self.ANSWER_BURST, now)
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
        if self.driven or self.queued() or self._texts_held or self._landed or self.can.clients:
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
        CAN_CLIENTS_MAX * 64 frames, whatever arrives."""
        return len(self._texts) + sum(self._param_pending) + self.can.queued()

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
        """MAV_CMD_REQUEST_MESSAGE: the standard-mode messages; anything else unsupported."""
        want, arg = float(msg.param1), float(msg.param2)
        if not (math.isfinite(want) and math.isfinite(arg)):
            self._refuse(msg, int(msg.command), mavlink.MAV_RESULT_DENIED, "REQUEST_MESSAGE: NaN")
            return
        cmd = int(msg.command)
        if want == mavlink.MAVLINK_MSG_ID_AVAILABLE_MODES:
            ok = arg == int(arg) and self._available_modes(int(arg)) if arg >= 0 else False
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

    def _request_list(self) -> None:
        """PARAM_REQUEST_LIST, from anyone: the link has one list. A request while it
        streams joins it: every index is pending again and the stream goes on from where
        it is, so each requester hears every value (PARAM_VALUE is broadcast) and the
        state is one flag per parameter, whoever and however many ask."""
        n = len(self.params.params)
        if any(self._param_pending):
            self.counts["param_list_in_flight"] += 1
        else:
            self._param_cursor = 0
        self._param_pending = bytearray(b"\x01" * n)

    def _answer(self, index: int) -> None:
        """A PARAM_VALUE answer: now while the answer bucket allows, else one pending
        flag in the paced stream (coalesced: asked a thousand times, sent once)."""
        if self._answers.take(self.clock()):
            self._param_value(index)
            return
        self.counts["param_answer_coalesced"] += 1
        if len(self._param_pending) != len(self.params.params):
            self._param_pending = bytearray(len(self.params.params))
        self._param_pending[index] = 1

    def _stream_params(self, dt_s: float) -> None:
        """Send pending PARAM_VALUEs at :attr:`PARAM_RATE_HZ`, in index order from the
        stream's cursor (telemetry goes first)."""
        pending = self._param_pending
        if not any(pending):
            self._param_credit = 0.0
            return
        self._param_credit = min(self._param_credit + dt_s * self.PARAM_RATE_HZ, 10.0)
        n = len(pending)
        while self._param_credit >= 1.0 and any(pending):
            i = self._param_cursor % n
            self._param_cursor = (i + 1) % n
            if pending[i]:
                pending[i] = 0
                if i < len(self.params.params):
                    self._param_value(i)
                self._param_credit -= 1.0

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
            elif command == mavlink.MAV_CMD_CAN_FORWARD:
                self._can_forward(msg)
            else:
                self.counts["unsupported_command"] += 1
                self._ack(msg, int(msg.command), mavlink.MAV_RESULT_UNSUPPORTED)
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
        elif kind == "CAN_FILTER_MODIFY":
            self.can.filter_modify(msg)
        elif kind == "PARAM_REQUEST_LIST":
            self._request_list()
        elif kind == "PARAM_REQUEST_READ":
            name = _text(msg.param_id)
            idx = int(msg.param_index)
            if idx < 0:
                p = self.params.get(name)
                idx = self.params.params.index(p) if p is not None else -1
            if 0 <= idx < len(self.params.params):
                self._answer(idx)
        elif kind == "PARAM_SET":
            name = _text(msg.param_id)
            value = float(msg.param_value)
            ok, why, pending = self.params.request(name, value)
            if pending:  # answered when it is in force or refused (param_landed)
                self._send_text("info", f"{name} {value:g} pending: {why}")
            else:
                self._param_answer(name, ok, why)

    def _param_answer(self, name: str, ok: bool, why: str) -> None:
        """PARAM_VALUE with the value in force; a refusal also one STATUSTEXT."""
        if not ok:
            self.counts["refused_value"] += 1
            self._send_text("warning", f"refused {why}")
        p = self.params.get(name)
        if p is not None:
            self._answer(self.params.params.index(p))

    def param_landed(self, name: str, value: float, ok: bool, why: str) -> None:
        """A pending PARAM_SET's outcome (from the loop's thread): saved, if accepted,
        and answered by :meth:`service`. Bounded: one entry per parameter at most is
        ever pending."""
        self._landed.append((name, value, ok, f"{name}: {why}"))

    def _answer_landed(self, name: str, value: float, ok: bool, why: str) -> None:
        if ok and self.params.on_change is not None:  # on disk before the answer
            self.params.on_change(name, value)
        self._param_answer(name, ok, why)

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
        while self._landed:
            self._answer_landed(*self._landed.popleft())
        try:
            if self.driven:
                self.flush_due()
            else:
                self._periodic(now)
            mono = self.clock()
            self._stream_params(mono - self._last_service)
            self.can.stream(mono - self._last_service)
            self.can.expire(mono)
            self._last_service = mono
        except Exception as exc:
            self._handler_failed("send", exc)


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
