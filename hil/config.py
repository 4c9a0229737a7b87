"""Configuration: one TOML file read into frozen dataclasses, validated on construction.

Every error names the offending field (``design.ts_s``, ``poles.zeta`` ...)
and is raised as :class:`ConfigError`, which the command line turns into a
one-line message and exit status 2.
"""

from __future__ import annotations

import json
import math
import tempfile
import tomllib
import typing
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

from controller.design import PoleSpec
from controller.poly import DesignError
from hil.mavurl import MavError, parse_url
from plant_sim.glider import GliderParams, ModelError, SliderLimits

#: the largest reference slew rate any setting may ask for (deg/s; the model's check is
#: stricter: hil.onboard.paramcheck.check_reference_rate)
REF_RATE_MAX_DPS = 20.0


class ConfigError(ValueError):
    """Invalid configuration; the message names the field."""


#: Control periods a design is made for (s): 1 kHz to one a minute.
MIN_PERIOD_S, MAX_PERIOD_S = 1e-3, 60.0
#: The longest input delay a design takes, in periods (its polynomials grow with it).
MAX_DELAY_SAMPLES = 20


def nyquist_hz(ts_s: float) -> float:
    return 0.5 / ts_s


def check_tone(freq_hz: float, ts_s: float, name: str, ts_name: str) -> None:
    """Refuse a tone that is not finite, not > 0, or at or above Nyquist (it would alias).

    ``name`` and ``ts_name`` are how the caller's user calls the two values
    (``design.disturbance_hz``, ``--ts``, ``RS_TONE_HZ`` ...)."""
    if not (isinstance(freq_hz, int | float) and math.isfinite(freq_hz) and freq_hz > 0):
        raise ConfigError(f"{name} must be a frequency > 0 Hz, not {freq_hz!r}")
    ny = nyquist_hz(ts_s)
    if freq_hz >= ny:
        raise ConfigError(
            f"{name} = {freq_hz:g} Hz is at or above the Nyquist frequency {ny:g} Hz"
            f" of {ts_name} = {ts_s:g} s: it would alias; choose a tone below {ny:g} Hz"
        )


@dataclass(frozen=True, slots=True)
class SupervisorConfig:
    """Failsafe and mode policy (``[supervisor]``).

    Parameters
    ----------
    stale_periods : pitch older than this many periods is stale (failsafe).
    rs_disturbance_hz : the fixed internal model of mode RS (below the loop's Nyquist).
    failsafe_on_board_fault : a sensor, slider or bus fault flag from the board
        triggers the failsafe.
    resume_after_bus_recovery : when the CAN bus comes back from bus-off, go back
        to the mode that was active before it (default False: the failsafe latches
        until an operator selects a mode, as for every other failsafe).
    gcs_loss_failsafe_s : losing the ground station for this long triggers the
        failsafe. None (default): a glider is out of contact for hours at a time,
        and that is normal.
    pitch_ref_rate_dps : the slew-rate limit (deg/s) through which the operator's
        reference (this file's trim at start, PITCH_REF_DEG) reaches the controllers in a
        controller mode: a step becomes a ramp at this rate (in FAILSAFE the reference
        is taken at once). The start value of the parameter PITCH_REF_RATE; range
        (0, 20], and checked on the model when the loop is built (its ramp may ask at
        most a quarter of the slider's speed limit: :mod:`hil.onboard.paramcheck`).
    health_window_s, health_error_deg, health_error_frac, health_stop_frac,
    health_rate_frac, health_fallback, health_step_tau_s, health_stop_error_deg : the
        controller health monitor, in every controller mode (PID included). Over the
        last ``health_window_s`` (after as long again since the mode started), if
        ``|pitch - reference|`` exceeded its allowance (``health_error_deg`` plus the
        last reference step, decaying with ``health_step_tau_s``: the transient a step
        of that size is allowed) for more than ``health_error_frac`` of the samples, or
        the command sat at a slider stop with more than ``health_stop_error_deg`` of
        error more than ``health_stop_frac`` of them, or moved at the slider's rate
        limit more than ``health_rate_frac`` of them, the supervisor leaves the mode,
        says why in one STATUSTEXT, and stays out until an operator chooses again: RS
        and ADAPTIVE_RS for ``health_fallback`` (PID or FAILSAFE), PID for FAILSAFE
        (the fixed law a failing adaptive one falls back to; when it fails too the
        model is wrong and the slider's safe position is the safe choice). Detection
        bound: an error that stays over its allowance trips within
        ``health_error_frac * health_window_s`` plus one period (30 s by default), and
        never sooner than ``2 * health_window_s`` after the mode started. The defaults
        are the robustness sweep's own line between bounded and unstable
        (docs/robustness.md): every stable run there keeps its error under 10 deg once
        settled; every limit cycle sits at the stops more than 20 % or at the rate limit
        more than 50 % of the
        time. ``health_window_s = 0`` turns the monitor off.
    """

    stale_periods: float = 3.0
    rs_disturbance_hz: float = 0.05
    failsafe_on_board_fault: bool = True
    gcs_loss_failsafe_s: float | None = None
    resume_after_bus_recovery: bool = False
    pitch_ref_rate_dps: float = 2.0
    health_window_s: float = 60.0
    health_error_deg: float = 10.0
    health_error_frac: float = 0.5
    health_stop_frac: float = 0.2
    health_rate_frac: float = 0.5
    health_fallback: str = "PID"
    health_step_tau_s: float = 20.0
    health_stop_error_deg: float = 3.0

    def __post_init__(self) -> None:
        if not self.health_window_s >= 0:
            raise ConfigError("supervisor.health_window_s must be >= 0 (0: no monitor)")
        if not self.health_error_deg > 0:
            raise ConfigError("supervisor.health_error_deg must be > 0")
        for name in ("health_error_frac", "health_stop_frac", "health_rate_frac"):
            if not 0 < getattr(self, name) <= 1:
                raise ConfigError(f"supervisor.{name} must lie in (0, 1]")
        if not self.health_step_tau_s > 0:
            raise ConfigError("supervisor.health_step_tau_s must be > 0")
        if not self.health_stop_error_deg >= 0:
            raise ConfigError("supervisor.health_stop_error_deg must be >= 0")
        if self.health_fallback not in ("PID", "FAILSAFE"):
            raise ConfigError("supervisor.health_fallback must be PID or FAILSAFE")
        if not 0 < self.pitch_ref_rate_dps <= REF_RATE_MAX_DPS:
            raise ConfigError(
                f"supervisor.pitch_ref_rate_dps must lie in (0, {REF_RATE_MAX_DPS:g}] deg/s"
            )
        if not self.stale_periods >= 1.0:
            raise ConfigError("supervisor.stale_periods must be >= 1")
        if not self.rs_disturbance_hz > 0:
            raise ConfigError("supervisor.rs_disturbance_hz must be > 0")
        if self.gcs_loss_failsafe_s is not None and not self.gcs_loss_failsafe_s > 0:
            raise ConfigError("supervisor.gcs_loss_failsafe_s must be > 0 (or absent)")


@dataclass(frozen=True, slots=True)
class DesignConfig:
    """What ``hil design`` and the controllers are designed from."""

    ts_s: float = 1.0
    disturbance_hz: float = 0.05
    theta_trim_deg: float = -17.0
    delay_s: float = 0.0
    notch_rate_rad_s: float | None = None
    #: the board's pitch sensor: "none" (at the sampling instant) or "mean" (averaged over
    #: the period: hil plant --pitch-filter mean); the model the design uses holds its lag
    pitch_filter: str = "none"

    def __post_init__(self) -> None:
        if self.pitch_filter not in ("none", "mean"):
            raise ConfigError(
                f'design.pitch_filter must be "none" or "mean", not {_show(self.pitch_filter)}'
            )
        if self.pitch_filter == "mean" and self.delay_s:
            raise ConfigError("design.pitch_filter mean with design.delay_s is not modelled")
        if not (math.isfinite(self.ts_s) and MIN_PERIOD_S <= self.ts_s <= MAX_PERIOD_S):
            raise ConfigError(
                f"design.ts_s must be a period in [{MIN_PERIOD_S:g}, {MAX_PERIOD_S:g}] s"
            )
        if not (math.isfinite(self.disturbance_hz) and self.disturbance_hz > 0):
            raise ConfigError("design.disturbance_hz must be > 0")
        if not abs(self.theta_trim_deg) < 80:
            raise ConfigError("design.theta_trim_deg must lie within (-80, 80)")
        if not (math.isfinite(self.delay_s) and self.delay_s >= 0):
            raise ConfigError("design.delay_s must be >= 0")
        if self.delay_s > MAX_DELAY_SAMPLES * self.ts_s:
            # the design's polynomials grow with the delay in samples: bound them
            raise ConfigError(
                f"design.delay_s {self.delay_s:g} s is more than {MAX_DELAY_SAMPLES} periods"
                f" of design.ts_s {self.ts_s:g} s"
            )
        if self.notch_rate_rad_s is not None and not self.notch_rate_rad_s > 0:
            raise ConfigError("design.notch_rate_rad_s must be > 0 (or absent for the FIR Q)")


@dataclass(frozen=True, slots=True)
class AdaptiveConfig:
    """The adaptive RS scheme (``[adaptive]``): ``robust`` (the default: shaped central
    design, tone tracker, guarded notches; docs/design.md) or ``paper`` (the seed's
    algorithm, which reproduces its Table 2); ``tones``: how many the robust tracker
    follows at once (1-3)."""

    method: str = "robust"
    tones: int = 3

    def __post_init__(self) -> None:
        if self.method not in ("robust", "paper"):
            raise ConfigError(
                f'adaptive.method must be "robust" or "paper", not {_show(self.method)}'
            )
        if self.tones not in (1, 2, 3):
            raise ConfigError("adaptive.tones must be 1, 2 or 3")


@dataclass(frozen=True, slots=True)
class LoopConfig:
    """The onboard loop (``hil run``)."""

    period_s: float = 0.1
    clock: str = "realtime"
    realtime_priority: int | None = None
    initial_mode: str = "FAILSAFE"

    def __post_init__(self) -> None:
        if not (math.isfinite(self.period_s) and MIN_PERIOD_S <= self.period_s <= MAX_PERIOD_S):
            raise ConfigError(
                f"loop.period_s must be a period in [{MIN_PERIOD_S:g}, {MAX_PERIOD_S:g}] s"
            )
        if self.clock not in ("realtime", "lockstep"):
            raise ConfigError("loop.clock must be 'realtime' or 'lockstep'")
        if self.realtime_priority is not None and not 1 <= self.realtime_priority <= 99:
            raise ConfigError("loop.realtime_priority must lie in 1..99")
        if self.initial_mode not in ("FAILSAFE", "PID", "RS", "ADAPTIVE_RS"):
            raise ConfigError("loop.initial_mode must be FAILSAFE, PID, RS or ADAPTIVE_RS")


@dataclass(frozen=True, slots=True)
class MavlinkConfig:
    """The ground-station link."""

    url: str = "udpout:127.0.0.1:14550"
    system_id: int = 1
    component_id: int = 1
    key_file: str | None = None
    #: "on" (the default): ``hil run`` needs ``key_file``; "off": the link is unsigned
    #: on purpose (a simulator on loopback), said at start and every minute over MAVLink
    signing: str = "on"
    tlog: str | None = None
    attitude_rate_hz: float = 10.0
    #: where the outgoing signing timestamp is kept across restarts (default: beside
    #: persist.path, when both signing and persistence are on)
    signing_timestamp_file: str | None = None
    #: CAN over MAVLink (MAV_CMD_CAN_FORWARD): a ground-station tool may watch the bus
    can_forward: bool = False
    #: the folder whose run folders the vehicle serves over the log protocol (default:
    #: the folder holding ``hil run --out DIR``; neither: no logs; docs/logs.md)
    logs_dir: str | None = None
    #: the log download's budget on the link (bytes a second, LOG_ENTRY and LOG_DATA)
    log_rate_bytes_s: float = 20_000.0

    def __post_init__(self) -> None:
        try:
            parse_url(self.url)
        except MavError as exc:
            raise ConfigError(f"mavlink.url: {exc}") from exc
        if not 1 <= self.system_id <= 255 or not 0 <= self.component_id <= 255:
            raise ConfigError("mavlink.system_id must be 1..255 and mavlink.component_id 0..255")
        if not 0 < self.attitude_rate_hz <= 50:
            raise ConfigError("mavlink.attitude_rate_hz must lie in (0, 50]")
        if self.signing not in ("on", "off"):
            raise ConfigError("mavlink.signing must be 'on' or 'off'")
        if not 200.0 <= self.log_rate_bytes_s <= 10_000_000.0:  # NaN fails too
            raise ConfigError("mavlink.log_rate_bytes_s must lie in [200, 1e7]")
        if self.signing == "off" and self.key_file:
            raise ConfigError(
                "mavlink.signing = 'off' with a mavlink.key_file: remove one of the two"
            )


@dataclass(frozen=True, slots=True)
class RecordConfig:
    """Rerun recording: ``rrd`` (save to ``path``), ``spawn``, ``serve`` or ``none``.

    ``max_file_mb``: with ``rrd``, start a new file (``path`` with -0001, -0002, ...
    before the suffix, one recording id for all) once the present one passes this size;
    ``keep_files``: how many of those to keep, the oldest removed first. Unset: one file
    that grows (about 44 MB an hour at 10 Hz).
    """

    sink: str = "none"
    path: str = "runs/recording.rrd"
    max_file_mb: float | None = None
    keep_files: int = 24
    #: the run folder's tick record stops growing at this size (MB; docs/replay.md)
    ticks_max_mb: float = 256.0
    #: where ``serve`` listens; Rerun 0.41 can only listen on every interface, so
    #: ``serve`` needs this set to "0.0.0.0" to say that this is wanted
    serve_bind: str = "127.0.0.1"

    def __post_init__(self) -> None:
        if self.sink not in ("none", "rrd", "spawn", "serve"):
            raise ConfigError("record.sink must be none, rrd, spawn or serve")
        if self.sink == "serve" and self.serve_bind != "0.0.0.0":
            raise ConfigError(
                f"record.sink = serve would listen on every interface (Rerun 0.41 cannot bind"
                f" to record.serve_bind = {self.serve_bind}): set record.serve_bind ="
                ' "0.0.0.0" to accept that, or record to a file (sink = "rrd")'
            )
        if self.max_file_mb is not None and not self.max_file_mb > 0:
            raise ConfigError("record.max_file_mb must be > 0 (or absent)")
        if not (isinstance(self.keep_files, int) and self.keep_files >= 1):
            raise ConfigError("record.keep_files must be an integer >= 1")
        if not (math.isfinite(self.ticks_max_mb) and self.ticks_max_mb > 0):
            raise ConfigError("record.ticks_max_mb must be > 0")


@dataclass(frozen=True, slots=True)
class PersistConfig:
    """Operator changes that survive a restart (see hil/persist.py).

    ``path``: the JSON file of tuned parameters and the last mode (none: nothing
    persists). ``restart_policy``: ``failsafe`` (default) starts in loop.initial_mode
    whatever the file says; ``resume`` starts in the mode the file records.
    """

    path: str | None = None
    restart_policy: str = "failsafe"

    def __post_init__(self) -> None:
        if self.restart_policy not in ("failsafe", "resume"):
            raise ConfigError("persist.restart_policy must be 'failsafe' or 'resume'")
        if self.path is not None and (not isinstance(self.path, str) or not self.path):
            raise ConfigError("persist.path must be a file path")


@dataclass(frozen=True, slots=True)
class Config:
    """The whole file."""

    design: DesignConfig = field(default_factory=DesignConfig)
    adaptive: AdaptiveConfig = field(default_factory=AdaptiveConfig)
    poles: PoleSpec = field(default_factory=PoleSpec)
    glider: GliderParams = field(default_factory=GliderParams)
    can: dict[str, Any] = field(default_factory=dict)
    loop: LoopConfig = field(default_factory=LoopConfig)
    mavlink: MavlinkConfig = field(default_factory=MavlinkConfig)
    supervisor: SupervisorConfig = field(default_factory=SupervisorConfig)
    record: RecordConfig = field(default_factory=RecordConfig)
    persist: PersistConfig = field(default_factory=PersistConfig)


def _show(value: Any) -> str:
    """A value as the TOML file spells it."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return '"' + value + '"'
    if isinstance(value, dict):
        return "a table"
    if isinstance(value, list):
        return "a list"
    return repr(value)


_KINDS: dict[str, tuple[str, tuple[type, ...]]] = {
    "float": ("a number", (int, float)),
    "int": ("a whole number", (int,)),
    "bool": ("true or false", (bool,)),
    "str": ("a string", (str,)),
}


def _check_type(name: str, hint: Any, value: Any) -> Any:
    """``value`` as field ``name`` of type ``hint`` wants it, or ConfigError naming it."""
    args = typing.get_args(hint)
    if args and type(None) in args:  # X | None: TOML has no null, so only X is possible
        hint = next(a for a in args if a is not type(None))
    if typing.get_origin(hint) is tuple:  # poles.direct: [[re, im], ...]
        if not isinstance(value, list) or not all(
            isinstance(z, list)
            and len(z) == 2
            and all(isinstance(c, int | float) and not isinstance(c, bool) for c in z)
            for z in value
        ):
            raise ConfigError(f"{name} must be a list of [real, imaginary] pairs")
        return tuple(complex(re, im) for re, im in value)
    kind = getattr(hint, "__name__", str(hint))
    if kind not in _KINDS:
        return value
    what, types = _KINDS[kind]
    if (isinstance(value, bool) and kind != "bool") or not isinstance(value, types):
        raise ConfigError(f"{name} must be {what}, not {_show(value)}")
    if kind == "float":
        number = float(typing.cast(float, value))
        if not math.isfinite(number):
            raise ConfigError(f"{name} must be a finite number, not {_show(value)}")
        return number
    return value


def _build(cls: Any, table: dict[str, Any], section: str) -> Any:
    if not isinstance(table, dict):
        raise ConfigError(f"[{section}] must be a table, not {_show(table)}")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in fields(cls) if f.init}
    args: dict[str, Any] = {}
    for key, value in table.items():
        if key not in names:
            raise ConfigError(f"{section}.{key} is not a known setting")
        args[key] = _check_type(f"{section}.{key}", hints.get(key), value)
    try:
        return cls(**args)
    except (ConfigError, ModelError, DesignError, ValueError, TypeError) as exc:
        msg = str(exc)
        raise ConfigError(msg if section in msg else f"{section}: {msg}") from exc


def load(path: str | Path | None) -> Config:
    """Read and validate a configuration file (``None``: all defaults)."""
    if path is None:
        return Config()
    try:
        data = tomllib.loads(Path(path).read_text())
    except FileNotFoundError as exc:
        raise ConfigError(f"configuration file not found: {path}") from exc
    except IsADirectoryError as exc:
        raise ConfigError(f"configuration file {path} is a folder") from exc
    except OSError as exc:
        raise ConfigError(f"configuration file {path}: {exc.strerror}") from exc
    except UnicodeDecodeError as exc:
        raise ConfigError(f"configuration file {path}: not UTF-8 text") from exc
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from exc
    known = {
        "design",
        "adaptive",
        "poles",
        "glider",
        "can",
        "loop",
        "mavlink",
        "supervisor",
        "record",
        "persist",
    }
    for key in data:
        if key not in known:
            raise ConfigError(f"[{key}] is not a known section")
    design = _build(DesignConfig, data.get("design", {}), "design")
    poles = _build(PoleSpec, data.get("poles", {}), "poles")
    gl = data.get("glider", {})
    if not isinstance(gl, dict):
        raise ConfigError(f"[glider] must be a table, not {_show(gl)}")
    gl = dict(gl)
    slider = _build(SliderLimits, gl.pop("slider", {}), "glider.slider")
    glider = _build(GliderParams, {**gl, "slider": slider}, "glider")
    can_table = data.get("can", {})
    if not isinstance(can_table, dict) or (can_table and "interface" not in can_table):
        raise ConfigError("[can] must be a table with at least can.interface")
    loop = _build(LoopConfig, data.get("loop", {}), "loop")
    supervisor = _build(SupervisorConfig, data.get("supervisor", {}), "supervisor")
    check_tone(design.disturbance_hz, design.ts_s, "design.disturbance_hz", "design.ts_s")
    check_tone(
        supervisor.rs_disturbance_hz, loop.period_s, "supervisor.rs_disturbance_hz", "loop.period_s"
    )
    return Config(
        design=design,
        adaptive=_build(AdaptiveConfig, data.get("adaptive", {}), "adaptive"),
        poles=poles,
        glider=glider,
        can=dict(can_table),
        loop=loop,
        mavlink=_build(MavlinkConfig, data.get("mavlink", {}), "mavlink"),
        supervisor=supervisor,
        record=_build(RecordConfig, data.get("record", {}), "record"),
        persist=_build(PersistConfig, data.get("persist", {}), "persist"),
    )


def _toml_value(value: Any) -> str:
    """One value as TOML spells it (floats exactly: Python's repr round-trips)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int | float):
        return repr(value)
    if isinstance(value, str):
        return json.dumps(value)  # a TOML basic string: JSON's escapes are TOML's
    if isinstance(value, tuple | list):
        if all(isinstance(v, complex) for v in value):  # poles.direct: [[re, im], ...]
            return "[" + ", ".join(f"[{v.real!r}, {v.imag!r}]" for v in value) + "]"
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    raise ConfigError(f"cannot write {value!r} as TOML")


def _toml_table(name: str, obj: Any) -> list[str]:
    items = (
        [(f.name, getattr(obj, f.name)) for f in fields(obj) if f.init]
        if not isinstance(obj, dict)
        else list(obj.items())
    )
    lines, subs = [f"[{name}]"], []
    for key, value in items:
        if value is None:  # TOML has no null: an absent key is the None default
            continue
        if isinstance(value, dict) or hasattr(value, "__dataclass_fields__"):
            subs.append((f"{name}.{key}", value))
            continue
        lines.append(f"{key} = {_toml_value(value)}")
    for sub_name, sub in subs:
        lines += ["", *_toml_table(sub_name, sub)]
    return lines


def to_toml(cfg: Config) -> str:
    """``cfg`` as a configuration file that :func:`load` reads back equal to ``cfg``
    (a run folder's ``config.toml``: the configuration in force, overrides included).
    Every field is written, so a later change of a default does not change the run."""
    lines = ["# the configuration in force at the start of the run (written by hil)"]
    for f in fields(cfg):
        value = getattr(cfg, f.name)
        if isinstance(value, dict) and not value:
            continue
        lines += ["", *_toml_table(f.name, value)]
    return "\n".join(lines) + "\n"


def load_over(base: str | Path, override: str | Path) -> Config:
    """The configuration ``base`` with the tables of ``override`` laid over it (each key
    of ``override`` replaces ``base``'s, the rest kept): a what-if's changed controller.
    ConfigError names the file and field, as :func:`load` does."""
    load(override)  # its own errors first, named by its path
    data = tomllib.loads(Path(base).read_text())
    over = tomllib.loads(Path(override).read_text())

    def lay(into: dict[str, Any], top: dict[str, Any]) -> None:
        for key, value in top.items():
            if isinstance(value, dict) and isinstance(into.get(key), dict):
                lay(into[key], value)
            else:
                into[key] = value

    lay(data, over)
    lines = []
    for name, table in data.items():
        lines += ["", *_toml_table(name, table)]
    with tempfile.NamedTemporaryFile("w", suffix=".toml", delete=False) as f:
        f.write("\n".join(lines) + "\n")
    try:
        return load(f.name)
    finally:
        Path(f.name).unlink(missing_ok=True)
