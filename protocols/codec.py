"""The one CAN codec both sides use: frames of ``protocols/petrel.dbc`` to and from dataclasses.

The DBC is the single source of ids, scaling, units and ranges. Every frame
carries an AUTOSAR E2E profile 2 protection: CRC-8 (0x2F polynomial) in byte 0
over bytes 1-7 and the message's ``E2EDataId`` DBC attribute, and a 4-bit
rolling counter in the low nibble of byte 1.

Encoding is strict: an out-of-range or non-finite value raises
:class:`EncodeError`. Decoding never raises: a malformed frame returns
``None`` and is counted in :attr:`Decoder.drops` under one of
:data:`DROP_CATEGORIES`. Pure functions and small state, no sockets.
"""

from __future__ import annotations

import functools
import math
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, fields
from importlib import resources
from typing import Any, ClassVar

import cantools
import cantools.autosar
from cantools.database.can import Database, Message

#: Why a frame was dropped. The same names are used in tests, logs and docs.
DROP_CATEGORIES = (
    "unknown_id",
    "extended_id",
    "remote_frame",
    "error_frame",
    "bad_dlc",
    "bad_crc",
    "repeated_counter",
    "skipped_counter",
    "out_of_range",
    "implausible",
)


#: The simulator's injectable faults: name -> (effect, default parameter or None).
#: FAULT_INJECT carries a fault's code, its position here counted from 1.
FAULT_EFFECTS: dict[str, tuple[str, float | None]] = {
    "pitch_off": ("the pitch sensor stops: no PITCH_STATE frames", None),
    "pitch_stuck": ("the sensor repeats the value it had when the fault began", None),
    "pitch_garbage": ("PITCH_STATE frames carry random bytes (they fail the CRC)", None),
    "pitch_delayed": ("the measurement is `param` periods old", 3.0),
    "pitch_intermittent": ("each PITCH_STATE is lost with probability `param`", 0.3),
    "slider_stuck": ("the slider does not move", None),
    "slider_slow": ("the slider's speed limit is multiplied by `param`", 0.2),
    "can_error": (
        "protocol errors: an error-passive error frame after each frame (classes CRTL and PROT)",
        None,
    ),
    "bus_off": (
        "the bus fails: CAN_ERR_BUSOFF, then nothing is sent or heard, for `param` s of"
        " simulated time (0: until cleared; the kernel's restart-ms), then CAN_ERR_RESTARTED",
        None,
    ),
    "silent_frozen": (
        "silent: the pitch repeats the value it had when the fault began; the rate, the"
        " frames and the status stay good",
        None,
    ),
    "silent_bias": (
        "silent: the pitch steps by `param` deg (up) when the fault begins; the status says"
        " nothing",
        2.0,
    ),
    "silent_drift": (
        "silent: the pitch drifts up by `param` deg/min from when the fault began; the"
        " status says nothing",
        6.0,
    ),
}
FAULTS = tuple(FAULT_EFFECTS)
#: Faults the board does not report (SLIDER_STATUS SensorFault stays clear): only the
#: vehicle's own checks can see them.
SILENT_SENSOR_FAULTS = ("silent_frozen", "silent_bias", "silent_drift")
FAULT_CODES = {name: i + 1 for i, name in enumerate(FAULTS)}


class EncodeError(ValueError):
    """A value that the DBC does not admit (out of range, non-finite, unknown field)."""


@functools.cache
def database() -> Database:
    """The Petrel DBC, loaded once (strict: overlapping signals are an error)."""
    text = resources.files("protocols").joinpath("petrel.dbc").read_text()
    db = cantools.database.load_string(text, database_format="dbc", strict=True)
    assert isinstance(db, Database)
    return db


def _crc8_h2f_table() -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = ((crc << 1) ^ 0x2F) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
        table.append(crc)
    return tuple(table)


_CRC_TABLE = _crc8_h2f_table()


def e2e_crc(payload: bytes | bytearray, did: int) -> int:
    """AUTOSAR E2E profile 2 CRC: CRC-8H2F (poly 0x2F, init and xor-out 0xFF) over
    bytes 1.. of the payload followed by the data id. Table-driven; the tests check
    it against ``cantools.autosar.compute_profile2_crc``."""
    crc = 0xFF
    table = _CRC_TABLE
    for b in payload[1:]:
        crc = table[crc ^ b]
    crc = table[crc ^ (did & 0xFF)]
    return crc ^ 0xFF


def data_id(msg: Message) -> int:
    """The E2E data id of a message (DBC attribute ``E2EDataId``)."""
    assert msg.dbc is not None
    return int(msg.dbc.attributes["E2EDataId"].value)


def cycle_time_ms(msg: Message) -> int:
    """Nominal period from the DBC (``GenMsgCycleTime``; 0: event-driven)."""
    assert msg.dbc is not None
    attr = msg.dbc.attributes.get("GenMsgCycleTime")
    return int(attr.value) if attr is not None else 0


# --- the frames as data ---------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class PitchState:
    """Board -> controller, once per control period."""

    NAME: ClassVar[str] = "PITCH_STATE"
    SIGNALS: ClassVar[dict[str, str]] = {
        "pitch_rad": "PitchAngle",
        "rate_rad_s": "PitchRate",
        "seq": "SeqNo",
        "sample_time_ms": "SampleTime",
    }
    pitch_rad: float
    rate_rad_s: float
    seq: int
    sample_time_ms: int


@dataclass(frozen=True, slots=True)
class SliderSetpoint:
    """Controller -> board, in answer to a PitchState."""

    NAME: ClassVar[str] = "SLIDER_SETPOINT"
    SIGNALS: ClassVar[dict[str, str]] = {
        "cmd_m": "SliderCmd",
        "answers_seq": "AnswersSeq",
        "mode": "Mode",
        "latency_us": "ControlLatency",
    }
    cmd_m: float
    answers_seq: int
    mode: int
    latency_us: int = 0


@dataclass(frozen=True, slots=True)
class SliderStatus:
    """Board -> controller: slider state and fault flags."""

    NAME: ClassVar[str] = "SLIDER_STATUS"
    SIGNALS: ClassVar[dict[str, str]] = {
        "pos_m": "SliderPos",
        "vel_m_s": "SliderVel",
        "at_min": "AtMin",
        "at_max": "AtMax",
        "watchdog_fault": "WatchdogFault",
        "sensor_fault": "SensorFault",
        "slider_fault": "SliderFault",
        "bus_fault": "BusFault",
        "fault_code": "FaultCode",
    }
    pos_m: float
    vel_m_s: float
    at_min: bool = False
    at_max: bool = False
    watchdog_fault: bool = False
    sensor_fault: bool = False
    slider_fault: bool = False
    bus_fault: bool = False
    fault_code: int = 0


@dataclass(frozen=True, slots=True)
class BoardHeartbeat:
    NAME: ClassVar[str] = "BOARD_HEARTBEAT"
    SIGNALS: ClassVar[dict[str, str]] = {"state": "State", "uptime_s": "Uptime"}
    state: int
    uptime_s: float


@dataclass(frozen=True, slots=True)
class ControllerHeartbeat:
    NAME: ClassVar[str] = "CONTROLLER_HEARTBEAT"
    SIGNALS: ClassVar[dict[str, str]] = {"state": "State", "uptime_s": "Uptime"}
    state: int
    uptime_s: float


@dataclass(frozen=True, slots=True)
class FaultInject:
    """Tool -> simulated board: switch a named fault on or off."""

    NAME: ClassVar[str] = "FAULT_INJECT"
    SIGNALS: ClassVar[dict[str, str]] = {"fault": "Fault", "enable": "Enable", "param": "Param"}
    fault: int
    enable: bool
    param: float = 0.0


Frame = (
    PitchState | SliderSetpoint | SliderStatus | BoardHeartbeat | ControllerHeartbeat | FaultInject
)
FRAME_TYPES: tuple[type[Any], ...] = (
    PitchState,
    SliderSetpoint,
    SliderStatus,
    BoardHeartbeat,
    ControllerHeartbeat,
    FaultInject,
)
_BY_NAME = {t.NAME: t for t in FRAME_TYPES}


def frame_id(kind: type[Any]) -> int:
    """Arbitration id of a frame type, from the DBC."""
    return int(database().get_message_by_name(kind.NAME).frame_id)


# --- encoding -------------------------------------------------------------------------


def encode(frame: Frame, counter: int) -> tuple[int, bytes]:
    """(arbitration id, 8 data bytes) of ``frame`` with E2E counter and CRC applied.

    Raises
    ------
    EncodeError
        For a non-finite or out-of-range value, or a counter outside 0..15.
    """
    if not 0 <= counter <= 15:
        raise EncodeError("the E2E counter is 4 bits (0..15)")
    msg, did, limits = _layout(frame.NAME)
    values: dict[str, float | int] = {"Crc": 0, "Counter": counter}
    for fname, sig_name, lo, hi in limits:
        v = getattr(frame, fname)
        if isinstance(v, bool):
            v = int(v)
        if not math.isfinite(v):
            raise EncodeError(f"{frame.NAME}.{fname} is not finite")
        if not lo <= v <= hi:
            raise EncodeError(f"{frame.NAME}.{fname} = {v} outside the DBC range [{lo}, {hi}]")
        values[sig_name] = v
    try:
        payload = bytearray(msg.encode(values, scaling=True, padding=False, strict=False))
    except (cantools.database.EncodeError, ValueError, KeyError) as exc:
        raise EncodeError(f"{frame.NAME}: {exc}") from exc
    payload[0] = e2e_crc(payload, did)
    return int(msg.frame_id), bytes(payload)


@functools.cache
def _layout(name: str) -> tuple[Message, int, tuple[tuple[str, str, float, float], ...]]:
    """Per frame type: the DBC message, its data id, and (field, signal, min, max)."""
    msg = database().get_message_by_name(name)
    kind = _BY_NAME[name]
    limits = []
    for fname, sig_name in kind.SIGNALS.items():
        sig = msg.get_signal_by_name(sig_name)
        lo = -math.inf if sig.minimum is None else float(sig.minimum)
        hi = math.inf if sig.maximum is None else float(sig.maximum)
        limits.append((fname, sig_name, lo, hi))
    return msg, data_id(msg), tuple(limits)


class Sender:
    """Keeps one rolling E2E counter per frame type."""

    def __init__(self) -> None:
        self._counters: dict[str, int] = {}

    def encode(self, frame: Frame) -> tuple[int, bytes]:
        c = self._counters.get(frame.NAME, 0)
        self._counters[frame.NAME] = (c + 1) % 16
        return encode(frame, c)


# --- decoding -------------------------------------------------------------------------


#: ``plausible(previous, new)``: may ``new`` follow the last accepted frame of its type?
Plausibility = Callable[[Any, Any], bool]


class Decoder:
    """Stateful, never-raising decoder with named drop counters: an AUTOSAR E2E
    receiver that a babbling node cannot steer.

    A frame whose CRC and ranges are good is accepted only if its counter follows
    the last *accepted* frame of its id by 1..``max_counter_delta`` steps and, where
    a plausibility check is given for its type, the check passes against the last
    accepted frame. A frame that fails either is dropped (``repeated_counter``,
    ``skipped_counter``, ``implausible``) and changes nothing: a valid-CRC frame with
    a wrong counter no longer resynchronises the receiver, so it costs the genuine
    stream nothing. The receiver re-synchronises only on ``resync_after``
    consecutive dropped frames that are consistent with each other (each counter
    one step on, each plausible after the one before), with no accepted frame
    between them: a stream that really moved on (frames lost, a restart) is taken
    back after ``resync_after`` frames; random babble never forms such a chain.
    """

    def __init__(
        self,
        *,
        max_counter_delta: int = 1,
        resync_after: int = 2,
        plausible: dict[str, Plausibility] | None = None,
    ) -> None:
        if not 1 <= max_counter_delta <= 14:
            raise ValueError("max_counter_delta must lie in 1..14")
        if not resync_after >= 1:
            raise ValueError("resync_after must be >= 1")
        self.max_counter_delta = max_counter_delta
        self.resync_after = resync_after
        self.plausible = dict(plausible or {})
        self.drops: Counter[str] = Counter()
        self.accepted: Counter[str] = Counter()
        self.resyncs = 0
        self._last_counter: dict[int, int] = {}
        self._last_frame: dict[int, Any] = {}
        self._chain: dict[int, tuple[int, Any, int]] = {}  # id -> (counter, frame, length)
        self._by_id = {m.frame_id: m for m in database().messages}

    def _drop(self, why: str) -> None:
        self.drops[why] += 1

    def decode(
        self,
        arbitration_id: int,
        data: bytes | bytearray,
        *,
        is_extended_id: bool = False,
        is_remote_frame: bool = False,
        is_error_frame: bool = False,
    ) -> Frame | None:
        """The frame, or None (and a drop counted) if it is malformed in any way."""
        if is_error_frame:
            self._drop("error_frame")
            return None
        if is_remote_frame:
            self._drop("remote_frame")
            return None
        if is_extended_id:
            self._drop("extended_id")
            return None
        msg = self._by_id.get(arbitration_id)
        if msg is None:
            self._drop("unknown_id")
            return None
        if len(data) != msg.length:
            self._drop("bad_dlc")
            return None
        payload = bytes(data)
        if e2e_crc(payload, data_id(msg)) != payload[0]:
            self._drop("bad_crc")
            return None
        counter = payload[1] & 0x0F
        try:
            values = msg.decode(payload, decode_choices=False, scaling=True)
        except Exception:  # cantools fails only on a short payload; none may escape
            self._drop("bad_dlc")
            return None
        kind = _BY_NAME[msg.name]
        args: dict[str, Any] = {}
        for field_name, sig_name in kind.SIGNALS.items():
            v = float(values[sig_name])  # type: ignore[arg-type]
            sig = msg.get_signal_by_name(sig_name)
            half = 0.5 * float(sig.scale)
            # integer-coded signals cannot carry NaN; a non-finite value is out of range
            if (
                not math.isfinite(v)
                or (sig.minimum is not None and v < sig.minimum - half)
                or (sig.maximum is not None and v > sig.maximum + half)
            ):
                self._drop("out_of_range")
                return None
            args[field_name] = v
        frame = _build(kind, args)
        return self._sequence(arbitration_id, msg.name, counter, frame)

    def _sequence(self, arb: int, name: str, counter: int, frame: Frame) -> Frame | None:
        """The E2E state machine: accept, drop, or re-synchronise (see the class)."""
        check = self.plausible.get(name)
        last = self._last_counter.get(arb)
        prev = self._last_frame.get(arb)
        why = ""
        if last is not None:
            delta = (counter - last) % 16
            if delta == 0:
                why = "repeated_counter"
            elif delta > self.max_counter_delta:
                why = "skipped_counter"
        if not why and check is not None and prev is not None and not check(prev, frame):
            why = "implausible"
        if why:
            self._drop(why)
            chain = self._chain.get(arb)
            if (
                chain is not None
                and (counter - chain[0]) % 16 == 1
                and (check is None or check(chain[1], frame))
            ):
                chain = (counter, frame, chain[2] + 1)
            else:
                chain = (counter, frame, 1)
            self._chain[arb] = chain
            if chain[2] < self.resync_after:
                return None
            self.drops[why] -= 1  # taken back: this frame is accepted after all
            if self.drops[why] == 0:
                del self.drops[why]
            self.resyncs += 1
        self._chain.pop(arb, None)
        self._last_counter[arb] = counter
        self._last_frame[arb] = frame
        self.accepted[name] += 1
        return frame


def _build(kind: type[Any], args: dict[str, Any]) -> Frame:
    out: dict[str, Any] = {}
    for f in fields(kind):
        v = args[f.name]
        if f.type in ("int", int):
            out[f.name] = round(v)
        elif f.type in ("bool", bool):
            out[f.name] = bool(round(v))
        else:
            out[f.name] = v
    frame: Frame = kind(**out)
    return frame


def round_trip(frame: Frame) -> Frame:
    """What the other side decodes from ``frame``: the wire's quantisation, nothing else."""
    arb, data = encode(frame, 0)
    decoded = Decoder().decode(arb, data)
    assert decoded is not None
    return decoded


def signal_range(kind: type[Any], field_name: str) -> tuple[float, float]:
    """The DBC's [min, max] of one field of a frame type (its physical units)."""
    _msg, _did, limits = _layout(kind.NAME)
    for fname, _sig, lo, hi in limits:
        if fname == field_name:
            return lo, hi
    raise KeyError(f"{kind.NAME} has no field {field_name!r}")


def clamp_to_wire(kind: type[Any], field_name: str, value: float) -> float:
    """``value`` clipped to the range the DBC admits for that field."""
    lo, hi = signal_range(kind, field_name)
    return min(max(value, lo), hi)


def wire_command(u_m: float) -> float:
    """The slider command the board decodes from ``u_m`` (clipped to the DBC range)."""
    sp = round_trip(
        SliderSetpoint(cmd_m=clamp_to_wire(SliderSetpoint, "cmd_m", u_m), answers_seq=0, mode=0)
    )
    assert isinstance(sp, SliderSetpoint)
    return sp.cmd_m


def wire_pitch(y_rad: float) -> float:
    """The pitch the controller decodes from a measurement ``y_rad`` (the DBC's resolution)."""
    ps = round_trip(
        PitchState(
            pitch_rad=clamp_to_wire(PitchState, "pitch_rad", y_rad),
            rate_rad_s=0.0,
            seq=0,
            sample_time_ms=0,
        )
    )
    assert isinstance(ps, PitchState)
    return ps.pitch_rad


def wire_rates(rate_rad_s: Any) -> Any:
    """The pitch rates the controller decodes from an array of rates (the DBC's
    PitchRate scale and range, vectorised for offline runs)."""
    import numpy as np

    msg, _did, _limits = _layout(PitchState.NAME)
    sig = msg.get_signal_by_name(PitchState.SIGNALS["rate_rad_s"])
    lo, hi = signal_range(PitchState, "rate_rad_s")
    scale = float(sig.scale)
    return np.clip(np.round(np.clip(rate_rad_s, lo, hi) / scale) * scale, lo, hi)
