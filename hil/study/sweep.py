"""``hil sweep``: the controllers over many scenarios, offline, on one machine or a Dask cluster.

A scenario file (TOML) holds ``[defaults]``, any number of ``[[scenario]]``,
``[grid]`` tables (or ``[[grid]]``) whose lists are crossed into scenarios
named after their values, and ``[monte_carlo]`` (or ``[[monte_carlo]]``)
blocks of seeded random perturbations of every glider parameter. Every
scenario runs the offline closed loop of :mod:`hil.study.sim` (the nonlinear
plant and the controllers of ``hil paper`` and the vehicle) once per
controller and is reduced to the indices of docs/metrics.md.

The true plant may differ from the model the controllers are built from
(``perturb``); sensor noise, the CAN wire's quantisation and an unmodelled
transport delay act between them. Each scenario's random draws come from its
own ``seed``, so a scenario gives the same numbers wherever it runs.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import tomllib
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from controller.design import delay_margin_s, modulus_margin
from controller.impid import IMPID
from hil.config import ConfigError
from hil.controllers import Controller, LoopSetup, ScheduledRS, make_impid, make_pid, make_rs
from hil.study import metrics, targets
from hil.study.scenarios import REF_DEG, Disturbance, Tone, Wander, WaveSpectrum
from hil.study.sensor import sensor_trips
from hil.study.sim import SimResult, simulate
from hil.study.targets import ES_EQUAL_DEG
from plant_sim.glider import GliderParams, ModelError, trim
from protocols.codec import wire_pitch

CONTROLLERS = ("pid", "adaptive", "rs", "impid")
#: The glider parameters a scenario may perturb (factors on Table 1's values).
PERTURBABLE = tuple(
    f.name
    for f in dataclasses.fields(GliderParams)
    if f.init and f.name != "slider" and f.type in ("float", float)
)
#: A transient has ended when |e| stays within this fraction of the tone's amplitude.
TRANSIENT_BAND = 0.10


# --- the scenario as data ---------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Chirp:
    """A tone whose frequency moves linearly from ``from_hz`` to ``to_hz`` over the run."""

    from_hz: float
    to_hz: float
    deg: float


@dataclass(frozen=True, slots=True)
class Sea:
    """The JONSWAP sea of Case 3 (seeded random phases)."""

    peak_period_s: float = 20.0
    hs_deg: float = 2.0
    seed: int = 20210406


@dataclass(frozen=True, slots=True)
class ScenarioSpec:
    """One scenario, as parsed (SI units except the degrees the file speaks)."""

    name: str
    ts_s: float = 1.0
    duration_s: float = 4000.0
    seed: int = 1
    tones: tuple[Tone, ...] = ()
    chirp: Chirp | None = None
    sea: Sea | None = None
    noise_deg: float = 0.0
    quantise: bool = False
    delay_s: float = 0.0
    perturb: tuple[tuple[str, float], ...] = ()
    #: the name of the ``[hulls]`` entry the perturbation came from ("" if none)
    hull: str = ""
    controllers: tuple[str, ...] = ()
    group: str = "scenarios"
    #: the adaptive scheme the RS controllers use: robust (default) or paper
    method: str = "robust"
    #: the pitch sensor: "none" (the instant) or "mean" (averaged over the period)
    pitch_filter: str = "none"

    def runs(self) -> tuple[str, ...]:
        """The controllers to run: as given, else all that apply (``rs`` needs one tone,
        ``impid`` known tones: one or more, no chirp)."""
        if self.controllers:
            return self.controllers
        out = ["pid", "adaptive"]
        if self.rs_applies():
            out.append("rs")
        if self.impid_applies():
            out.append("impid")
        return tuple(out)

    def rs_applies(self) -> bool:
        return len(self.tones) == 1 and self.chirp is None

    def impid_applies(self) -> bool:
        return bool(self.tones) and self.chirp is None

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "ts_s": self.ts_s,
            "duration_s": self.duration_s,
            "seed": self.seed,
            "tones": [_tone_json(t) for t in self.tones],
            "noise_deg": self.noise_deg,
            "quantise": self.quantise,
            "delay_s": self.delay_s,
            "perturb": dict(self.perturb),
            "hull": self.hull,
            "controllers": list(self.runs()),
            "group": self.group,
            "method": self.method,
            "pitch_filter": self.pitch_filter,
        }
        if self.chirp is not None:
            out["chirp"] = dataclasses.asdict(self.chirp)
        if self.sea is not None:
            out["sea"] = dataclasses.asdict(self.sea)
        return out


def _tone_json(t: Tone) -> dict[str, Any]:
    out: dict[str, Any] = {"hz": t.freq_hz, "deg": t.amp_deg, "t0_s": t.t0_s}
    if math.isfinite(t.t1_s):
        out["t1_s"] = t.t1_s
    if t.wander is not None:
        w = t.wander
        out["wander"] = {"fraction": w.fraction, "period_s": w.period_s, "shape": w.shape}
        if w.shape == "random":
            out["wander"]["seed"] = w.seed
    return out


# --- parsing ----------------------------------------------------------------------------

_SCENARIO_KEYS = {
    "name",
    "ts_s",
    "duration_s",
    "seed",
    "tones",
    "chirp",
    "sea",
    "noise_deg",
    "quantise",
    "delay_s",
    "perturb",
    "hull",
    "controllers",
    "method",
    "pitch_filter",
}


class _Bad(Exception):
    """A bad value: the key and why, named with the scenario by the caller."""


def _num(key: str, v: Any, *, lo: float | None = None, positive: bool = False) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
        raise _Bad(f"{key} must be a finite number, not {v!r}")
    if positive and not v > 0:
        raise _Bad(f"{key} must be > 0, not {v!r}")
    if lo is not None and v < lo:
        raise _Bad(f"{key} must be >= {lo:g}, not {v!r}")
    return float(v)


def _table(key: str, v: Any, allowed: set[str], required: set[str]) -> dict[str, Any]:
    if not isinstance(v, dict):
        raise _Bad(f"{key} must be a table")
    for k in v:
        if k not in allowed:
            raise _Bad(f"{key}.{k} is not a known key (known: {', '.join(sorted(allowed))})")
    for k in required:
        if k not in v:
            raise _Bad(f"{key} needs {k}")
    return v


def _seed(key: str, v: Any) -> int:
    if isinstance(v, bool) or not isinstance(v, int) or v < 0:
        raise _Bad(f"{key} must be a whole number >= 0, not {v!r}")
    return v


def _tone(i: int, v: Any, duration_s: float) -> Tone:
    key = f"tones[{i}]"
    t = _table(key, v, {"hz", "deg", "t0_s", "t1_s", "wander"}, {"hz", "deg"})
    t0 = _num(f"{key}.t0_s", t.get("t0_s", 0.0), lo=0.0)
    t1 = _num(f"{key}.t1_s", t["t1_s"]) if "t1_s" in t else math.inf
    if not t1 > t0:
        raise _Bad(f"{key}.t1_s must be after t0_s")
    wander = _wander(f"{key}.wander", t["wander"], duration_s) if "wander" in t else None
    return Tone(
        _num(f"{key}.hz", t["hz"], positive=True),
        _num(f"{key}.deg", t["deg"], lo=0.0),
        t0,
        t1,
        wander,
    )


def _wander(key: str, v: Any, duration_s: float) -> Wander:
    w = _table(key, v, {"fraction", "period_s", "shape", "seed"}, {"fraction", "period_s"})
    fraction = _num(f"{key}.fraction", w["fraction"], positive=True)
    if not fraction < 1.0:
        raise _Bad(f"{key}.fraction must be < 1 (the frequency stays > 0), not {fraction!r}")
    period = _num(f"{key}.period_s", w["period_s"], positive=True)
    shape = w.get("shape", "sine")
    if shape not in ("sine", "random"):
        raise _Bad(f'{key}.shape must be "sine" or "random", not {shape!r}')
    if "seed" in w and shape != "random":
        raise _Bad(f'{key}.seed is for shape = "random" only')
    seed = _seed(f"{key}.seed", w.get("seed", 0))
    return Wander(fraction, period, shape, seed, horizon_s=duration_s)


def _spec(
    raw: dict[str, Any], *, group: str, hulls: dict[str, dict[str, Any]] | None = None
) -> ScenarioSpec:
    name = raw.get("name")
    if not isinstance(name, str) or not name.strip():
        raise ConfigError(f"a scenario needs a name (a non-empty string), not {name!r}")
    try:
        return _spec_checked(_with_hull(raw, hulls or {}), name, group)
    except _Bad as exc:
        raise ConfigError(f"scenario {name!r}: {exc}") from None


def _with_hull(raw: dict[str, Any], hulls: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """``hull = "NAME"`` replaced by the ``[hulls]`` entry's factors as ``perturb``."""
    if "hull" not in raw:
        return raw
    hull = raw["hull"]
    if not isinstance(hull, str) or hull not in hulls:
        known = ", ".join(repr(h) for h in hulls) or "none: the file has no [hulls]"
        raise _Bad(f"hull must name an entry of [hulls] ({known}), not {hull!r}")
    if "perturb" in raw:
        raise _Bad("hull and perturb are exclusive (a hull is a named perturb)")
    return {**raw, "perturb": hulls[hull]}


def _spec_checked(raw: dict[str, Any], name: str, group: str) -> ScenarioSpec:
    for k in raw:
        if k not in _SCENARIO_KEYS:
            raise _Bad(f"{k} is not a known key (known: {', '.join(sorted(_SCENARIO_KEYS))})")
    ts = _num("ts_s", raw.get("ts_s", 1.0), positive=True)
    duration = _num("duration_s", raw.get("duration_s", 4000.0), positive=True)
    if duration < 20 * ts:
        raise _Bad(f"duration_s {duration:g} is shorter than 20 periods of ts_s {ts:g}")
    seed = raw.get("seed", 1)
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise _Bad(f"seed must be a whole number >= 0, not {seed!r}")
    tones_raw = raw.get("tones", [])
    if not isinstance(tones_raw, list):
        raise _Bad("tones must be a list of tables")
    if len(tones_raw) > 3:
        raise _Bad("tones: at most three simultaneous tones")
    tones = tuple(_tone(i, t, duration) for i, t in enumerate(tones_raw))
    nyquist = 0.5 / ts
    for i, t in enumerate(tones):
        if t.freq_hz >= nyquist:
            raise _Bad(
                f"tones[{i}].hz {t.freq_hz:g} is at or above the Nyquist frequency"
                f" {nyquist:g} Hz of ts_s {ts:g}"
            )
        if t.wander is not None and t.freq_hz * (1 + t.wander.fraction) >= nyquist:
            raise _Bad(
                f"tones[{i}].wander reaches {t.freq_hz * (1 + t.wander.fraction):g} Hz, at or"
                f" above the Nyquist frequency {nyquist:g} Hz of ts_s {ts:g}"
            )
        if t.wander is not None and t.wander.period_s < 2 * ts:
            raise _Bad(f"tones[{i}].wander.period_s must be at least two periods of ts_s {ts:g}")
    chirp = None
    if "chirp" in raw:
        c = _table("chirp", raw["chirp"], {"from_hz", "to_hz", "deg"}, {"from_hz", "to_hz", "deg"})
        chirp = Chirp(
            _num("chirp.from_hz", c["from_hz"], positive=True),
            _num("chirp.to_hz", c["to_hz"], positive=True),
            _num("chirp.deg", c["deg"], lo=0.0),
        )
        if max(chirp.from_hz, chirp.to_hz) >= nyquist:
            raise _Bad(f"chirp reaches the Nyquist frequency {nyquist:g} Hz of ts_s {ts:g}")
    sea = None
    if "sea" in raw:
        w = _table("sea", raw["sea"], {"peak_period_s", "hs_deg", "seed"}, set())
        sea_seed = w.get("seed", 20210406)
        if isinstance(sea_seed, bool) or not isinstance(sea_seed, int) or sea_seed < 0:
            raise _Bad(f"sea.seed must be a whole number >= 0, not {sea_seed!r}")
        sea = Sea(
            _num("sea.peak_period_s", w.get("peak_period_s", 20.0), positive=True),
            _num("sea.hs_deg", w.get("hs_deg", 2.0), lo=0.0),
            sea_seed,
        )
    quantise = raw.get("quantise", False)
    if not isinstance(quantise, bool):
        raise _Bad(f"quantise must be true or false, not {quantise!r}")
    perturb_raw = _table("perturb", raw.get("perturb", {}), set(PERTURBABLE), set())
    perturb = tuple(
        (k, _num(f"perturb.{k}", v, positive=True)) for k, v in sorted(perturb_raw.items())
    )
    ctrl_raw = raw.get("controllers", [])
    if not isinstance(ctrl_raw, list) or not all(c in CONTROLLERS for c in ctrl_raw):
        raise _Bad(f"controllers must be a list drawn from {', '.join(CONTROLLERS)}")
    if len(set(ctrl_raw)) != len(ctrl_raw):
        raise _Bad("controllers lists a controller twice")
    method = raw.get("method", "robust")
    if method not in ("robust", "paper"):
        raise _Bad(f'method must be "robust" or "paper", not {method!r}')
    pitch_filter = raw.get("pitch_filter", "none")
    if pitch_filter not in ("none", "mean"):
        raise _Bad(f'pitch_filter must be "none" or "mean", not {pitch_filter!r}')
    if pitch_filter == "mean" and raw.get("delay_s", 0.0):
        raise _Bad("pitch_filter mean with an input delay is not modelled")
    spec = ScenarioSpec(
        name=name,
        ts_s=ts,
        duration_s=duration,
        seed=seed,
        tones=tones,
        chirp=chirp,
        sea=sea,
        noise_deg=_num("noise_deg", raw.get("noise_deg", 0.0), lo=0.0),
        quantise=quantise,
        delay_s=_num("delay_s", raw.get("delay_s", 0.0), lo=0.0),
        perturb=perturb,
        hull=raw.get("hull", ""),
        controllers=tuple(ctrl_raw),
        group=group,
        method=method,
        pitch_filter=pitch_filter,
    )
    if "rs" in spec.controllers and not spec.rs_applies():
        raise _Bad("controllers: rs (the RS told the true tone) needs exactly one tone, no chirp")
    if "impid" in spec.controllers and not spec.impid_applies():
        raise _Bad("controllers: impid (the PID told the true tones) needs tones, no chirp")
    try:
        true_params(spec)
    except (ModelError, ValueError) as exc:
        raise _Bad(f"perturb gives no valid glider: {exc}") from None
    return spec


def _tone_label(t: Any) -> str:
    if not isinstance(t, dict):
        return str(t)
    w = t.get("wander")
    if isinstance(w, dict):
        shape = "" if w.get("shape", "sine") == "sine" else f"{w.get('shape')}:"
        moves = f"~{shape}{w.get('fraction')}/{w.get('period_s')}s"
    else:
        moves = ""
    return f"{t.get('hz')}Hz/{t.get('deg')}deg{moves}"


def _label(key: str, v: Any) -> str:
    if key == "tones":
        return "tones=" + ("+".join(_tone_label(t) for t in v) or "none")
    if isinstance(v, dict):
        return f"{key}=" + ",".join(f"{k}:{x}" for k, x in v.items())
    return f"{key}={v}"


def _grid(
    table: Any, defaults: dict[str, Any], index: int, hulls: dict[str, dict[str, Any]]
) -> Iterator[ScenarioSpec]:
    if not isinstance(table, dict):
        raise ConfigError("[grid] must be a table of lists")
    prefix = table.get("name", f"grid {index + 1}" if index else "grid")
    if not isinstance(prefix, str):
        raise ConfigError(f"[grid] name must be a string, not {prefix!r}")
    axes = {k: v for k, v in table.items() if k != "name"}
    for k, v in axes.items():
        if k not in _SCENARIO_KEYS - {"name"}:
            raise ConfigError(f"grid {prefix!r}: {k} is not a known key")
        if not isinstance(v, list) or not v:
            raise ConfigError(f"grid {prefix!r}: {k} must be a non-empty list of alternatives")
    keys = list(axes)
    for combo in itertools.product(*(axes[k] for k in keys)):
        values = dict(zip(keys, combo, strict=True))
        name = f"{prefix}: " + " ".join(_label(k, v) for k, v in values.items())
        yield _spec({**defaults, **values, "name": name}, group=prefix, hulls=hulls)


def _monte_carlo(table: Any, defaults: dict[str, Any], index: int) -> Iterator[ScenarioSpec]:
    if not isinstance(table, dict):
        raise ConfigError("[monte_carlo] must be a table")
    prefix = table.get("name", f"monte carlo {index + 1}" if index else "monte carlo")
    extra = {k: v for k, v in table.items() if k not in ("n", "perturb_pct", "name")}
    n, pct = table.get("n"), table.get("perturb_pct", 20.0)
    if isinstance(n, bool) or not isinstance(n, int) or not 1 <= n <= 100_000:
        raise ConfigError(f"{prefix!r}: n must be a whole number in 1..100000, not {n!r}")
    if isinstance(pct, bool) or not isinstance(pct, int | float) or not 0 < pct < 100:
        raise ConfigError(f"{prefix!r}: perturb_pct must lie in (0, 100), not {pct!r}")
    if "perturb" in extra:
        raise ConfigError(f"{prefix!r}: perturb is drawn, not given")
    base = {**defaults, **extra}
    seed = base.get("seed", 1)
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ConfigError(f"{prefix!r}: seed must be a whole number >= 0")
    width = len(str(n))
    for i in range(n):
        rng = np.random.default_rng([seed, i])
        factors = 1.0 + rng.uniform(-pct / 100.0, pct / 100.0, len(PERTURBABLE))
        perturb = {k: float(f) for k, f in zip(PERTURBABLE, factors, strict=True)}
        yield _spec(
            {**base, "perturb": perturb, "seed": seed + i, "name": f"{prefix} {i:0{width}d}"},
            group=prefix,
        )


def _blocks(data: dict[str, Any], key: str) -> list[Any]:
    v = data.get(key, [])
    return v if isinstance(v, list) else [v]


def _hulls(table: Any) -> dict[str, dict[str, Any]]:
    """``[hulls]``: named perturbations (``NAME = { j2_kg_m2 = 1.3, ... }``), each checked
    as a ``perturb`` is and naming the hull."""
    if not isinstance(table, dict):
        raise ConfigError("[hulls] must be a table of named perturbations")
    for name, factors in table.items():
        try:
            _table("perturb", factors, set(PERTURBABLE), set())
            for k, v in factors.items():
                _num(f"perturb.{k}", v, positive=True)
        except _Bad as exc:
            raise ConfigError(f"[hulls] {name!r}: {exc}") from None
    return table


def parse(data: dict[str, Any]) -> list[ScenarioSpec]:
    """Scenarios from a parsed TOML document; ConfigError naming the scenario and key."""
    known = {"defaults", "scenario", "grid", "monte_carlo", "hulls"}
    for k in data:
        if k not in known:
            raise ConfigError(f"[{k}] is not a known section (known: {', '.join(sorted(known))})")
    defaults = data.get("defaults", {})
    if not isinstance(defaults, dict):
        raise ConfigError("[defaults] must be a table")
    if "name" in defaults:
        raise ConfigError("[defaults] cannot set a name")
    for k in defaults:
        if k not in _SCENARIO_KEYS:
            raise ConfigError(f"[defaults] {k} is not a known key")
    hulls = _hulls(data.get("hulls", {}))
    specs: list[ScenarioSpec] = []
    scenarios = data.get("scenario", [])
    if not isinstance(scenarios, list):
        raise ConfigError("scenarios are [[scenario]] tables")
    for raw in scenarios:
        if not isinstance(raw, dict):
            raise ConfigError("each [[scenario]] must be a table")
        group = raw.get("group", "scenarios")
        if not isinstance(group, str) or not group.strip():
            raise ConfigError(f"[[scenario]] group must be a non-empty string, not {group!r}")
        body = {k: v for k, v in raw.items() if k != "group"}
        specs.append(_spec({**defaults, **body}, group=group, hulls=hulls))
    for i, g in enumerate(_blocks(data, "grid")):
        specs.extend(_grid(g, defaults, i, hulls))
    for i, mc in enumerate(_blocks(data, "monte_carlo")):
        specs.extend(_monte_carlo(mc, defaults, i))
    if not specs:
        raise ConfigError("the file holds no scenario ([[scenario]], [grid] or [monte_carlo])")
    names = [s.name for s in specs]
    dup = next((n for n in names if names.count(n) > 1), None)
    if dup is not None:
        raise ConfigError(f"scenario {dup!r} is named twice")
    return specs


def load(path: str | Path) -> list[ScenarioSpec]:
    try:
        data = tomllib.loads(Path(path).read_text())
    except FileNotFoundError:
        raise ConfigError(f"scenario file not found: {path}") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"scenario file {path}: {exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from None
    return parse(data)


# --- one run ----------------------------------------------------------------------------


def true_params(spec: ScenarioSpec) -> GliderParams:
    """The plant the scenario's glider really is: Table 1 times the perturbation factors."""
    nominal = GliderParams()
    if not spec.perturb:
        return nominal
    return dataclasses.replace(nominal, **{k: getattr(nominal, k) * f for k, f in spec.perturb})


def disturbance(spec: ScenarioSpec) -> Callable[[np.ndarray], np.ndarray]:
    """The output disturbance (rad) on any time grid: the tones and the sea as the paper's
    cases build them (:class:`Disturbance`), plus the chirp."""
    w = spec.sea
    sea = WaveSpectrum(peak_period_s=w.peak_period_s, hs_deg=w.hs_deg, seed=w.seed) if w else None
    base = Disturbance(tones=spec.tones, waves=sea)
    c = spec.chirp
    if c is None:
        return base.at
    sweep_rate = (c.to_hz - c.from_hz) / spec.duration_s  # Hz per second

    def at(t_s: np.ndarray) -> np.ndarray:
        t = np.asarray(t_s, dtype=float)
        phase = 2 * math.pi * (c.from_hz * t + 0.5 * sweep_rate * t**2)
        return base.at(t) + math.radians(c.deg) * np.cos(phase)

    return at


def _reference(duration_s: float) -> Callable[[np.ndarray], np.ndarray]:
    half = 0.5 * duration_s

    def ref(t_s: np.ndarray) -> np.ndarray:
        return np.where(np.asarray(t_s) <= half, -math.radians(REF_DEG), math.radians(REF_DEG))

    return ref


class _Margins:
    """Wraps the adaptive controller: the margins of every design it installs (min)."""

    def __init__(self, ctrl: ScheduledRS, *, every: int) -> None:
        self.ctrl = ctrl
        self.inner = ctrl  # what simulate() reads the estimate from
        self.every = max(1, every)
        self.k = 0
        self.seen = -1
        self.mm = math.inf
        self.dm_s = math.inf
        self.depth = 1.0  # the shallowest notch installed (1: every one a full model)
        self.checked = 0

    def check(self) -> None:
        a = self.ctrl.ctrl
        if (
            a.method == "robust"
        ):  # the factored form: the expanded polynomials lose digits at Ts 0.1
            mm, dm_s = a.margins()
        else:
            r, s, p = a.current_rs()
            mm, dm_s = modulus_margin(a.plant, r, s, p), delay_margin_s(a.plant, r, s, n=1024)
        self.mm = min(self.mm, mm)
        self.dm_s = min(self.dm_s, dm_s)
        if a.method == "robust" and a.status.installed_tones:
            self.depth = min(self.depth, a.status.notch_depth)
        self.checked += 1

    def step(self, r: float, y: float) -> float:
        u = self.ctrl.step(r, y)
        red = self.ctrl.status.redesigns
        staged = bool(self.ctrl.ctrl.changes.pending)  # not in force until the next sample
        if red != self.seen and self.k % self.every == 0 and not staged:  # a new design
            self.seen = red
            self.check()
        self.k += 1
        return u


def _controller(kind: str, spec: ScenarioSpec, setup: LoopSetup) -> Controller:
    if kind == "pid":
        return make_pid(setup)
    if kind == "impid":
        freqs = tuple(sorted({t.freq_hz for t in spec.tones}))
        return make_impid(setup, freqs)[0]
    if kind == "rs":
        tone = spec.tones[0]
        return make_rs(
            setup, freq_hz=tone.freq_hz, adaptive=False, amplitude_rad=math.radians(tone.amp_deg)
        )
    return make_rs(setup, freq_hz=None, adaptive=True)


def _events(spec: ScenarioSpec) -> list[tuple[float, float]]:
    """(time, amplitude deg) of every tone onset or change, with the amplitude it sets."""
    times = sorted(
        {t.t0_s for t in spec.tones} | {t.t1_s for t in spec.tones if math.isfinite(t.t1_s)}
    )
    out = []
    for te in times:
        if te >= spec.duration_s:
            continue
        after = sum(t.amp_deg for t in spec.tones if t.t0_s <= te < t.t1_s)
        changed = max((t.amp_deg for t in spec.tones if te in (t.t0_s, t.t1_s)), default=0.0)
        out.append((te, max(after, changed)))
    return out


def transient_s(
    t_s: np.ndarray, err_rad: np.ndarray, spec: ScenarioSpec
) -> tuple[float | None, int]:
    """(the longest transient after a tone onset or change, how many events); None if one
    never ends. Each window runs to the next event, the reference step, or the end."""
    events = _events(spec)
    if not events:
        return None, 0
    half = 0.5 * spec.duration_s
    cuts = sorted({e for e, _ in events} | {half, spec.duration_s})
    worst = 0.0
    for te, amp in events:
        end = next(c for c in cuts if c > te)
        band = math.radians(TRANSIENT_BAND * amp) if amp > 0 else math.radians(0.01)
        sel = (t_s >= te) & (t_s < end)
        e = np.abs(err_rad[sel])
        if e.size == 0:
            continue
        outside = np.flatnonzero(e > band)
        if outside.size == 0:
            continue
        last = outside[-1]
        if last == e.size - 1:
            return None, len(events)
        worst = max(worst, float(t_s[sel][last + 1] - te))
    return worst, len(events)


def _steady_rms_deg(t_s: np.ndarray, err: np.ndarray, duration_s: float) -> float:
    half = 0.5 * duration_s
    sel = ((t_s >= 0.5 * half) & (t_s < half)) | (t_s >= 1.5 * half)
    return float(np.degrees(np.sqrt(np.mean(err[sel] ** 2))))


def stability(res: SimResult, params: GliderParams, ts_s: float) -> tuple[bool, str]:
    """Bounded, as docs/metrics.md defines it: no divergence, and no sustained limit cycle
    at the slider's stops or its rate limit over the last quarter of the run."""
    err = res.pitch_fine - res.ref_fine
    if not (np.all(np.isfinite(err)) and np.all(np.isfinite(res.u))):
        return False, "diverged (not finite)"
    if float(np.max(np.abs(np.degrees(err)))) > 45.0:
        return False, "diverged (pitch error above 45 deg)"
    lim = params.slider
    q = res.u[3 * res.u.size // 4 :]
    at_stop = np.mean((q <= lim.travel_min_m + 1e-6) | (q >= lim.travel_max_m - 1e-6))
    if at_stop > 0.2:
        return False, f"limit cycle at the slider's stops ({100 * at_stop:.0f} % of the time)"
    rate = np.mean(np.abs(np.diff(q)) >= 0.999 * lim.speed_max_m_s * ts_s) if q.size > 1 else 0
    if rate > 0.5:
        return False, f"limit cycle at the slider's rate limit ({100 * rate:.0f} % of the time)"
    return True, ""


def run_one(spec: ScenarioSpec, kind: str) -> dict[str, Any]:
    """One controller on one scenario, reduced to its indices (JSON-ready)."""
    nominal = GliderParams()
    theta0 = -math.radians(REF_DEG)
    setup = LoopSetup(
        nominal, spec.ts_s, theta0, method=spec.method, pitch_filter=spec.pitch_filter
    )
    plant = true_params(spec)
    ctrl = _controller(kind, spec, setup)
    tracked = (
        _Margins(ctrl, every=max(1, round(20.0 / spec.ts_s)))
        if isinstance(ctrl, ScheduledRS) and kind == "adaptive"
        else None
    )
    n = round(spec.duration_s / spec.ts_s)
    rng = np.random.default_rng([spec.seed, 7])  # the same noise for every controller
    noise = iter(rng.normal(0.0, math.radians(spec.noise_deg), n).tolist())

    def measure(y: float) -> float:
        y = y + next(noise)
        return wire_pitch(y) if spec.quantise else y

    needs_measure = spec.noise_deg > 0 or spec.quantise
    res = simulate(
        plant,
        tracked if tracked is not None else ctrl,
        ts_s=spec.ts_s,
        t_end_s=spec.duration_s,
        reference=_reference(spec.duration_s),
        disturbance=disturbance(spec),
        x0=trim(plant, theta0),
        measure=measure if needs_measure else None,
        input_delay_s=spec.delay_s,
        pitch_filter=spec.pitch_filter,
    )
    tf, err = res.t_fine, res.pitch_fine - res.ref_fine
    half = 0.5 * spec.duration_s
    es = max(
        metrics.steady_error_deg(tf, err, t0_s=0.0, t1_s=half),
        metrics.steady_error_deg(tf, err, t0_s=half, t1_s=spec.duration_s + 1e-9),
    )
    stable, why = stability(res, nominal, spec.ts_s)
    trans, n_events = transient_s(tf, err, spec)
    lim = nominal.slider
    out: dict[str, Any] = {
        "es_deg": es,
        "rms_deg": _steady_rms_deg(tf, err, spec.duration_s),
        "settling_s": metrics.settling_time_s(tf, err, t_step_s=half, t_end_s=spec.duration_s),
        "transient_s": trans,
        "transient_events": n_events,
        "stable": stable,
        "unstable_because": why,
        "max_slider_m": float(np.max(np.abs(res.slider_fine))),
        "rate_limited_frac": float(
            np.mean(np.abs(np.diff(res.u)) >= 0.999 * lim.speed_max_m_s * spec.ts_s)
        ),
        **sensor_trips(res, setup),  # the silent-fault check on a healthy sensor: 0 trips
    }
    if isinstance(ctrl, IMPID):
        tuning = make_impid(setup, tuple(sorted({t.freq_hz for t in spec.tones})))[1]
        out.update(
            modulus_margin_min=tuning.modulus_margin,
            delay_margin_min_s=tuning.delay_margin_samples * spec.ts_s,
            resonant_terms=len(tuning.terms),
            refusals=len(tuning.refused),
            last_refusal=tuning.refused[-1] if tuning.refused else "",
        )
    if tracked is not None and isinstance(ctrl, ScheduledRS):
        if tracked.checked == 0 or ctrl.status.redesigns == 0:
            tracked.check()  # nothing installed: the central design's margins
        tail = res.t >= 0.9 * spec.duration_s
        out.update(
            f_est_hz=_mean_finite(res.f_est_hz[tail]),
            a_est_deg=_mean_finite(res.a_est_deg[tail]),
            redesigns=ctrl.status.redesigns,
            refusals=ctrl.status.refusals,
            last_refusal=ctrl.status.last_refusal,
            modulus_margin_min=tracked.mm,
            delay_margin_min_s=tracked.dm_s,
            notch_depth_min=tracked.depth,
        )
    return out


def _mean_finite(x: np.ndarray) -> float | None:
    v = x[np.isfinite(x)]
    return float(np.mean(v)) if v.size else None


def run_scenario(spec: ScenarioSpec) -> dict[str, Any]:
    """Every controller of one scenario. A controller that raises is reported as failed
    with its message; the others still run."""
    results: dict[str, Any] = {}
    for kind in spec.runs():
        try:
            results[kind] = run_one(spec, kind)
        except Exception as exc:  # reported, never stops the sweep
            results[kind] = {"failed": f"{type(exc).__name__}: {exc}"}
    doc = {"name": spec.name, "group": spec.group, "spec": spec.to_json(), "results": results}
    doc["targets"] = targets.judge(doc)
    return doc


# --- many runs ----------------------------------------------------------------------------


def execute(
    specs: list[ScenarioSpec],
    *,
    jobs: int = 1,
    scheduler: str | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> list[dict[str, Any]]:
    """Run every scenario, in order: here (``jobs`` processes, joblib) or on a Dask
    cluster (``scheduler`` address). The results are the same either way."""
    done: list[dict[str, Any]] = []
    tick = progress or (lambda i, n: None)
    if scheduler is not None:
        for i, r in enumerate(_on_dask(specs, scheduler)):
            done.append(r)
            tick(i + 1, len(specs))
        return done
    if jobs == 1:
        for i, spec in enumerate(specs):
            done.append(run_scenario(spec))
            tick(i + 1, len(specs))
        return done
    from joblib import Parallel, delayed

    par = Parallel(n_jobs=jobs, backend="loky", return_as="generator")
    for i, r in enumerate(par(delayed(run_scenario)(s) for s in specs)):
        done.append(r)
        tick(i + 1, len(specs))
    return done


def _on_dask(specs: list[ScenarioSpec], address: str) -> Iterable[dict[str, Any]]:
    try:
        from dask.distributed import Client
    except ImportError:
        raise ConfigError(
            "--scheduler needs dask.distributed: pip install -e '.[cluster]'"
        ) from None
    try:
        client = Client(address, timeout=20)
    except (OSError, TimeoutError, ValueError) as exc:
        raise ConfigError(f"--scheduler {address}: cannot reach the cluster: {exc}") from None
    try:
        futures = client.map(run_scenario, specs, pure=False)
        for fut in futures:  # in order, so the JSON matches a local run
            yield fut.result()
    finally:
        client.close()


def summarise(scenarios: list[dict[str, Any]]) -> dict[str, Any]:
    """Counts per controller, and where the adaptive controller is worse than PID."""
    per: dict[str, dict[str, Any]] = {}
    marked: list[dict[str, Any]] = []
    tripped: list[dict[str, Any]] = []
    tripped_unstable: list[dict[str, Any]] = []
    failed = 0
    for sc in scenarios:
        res = sc["results"]
        for kind, r in res.items():
            if r.get("sensor_trips"):
                first = r.get("sensor_first_trip") or {}
                # on a run that stayed stable a healthy sensor was taken for a faulty one
                # (a false trip); on one that diverged the loop itself failed, and the
                # check seeing it is no fault of the check's
                into = tripped if r.get("stable") else tripped_unstable
                into.append({"name": sc["name"], "controller": kind, **first})
            row = per.setdefault(kind, {"runs": 0, "stable": 0, "failed": 0, "es_deg": []})
            row["runs"] += 1
            if "failed" in r:
                row["failed"] += 1
                failed += 1
                continue
            row["stable"] += int(r["stable"])
            row["es_deg"].append(r["es_deg"])
        why = verdict(res)
        if why:
            marked.append({"name": sc["name"], "group": sc["group"], "why": why})
    out: dict[str, Any] = {"scenarios": len(scenarios), "failed_runs": failed}
    for kind, row in per.items():
        es = np.asarray(row.pop("es_deg"), dtype=float)
        row["es_median_deg"] = float(np.median(es)) if es.size else None
        row["es_p90_deg"] = float(np.percentile(es, 90)) if es.size else None
        out[kind] = row
    out["adaptive_worse_or_unstable"] = marked
    out["targets"], out["target_misses"] = targets.summarise(scenarios)
    out["sensor_trips"] = len(tripped)  # false trips: stable runs where the check tripped: 0
    out["sensor_tripped"] = tripped
    out["sensor_trips_unstable"] = len(tripped_unstable)  # on runs that diverged
    out["sensor_tripped_unstable"] = tripped_unstable
    return out


def verdict(results: dict[str, Any]) -> str:
    """Why a scenario is marked ("" if it is not): the adaptive controller is unstable,
    failed, or has a larger Es than PID."""
    a, p = results.get("adaptive"), results.get("pid")
    if a is None:
        return ""
    if "failed" in a:
        return "adaptive failed"
    if not a["stable"]:
        return f"adaptive unstable: {a['unstable_because']}"
    if p is not None and "failed" not in p and a["es_deg"] > p["es_deg"] + ES_EQUAL_DEG:
        return f"adaptive Es {a['es_deg']:.3g} > PID {p['es_deg']:.3g} deg"
    return ""


@dataclass(slots=True)
class SweepResult:
    scenarios: list[dict[str, Any]] = field(default_factory=list)
    summary: dict[str, Any] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        return {"scenarios": self.scenarios, "summary": self.summary}
