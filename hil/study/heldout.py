"""A held-out set: scenarios of the wrong-model class drawn at random from a seed.

``hil sweep --heldout SEED N`` draws ``N`` scenarios of the same class as the sweep's
``wrong model`` group (configs/sweeps/robustness.toml), none of which any file names:
a hull with every parameter off by 25-35 % in random directions, or an unmodelled delay
of 1 to 2.5 samples, or both; one to three tones (some wandering by +-10-25 % over
300-900 s), or a sea of 8-20 s peak period, or a chirp over a factor of two up or down,
or a tone above the tracker's band or at the slider's speed limit; at Ts 0.2, 0.5 or
1 s. Each draw is checked as a scenario file's would be (:func:`hil.study.sweep.parse`),
and a hull without a trim at +-17 deg is drawn again. The set is for judging a scheme
once, at the end, on cases it was not tuned on (docs/robustness.md, "Held out").
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from hil.config import ConfigError
from hil.study import sweep
from hil.study.scenarios import REF_DEG
from plant_sim.glider import ModelError, trim

GROUP = "held out"
RATES_S = (0.2, 0.5, 1.0)
#: the disturbance kinds, drawn with equal odds
KINDS = ("tones", "sea", "chirp", "above band", "actuator edge")
MAX_N = 1000


def draw(*, seed: int, n: int) -> list[sweep.ScenarioSpec]:
    """``n`` scenarios from ``seed`` (the same on every machine)."""
    if not 1 <= n <= MAX_N:
        raise ConfigError(f"--heldout N must lie in 1..{MAX_N}, not {n}")
    if seed < 0:
        raise ConfigError(f"--heldout SEED must be >= 0, not {seed}")
    raws = [_one(np.random.default_rng([seed, 2021, i]), seed, i) for i in range(n)]
    return sweep.parse({"scenario": raws})


def _one(rng: np.random.Generator, seed: int, i: int) -> dict[str, Any]:
    ts = float(rng.choice(RATES_S))
    model = ("hull", "delay", "both")[int(rng.integers(3))]
    raw: dict[str, Any] = {"ts_s": ts, "seed": seed * 1000 + i, "group": GROUP}
    if model in ("hull", "both"):
        raw["perturb"] = _hull(rng)
    if model in ("delay", "both"):
        raw["delay_s"] = round(round(float(rng.uniform(1.0, 2.5)), 1) * ts, 6)
    kind = KINDS[int(rng.integers(len(KINDS)))]
    raw.update(_disturbance(rng, kind, ts))
    raw["name"] = f"held out {seed}/{i:03d}: {kind}, {model}, Ts {ts:g}"
    return raw


def _hull(rng: np.random.Generator) -> dict[str, float]:
    for _ in range(100):
        mag = rng.uniform(0.25, 0.35, len(sweep.PERTURBABLE))
        sign = rng.choice((-1.0, 1.0), len(sweep.PERTURBABLE))
        perturb = {
            k: round(1.0 + float(s * m), 3)
            for k, s, m in zip(sweep.PERTURBABLE, sign, mag, strict=True)
        }
        if _trims(perturb):
            return perturb
    raise ConfigError("no hull with a trim drawn in 100 tries")  # pragma: no cover


def _trims(perturb: dict[str, float]) -> bool:
    spec = sweep.ScenarioSpec(name="draw", perturb=tuple(sorted(perturb.items())))
    try:
        plant = sweep.true_params(spec)
        for sign in (-1.0, 1.0):
            trim(plant, sign * math.radians(REF_DEG))
    except (ModelError, ValueError):
        return False
    return True


def _disturbance(rng: np.random.Generator, kind: str, ts: float) -> dict[str, Any]:
    if kind == "tones":
        k = int(rng.integers(1, 4))
        hz = np.sort(np.exp(rng.uniform(math.log(0.01), math.log(0.3), k)))
        tones = []
        for f in hz:
            tone: dict[str, Any] = {
                "hz": round(float(f), 4),
                "deg": round(rng.uniform(0.3, 1.5), 2),
            }
            if rng.random() < 0.3:
                tone["wander"] = {
                    "fraction": round(rng.uniform(0.1, 0.25), 3),
                    "period_s": round(rng.uniform(300.0, 900.0)),
                    "shape": "random" if rng.random() < 0.5 else "sine",
                }
                if tone["wander"]["shape"] == "random":
                    tone["wander"]["seed"] = int(rng.integers(1000))
            tones.append(tone)
        return {"tones": tones}
    if kind == "sea":
        return {"sea": {"peak_period_s": round(rng.uniform(8.0, 20.0), 1), "hs_deg": 2.0,
                        "seed": int(rng.integers(1_000_000))}}  # fmt: skip
    if kind == "chirp":
        lo = float(np.exp(rng.uniform(math.log(0.02), math.log(0.15))))
        ends = [round(lo, 4), round(2 * lo, 4)]
        if rng.random() < 0.5:
            ends.reverse()
        return {"chirp": {"from_hz": ends[0], "to_hz": ends[1], "deg": 1.0}}
    if kind == "above band":
        top = 0.45 / ts  # below Nyquist (0.5 / ts) at every rate
        f = rng.uniform(0.46, max(0.47, min(1.2, top)))
        return {"tones": [{"hz": round(float(f), 3), "deg": round(rng.uniform(0.3, 1.0), 2)}]}
    # the actuator's edge: 80-110 % of the amplitude the slider's speed limit can reject
    f, edge_deg = ((0.3, 8.3), (0.35, 4.4), (0.4, 2.3))[int(rng.integers(3))]
    return {"tones": [{"hz": f, "deg": round(edge_deg * rng.uniform(0.8, 1.1), 2)}]}
