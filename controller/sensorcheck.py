"""Silent pitch-sensor faults: the pitch checked against its own rate and against the model.

A pitch sensor can freeze, step by a bias or drift while its frames stay valid and its
board reports nothing. :class:`PitchCheck` sees it from what each sample carries and what
the loop sent, with no clock and no I/O (one :meth:`PitchCheck.step` per sample):

* ``frozen`` (pitch against rate): the pitch repeats to within ``frozen_tol_rad`` for
  ``frozen_min_samples`` samples or more while the rate of the same frames says the
  vehicle turned by ``frozen_motion_rad`` (the sum of ``|rate| Ts`` over the run). A
  vehicle that is truly still is not judged: a frozen value is then also the right one.
* ``rate`` (pitch against rate): the residual ``e = dy - Ts (w + w_prev) / 2`` of each
  sample (the pitch difference against the trapezoid integral of the rate), summed with a
  leak of time constant ``leak_tau_s``: a bias step appears at once, a drift of ``rho``
  settles at ``rho leak_tau_s``, a frozen value accumulates the turn it misses. Trips when
  ``|sum|`` exceeds ``rate_threshold_rad`` plus ``scale_gain`` times the running mean of
  ``|e|`` (what the rate leaves unexplained when all is well: noise, the rate's
  quantisation, a disturbance near Nyquist). A sample whose rate, or its predecessor's,
  is at the wire's limit (``rate_wire_max_rad_s``: the frame carries at most +-0.5 rad/s,
  and a failsafe's swing or a fast turn exceeds it) adds nothing: the clipped rate's
  integral says nothing about the pitch's change, and judging it tripped on healthy
  sensors (FAILSAFE's release swings at 0.8 rad/s).
* ``model`` (pitch against the model's prediction from the commands): the one-step
  innovation of the differenced model ``A(q^-1) dy = q^-d B(q^-1) du`` (offsets of
  another trim cancel). Trips when it exceeds ``model_threshold_rad`` plus
  ``scale_gain`` times its running mean plus ``model_motion_gain`` times the size of
  the prediction's terms (the model error of another hull, an unmodelled delay, a large
  step scale with the motion).

The first ``warmup_s`` of samples are not judged (the scales learn the healthy
residual). After a trip the check re-arms (its sums cleared, its scales kept), so a fault
that persists trips again. A sample missing or not finite restarts the differences (and
the model's histories) but not the warm-up once it has passed: the scales are kept, so a
fault that begins just after a lost sample is judged from the next pair of samples.

References
----------
Gustafsson, *Adaptive Filtering and Change Detection*, Wiley 2000, Ch. 3 (residuals,
CUSUM-like tests with a leak); PX4's sensor failure types (stuck, wrong, drift).
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Iterable
from dataclasses import dataclass, field

__all__ = ["CHECKS", "PitchCheck", "PitchCheckConfig", "Trip"]

#: The checks' names, as a trip and its STATUSTEXT give them.
CHECKS = ("frozen", "rate", "model")


@dataclass(frozen=True, slots=True)
class PitchCheckConfig:
    """Thresholds of :class:`PitchCheck` (radians, seconds; defaults: docs/operations.md,
    "Silent sensor faults", where the detection times they give are stated)."""

    ts_s: float
    #: the sampled model (ascending powers of q^-1: ``a[0] = 1``, ``b[0] = 0``), delay d
    a: tuple[float, ...] = (1.0,)
    b: tuple[float, ...] = (0.0,)
    d: int = 0
    frozen_tol_rad: float = 2e-6
    frozen_min_samples: int = 3
    frozen_motion_rad: float = math.radians(0.3)
    leak_tau_s: float = 20.0
    rate_threshold_rad: float = math.radians(0.8)
    model_threshold_rad: float = math.radians(1.0)
    model_motion_gain: float = 1.5
    rate_motion_gain: float = 0.5
    scale_gain: float = 4.0
    scale_tau_s: float = 30.0
    #: samples are judged only this long after the first start (not again after a gap)
    warmup_s: float = 20.0
    #: the largest rate the frame carries (rad/s; the DBC's PitchRate range): a rate at it
    #: is clipped, and the rate check passes over that sample
    rate_wire_max_rad_s: float = 0.5
    #: how close to that limit a rate counts as clipped (half the signal's 0.001 quantum)
    rate_wire_tol_rad_s: float = 5e-4

    def __post_init__(self) -> None:
        if not (math.isfinite(self.ts_s) and self.ts_s > 0):
            raise ValueError("ts_s must be > 0")
        for name in ("leak_tau_s", "scale_tau_s", "frozen_motion_rad", "rate_wire_max_rad_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be > 0")
        for name in (
            "rate_threshold_rad",
            "model_threshold_rad",
            "scale_gain",
            "warmup_s",
            "rate_wire_tol_rad_s",
        ):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be >= 0")
        if self.frozen_min_samples < 2 or self.d < 0 or not self.a or self.a[0] != 1.0:
            raise ValueError("frozen_min_samples >= 2, d >= 0 and a[0] == 1 are needed")
        if not all(math.isfinite(c) for c in (*self.a, *self.b)):
            raise ValueError("the model's coefficients must be finite")


@dataclass(frozen=True, slots=True)
class Trip:
    """A check that failed: which, its statistic and the threshold it passed (rad)."""

    check: str
    value_rad: float
    threshold_rad: float

    @property
    def text(self) -> str:
        """A short reason (fits a STATUSTEXT after "FAILSAFE: ")."""
        what = {
            "frozen": "pitch frozen vs rate",
            "rate": "pitch vs rate",
            "model": "pitch vs model",
        }
        return f"{what[self.check]} {math.degrees(self.value_rad):.2f} deg"


@dataclass(slots=True)
class PitchCheck:
    """The silent-fault detector; one :meth:`step` per sample (real-time path: a few
    dozen float operations, no allocation past the model's short histories)."""

    cfg: PitchCheckConfig
    trips: int = 0
    #: per check, the largest statistic / threshold seen on a judged sample (1: a trip)
    peaks: dict[str, float] = field(default_factory=lambda: dict.fromkeys(CHECKS, 0.0))
    _n: int = 0  # good samples since the start (a gap does not clear it)
    _y: float = math.nan
    _w: float = math.nan
    _cum: float = 0.0
    _motion: float = 0.0  # leaky sum of Ts |dw|: how fast the rate itself moved
    _rate_scale: float = 0.0
    _model_scale: float = 0.0
    _run: int = 0
    _run_motion: float = 0.0
    _dy: deque[float] = field(default_factory=deque)
    _du: deque[float] = field(default_factory=deque)
    _u: float = math.nan
    _ms: int | None = None  # the last sample's time (ms, wraps at 65536)

    def __post_init__(self) -> None:
        self._dy = deque(maxlen=len(self.cfg.a))
        self._du = deque(maxlen=len(self.cfg.b) + self.cfg.d)

    def restart(self) -> None:
        """Forget the differences (a gap in the samples, or a trip): the scales and the
        warm-up already done are kept."""
        self._y = self._w = self._u = math.nan
        self._cum = 0.0
        self._run, self._run_motion = 0, 0.0
        self._dy.clear()
        self._du.clear()

    def step(
        self, pitch_rad: float, rate_rad_s: float, command_m: float, sample_ms: int | None = None
    ) -> Trip | None:
        """One sample: its pitch and rate, the last command sent before it (the model's
        input) and, if known, the sample's time on the sensor's clock (ms, wrapping at
        65536 as the frame's SampleTime does). Returns the first check that failed, or
        None. Real-time path.

        Two samples whose times are not one period apart (one lost between them, or one
        repeated) are a gap: the pitch moved over another span than the rate's integral."""
        if sample_ms is not None:
            last, self._ms = self._ms, sample_ms
            period_ms = 1000.0 * self.cfg.ts_s
            if last is None or abs((sample_ms - last) % 65536 - period_ms) > 0.5 * period_ms:
                self.restart()
        if not (
            math.isfinite(pitch_rad) and math.isfinite(rate_rad_s) and math.isfinite(command_m)
        ):
            self.restart()
            return None
        cfg = self.cfg
        first = math.isnan(self._y)
        dy = 0.0 if first else pitch_rad - self._y
        e = 0.0 if first else dy - 0.5 * cfg.ts_s * (rate_rad_s + self._w)
        dw = 0.0 if first else abs(rate_rad_s - self._w)
        at_limit = cfg.rate_wire_max_rad_s - cfg.rate_wire_tol_rad_s
        clipped = abs(rate_rad_s) >= at_limit or abs(self._w) >= at_limit
        du = 0.0 if math.isnan(self._u) else command_m - self._u
        self._y, self._w, self._u = pitch_rad, rate_rad_s, command_m
        if first:
            return None
        self._dy.appendleft(dy)
        self._du.appendleft(du)
        if self._n * cfg.ts_s < cfg.warmup_s:  # bounded: counts only the warm-up
            self._n += 1
        trip = self._judge(dy, e, dw, rate_rad_s, clipped=clipped)
        if trip is not None:
            self.trips += 1
            self.restart()
            self._y, self._w, self._u = pitch_rad, rate_rad_s, command_m
        return trip

    def _judge(
        self, dy: float, e: float, dw: float, rate_rad_s: float, *, clipped: bool = False
    ) -> Trip | None:
        cfg = self.cfg
        ts = cfg.ts_s
        judged = self._n * ts >= cfg.warmup_s
        # frozen: a run of repeated values while the rate says the vehicle turned
        if abs(dy) <= cfg.frozen_tol_rad:
            self._run += 1
            self._run_motion += abs(rate_rad_s) * ts
        else:
            self._run, self._run_motion = 0, 0.0
        leak = math.exp(-ts / cfg.leak_tau_s)
        self._motion = leak * self._motion + ts * dw
        if judged:  # the sum starts once the scales have learnt the healthy residual
            self._cum = leak * self._cum + (0.0 if clipped else e)
        innov, motion = self._innovation()
        k = ts / cfg.scale_tau_s
        rate_lim = (
            cfg.rate_threshold_rad
            + cfg.scale_gain * self._rate_scale
            + cfg.rate_motion_gain * self._motion
        )
        model_lim = (
            cfg.model_threshold_rad
            + cfg.scale_gain * self._model_scale
            + cfg.model_motion_gain * motion
        )
        if judged:
            pk = self.peaks
            if self._run >= cfg.frozen_min_samples:
                pk["frozen"] = max(pk["frozen"], self._run_motion / cfg.frozen_motion_rad)
            pk["rate"] = max(pk["rate"], abs(self._cum) / rate_lim)
            if innov is not None and model_lim > 0:
                pk["model"] = max(pk["model"], abs(innov) / model_lim)
        trip: Trip | None = None
        if (
            judged
            and self._run >= cfg.frozen_min_samples
            and self._run_motion >= cfg.frozen_motion_rad
        ):
            trip = Trip("frozen", self._run_motion, cfg.frozen_motion_rad)
        elif judged and abs(self._cum) > rate_lim:
            trip = Trip("rate", abs(self._cum), rate_lim)
        elif judged and innov is not None and abs(innov) > model_lim:
            trip = Trip("model", abs(innov), model_lim)
        # the scales learn only from samples that passed (a fault does not widen them)
        if trip is None:
            if not clipped:
                self._rate_scale += k * (min(abs(e), rate_lim) - self._rate_scale)
            if innov is not None:
                self._model_scale += k * (min(abs(innov), model_lim) - self._model_scale)
        return trip

    def _innovation(self) -> tuple[float | None, float]:
        """The differenced model's one-step innovation and the size of its prediction
        (None until the histories are full)."""
        a, b, d = self.cfg.a, self.cfg.b, self.cfg.d
        if len(self._dy) < len(a) or len(self._du) < len(b) + d:
            return None, 0.0
        past = sum(ai * yi for ai, yi in zip(a[1:], list(self._dy)[1:], strict=False))
        # du history: index 0 is the command change that arrived with this sample
        # (u_{k-1} - u_{k-2}), i.e. q^-1 du; b[j] multiplies q^-(d+j) du
        hist = list(self._du)
        drive = sum(bj * hist[d + j - 1] for j, bj in enumerate(b) if j >= 1)
        return self._dy[0] + past - drive, abs(past) + abs(drive)


def check_config(
    ts_s: float, a: Iterable[float], b: Iterable[float], d: int, **overrides: float
) -> PitchCheckConfig:
    """A :class:`PitchCheckConfig` for the sampled model ``(a, b, d)`` at ``ts_s``."""
    return PitchCheckConfig(
        ts_s=ts_s,
        a=tuple(float(x) for x in a),
        b=tuple(float(x) for x in b),
        d=int(d),
        **overrides,  # type: ignore[arg-type]
    )
