"""The vehicle's parameters and the MAVLink parameter protocol's side of the ground link.

:class:`ParamStore` holds the named parameters in a fixed order (PARAM_VALUE's index),
range-checks every value and applies it under the loop's lock. :class:`ParamLink` speaks
the protocol for :class:`hil.onboard.groundlink.GroundLink`: one paced list per link
(PARAM_REQUEST_LIST from anyone joins the one in progress), answers through a token
bucket (past it, coalesced into the paced stream), and every refusal answered at once with
the value in force, one STATUSTEXT and one PARAM_ERROR (an unknown name: PARAM_ERROR
DOES_NOT_EXIST alone), so a client stops retrying. Its state is one flag per parameter,
whoever and however many ask.
"""

from __future__ import annotations

import contextlib
import math
import struct
import threading
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from pymavlink.dialects.v20 import all as mavlink

DOES_NOT_EXIST = mavlink.MAV_PARAM_ERROR_DOES_NOT_EXIST
OUT_OF_RANGE = mavlink.MAV_PARAM_ERROR_VALUE_OUT_OF_RANGE
READ_ONLY = mavlink.MAV_PARAM_ERROR_READ_ONLY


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


class ParamLink:
    """The parameter protocol of one ground link (called on the link's thread, except
    :meth:`landed`, which the loop calls)."""

    #: PARAM_VALUEs sent per second while lists are streaming (telemetry goes first).
    PARAM_RATE_HZ = 50.0
    #: PARAM_VALUE and PARAM_ERROR answers (PARAM_SET, PARAM_REQUEST_READ) sent at once:
    #: this many a second, bursts of :attr:`ANSWER_BURST`; past that a PARAM_VALUE is
    #: coalesced into the paced stream (one per parameter however often it was asked)
    #: and a PARAM_ERROR is counted and not sent.
    ANSWER_RATE_HZ = 10.0
    ANSWER_BURST = 20.0

    def __init__(
        self,
        send: Callable[[Any], None],
        params: ParamStore,
        counts: Counter[str],
        clock: Callable[[], float],
        say: Callable[[str, str], None],
    ) -> None:
        self.send = send
        self.params = params
        self.counts = counts
        self.clock = clock
        self.say = say  # a STATUSTEXT (severity, text), under the link's own rate limit
        #: pending PARAM_SETs' outcomes, to answer (one per parameter at most is pending)
        self._landed: deque[tuple[str, float, bool, str]] = deque(
            maxlen=max(8, 2 * len(params.params))
        )
        #: the one parameter stream of the link: which indexes are still to be sent, and
        #: where the stream is (a request joining it resets every index to pending)
        self._pending = bytearray()
        self._cursor = 0
        self._credit = 0.0
        self._answers = TokenBucket(self.ANSWER_RATE_HZ, self.ANSWER_BURST, clock())

    def queued(self) -> int:
        """PARAM_VALUEs waiting in the stream: at most one per parameter."""
        return sum(self._pending)

    def _value(self, index: int) -> None:
        p = self.params.params[index]
        self.send(
            mavlink.MAVLink_param_value_message(
                p.name.encode(),
                p.value,
                mavlink.MAV_PARAM_TYPE_REAL32,
                len(self.params.params),
                index,
            )
        )

    def request_list(self) -> None:
        """PARAM_REQUEST_LIST, from anyone: the link has one list. A request while it
        streams joins it: every index is pending again and the stream goes on from where
        it is, so each requester hears every value (PARAM_VALUE is broadcast)."""
        n = len(self.params.params)
        if any(self._pending):
            self.counts["param_list_in_flight"] += 1
        else:
            self._cursor = 0
        self._pending = bytearray(b"\x01" * n)

    def request_read(self, msg: Any, name: str) -> None:
        """PARAM_REQUEST_READ by index, or by name (index -1): its PARAM_VALUE, or
        PARAM_ERROR DOES_NOT_EXIST for a parameter the vehicle has not."""
        idx = int(msg.param_index)
        if idx < 0:
            p = self.params.get(name)
            idx = self.params.params.index(p) if p is not None else -1
        if 0 <= idx < len(self.params.params):
            self.answer(idx)
        else:  # answered, so a client stops asking
            self._error(msg, name, int(msg.param_index), DOES_NOT_EXIST)

    def param_set(self, msg: Any, name: str) -> None:
        value = float(msg.param_value)
        ok, why, pending = self.params.request(name, value)
        if pending:  # answered when it is in force or refused (landed)
            self.say("info", f"{name} {value:g} pending: {why}")
        else:
            self._answered(name, ok, why, msg)

    def answer(self, index: int) -> None:
        """A PARAM_VALUE answer: now while the answer bucket allows, else one pending
        flag in the paced stream (coalesced: asked a thousand times, sent once)."""
        if self._answers.take(self.clock()):
            self._value(index)
            return
        self.counts["param_answer_coalesced"] += 1
        if len(self._pending) != len(self.params.params):
            self._pending = bytearray(len(self.params.params))
        self._pending[index] = 1

    def stream(self, dt_s: float) -> None:
        """Send pending PARAM_VALUEs at :attr:`PARAM_RATE_HZ`, in index order from the
        stream's cursor (telemetry goes first)."""
        pending = self._pending
        if not any(pending):
            self._credit = 0.0
            return
        self._credit = min(self._credit + dt_s * self.PARAM_RATE_HZ, 10.0)
        n = len(pending)
        while self._credit >= 1.0 and any(pending):
            i = self._cursor % n
            self._cursor = (i + 1) % n
            if pending[i]:
                pending[i] = 0
                if i < len(self.params.params):
                    self._value(i)
                self._credit -= 1.0

    def _error(self, msg: Any | None, name: str, index: int, error: int) -> None:
        """PARAM_ERROR to the requester (broadcast for an outcome that lands later), under
        the answers' rate limit: past it, counted and not sent (a flood of refused sets
        is answered within the stated byte bound; the STATUSTEXT summary still tells)."""
        if not self._answers.take(self.clock()):
            self.counts["param_error_dropped"] += 1
            return
        to = (0, 0) if msg is None else (msg.get_srcSystem(), msg.get_srcComponent())
        self.send(
            mavlink.MAVLink_param_error_message(
                *to, name.encode()[:16], max(-1, min(index, 32767)), error
            )
        )

    def _answered(self, name: str, ok: bool, why: str, msg: Any | None = None) -> None:
        """PARAM_VALUE with the value in force; a refusal also one STATUSTEXT and one
        PARAM_ERROR (an unknown name: DOES_NOT_EXIST and no PARAM_VALUE; read-only;
        else VALUE_OUT_OF_RANGE), so a client that knows PARAM_ERROR stops retrying."""
        p = self.params.get(name)
        if not ok:
            self.counts["refused_value"] += 1
            self.say("warning", f"refused {why}")
            error = DOES_NOT_EXIST if p is None else READ_ONLY if p.readonly else OUT_OF_RANGE
            self._error(msg, name, -1 if p is None else self.params.params.index(p), error)
        if p is not None:
            self.answer(self.params.params.index(p))

    def landed(self, name: str, value: float, ok: bool, why: str) -> None:
        """A pending PARAM_SET's outcome (from the loop's thread): saved, if accepted,
        and answered by :meth:`answer_landed`. Bounded: one entry per parameter at most
        is ever pending."""
        self._landed.append((name, value, ok, f"{name}: {why}"))

    def has_landed(self) -> bool:
        """An outcome is waiting to be answered."""
        return bool(self._landed)

    def answer_landed(self) -> None:
        """Answer every outcome that landed (on disk first, if accepted)."""
        while self._landed:
            name, value, ok, why = self._landed.popleft()
            if ok and self.params.on_change is not None:  # on disk before the answer
                self.params.on_change(name, value)
            self._answered(name, ok, why)
