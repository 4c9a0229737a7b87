"""A sea: the loop shaped for the disturbance spectrum the observer measures, when the
tracker's tones do not hold its power (the robust scheme's broadband part).

Every ``broadband_every_s`` of loop time, once ``broadband_min_s`` of the observer's past
is in the spectrum monitor, the predicted output variance of three loops is compared on
the measured spectrum (:func:`sea_design`, a pure function that may run in a background
job): the notches on the tracker's tones, the shaping in force, and a new shaping (a
convex solve, :func:`controller.shaping.shape_for_spectrum`). :class:`SeaShaping` keeps
the state and says what it decides as :class:`SeaAction` values; a shaping it installs
is on trial and under watch like any change (:class:`~controller.adaptive.watch.Watch`),
and barred after harm in the same book as the tones (its band: ``None``).
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from controller.adaptive.central import CentralLoop
from controller.adaptive.guards import AdaptiveGuards
from controller.adaptive.jobs import Background, Job
from controller.adaptive.noise import NoiseMeter
from controller.adaptive.watch import BanBook, Watch
from controller.broadband import MeasuredSpectrum, SpectrumMonitor
from controller.shaping import BroadbandDesign, BroadbandSpec, shape_for_spectrum


@dataclass(frozen=True, slots=True)
class SeaDesign:
    """The decision's numbers on one measured spectrum (predicted output variances)."""

    design: BroadbandDesign
    #: the central loop it was designed for: void once the loop has another
    central: CentralLoop
    tones: bool
    line: float
    j_notch: float
    j_now: float | None
    j_new: float | None
    j_central: float
    #: a convex solve ran for it
    solved: bool


@dataclass(frozen=True, slots=True)
class SeaAction:
    """What the sea's logic decided: put a shaping in (replacing any notches), take the
    shaping out, or say why not (``harm``: taken out for harm)."""

    kind: Literal["install", "remove", "refuse"]
    design: BroadbandDesign | None = None
    ratio: float | None = None
    why: str = ""
    harm: bool = False
    #: the harm was found by the continuous watch (not the trial's verdict)
    watch: bool = False


def sea_design(
    central: CentralLoop,
    spec: MeasuredSpectrum,
    tones: list[float],
    width: float,
    now: BroadbandDesign | None,
    *,
    bb_spec: BroadbandSpec,
    min_tone: float,
    narrowband_fraction: float,
) -> SeaDesign:
    """The predicted output variance of the notches on the tracker's ``tones`` (their
    bins rejected, the rest through the central loop), of the shaping in force ``now``,
    and of a new one (solved here unless the spectrum is a tone's or the noise's)."""
    g1, g2, h1, h2 = central.broadband_curves()
    w, phi = spec.w_rad, spec.phi
    uni = np.linspace(math.pi / 256, math.pi, 256)
    nv = spec.noise_var
    g1w, g2w, g1u, g2u = g1(w), g2(w), g1(uni), g2(uni)

    def cost(q_w: Any, q_u: Any, mask: Any = None) -> float:
        """Predicted output variance: the disturbance through Syp, the sensor noise
        through Typ = 1 - Syp (``mask``: the bins that count)."""
        sw = np.abs(g1w - g2w * q_w) ** 2
        dist = float(np.sum(phi * sw)) if mask is None else float(np.sum(phi[mask] * sw[mask]))
        return dist + nv * float(np.mean(np.abs(1.0 - (g1u - g2u * q_u)) ** 2))

    near = spec.near(tones, width)
    line = spec.fraction_near(tones, width)
    j_central = cost(0.0, 0.0)
    j_notch = cost(0.0, 0.0, ~near)
    j_now = cost(now.at(w), now.at(uni)) if now is not None else None
    # broadband shaping is for a disturbance, not for the sensor noise alone: the
    # disturbance's part of the central loop's variance must be the larger, and its
    # power at least a quarter of the noise's (a few bins of noise's own scatter are
    # not a sea) and that of a tone the tracker would report (without a disturbance, a
    # reference step's rounding was shaped for)
    noise_part = nv * float(np.mean(np.abs(1.0 - g1u) ** 2))
    solved = False
    if now is None and tones and line >= narrowband_fraction:  # no solve
        d = BroadbandDesign(0.0, (), central.qfixed, j_central, j_central, "tonal")
    elif (
        j_central - noise_part < 2.0 * noise_part
        or spec.total < 0.25 * nv
        or spec.total < 0.5 * min_tone**2  # nothing to speak of
    ):
        d = BroadbandDesign(0.0, (), central.qfixed, j_central, j_central, "noise, no sea")
    else:
        solved = True
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # cvxpy's "may be inaccurate": checked below
            d = shape_for_spectrum(
                g1, g2, h1, h2, central.plant.ts_s, w, phi, nv,
                fixed=central.qfixed, spec=bb_spec, sup_ref=central.sup0,
            )  # fmt: skip
    j_new = cost(d.at(w), d.at(uni)) if d.coef else None
    return SeaDesign(d, central, bool(tones), line, j_notch, j_now, j_new, j_central, solved)


class SeaShaping:
    """The sea's state: the spectrum monitor, the shaping in force, its watch, the next
    decision's sample, a design under way (its bans are in the scheme's book)."""

    def __init__(self, ts_s: float, g: AdaptiveGuards, min_tone: float) -> None:
        self.guards = g
        self.ts_s = ts_s
        self.spec = BroadbandSpec()  #: the convex shaping's demands
        self.monitor = SpectrumMonitor(ts_s)  #: the observer's spectrum
        self.min_tone = min_tone  #: the smallest tone the tracker reports (rad)
        self.design: BroadbandDesign | None = None  #: the shaping in force
        self.solves = 0  #: convex solves run (installed or not)
        self._next = 0
        self._watch: Watch | None = None
        self._job: Job | None = None

    @property
    def in_force(self) -> bool:
        """A shaping is in force."""
        return self.design is not None

    @property
    def busy(self) -> bool:
        """A design is under way in the background."""
        return self._job is not None

    def remove(self) -> SeaAction:
        """Take the shaping out (faded)."""
        self.design = None
        self._watch = None
        return SeaAction("remove")

    def step(
        self,
        clock: int,
        e: float,
        *,
        central: CentralLoop,
        tones: Callable[[], list[float]],
        power: float,
        d_power: float,
        noise: NoiseMeter,
        background: Background,
        bans: BanBook,
    ) -> list[SeaAction]:
        """One sample (``e`` the tracking error, ``tones()`` the tracker's unbarred tones,
        ``power`` the error's power now, ``d_power`` the disturbance estimate's): watch
        the shaping in force, take a finished design, and every ``broadband_every_s``
        decide again; a shaping found doing harm is taken out and barred in ``bans``."""
        g = self.guards
        out: list[SeaAction] = []
        if self._job is not None:
            done = background.take(self._job, clock)
            if done is not None:
                self._job = None
                if done.error is not None:
                    out.append(
                        SeaAction(
                            "refuse", why=f"broadband shaping failed: {type(done.error).__name__}"
                        )
                    )
                else:
                    out += self._apply(done.result, central, clock, power, d_power)
        if self._watch is not None and self.in_force:
            why = self._watch.observe(clock, e, d_power)
            if why is None and not (self._watch.in_trial or self._watch.continuous):
                self._watch = None  # the one-shot rule: passed, no longer watched
            elif why is not None:
                out.append(
                    SeaAction(
                        "refuse", why=f"harm with the broadband shaping: {why}, taken out",
                        harm=True, watch=not why.startswith("no better"),
                    )
                )  # fmt: skip
                ts = self.ts_s
                bans.add(
                    (None,), clock, first=round(g.harm_ban_s / ts),
                    cap=round(g.harm_ban_max_s / ts),
                )  # fmt: skip
                out.append(self.remove())
        mon = self.monitor
        if clock < self._next or mon.seconds < g.broadband_min_s:
            return out
        self._next = clock + round(g.broadband_every_s / self.ts_s)
        if bans.banned(None) or self._job is not None:
            return out
        spec = mon.spectrum()
        noise.put(spec.noise_var, clock)
        if spec.total <= 0.0:
            if self.in_force:
                out.append(self.remove())
            return out
        # what a notch rejects, on this spectrum: a tone's Welch bins (a Hann window puts
        # a line within two bins of its frequency)
        ts = self.ts_s
        width = max(2.0 * 2.0 * math.pi * ts / (mon.nperseg * mon.te_s), 0.01 * ts)
        args = (central, spec, tones(), width, self.design)
        kw: dict[str, Any] = {
            "bb_spec": self.spec,
            "min_tone": self.min_tone,
            "narrowband_fraction": g.narrowband_fraction,
        }
        if background.inline:
            out += self._apply(sea_design(*args, **kw), central, clock, power, d_power)
        else:
            self._job = background.start("sea", clock, _sea_job, args, kw)
        return out

    def _apply(
        self, got: SeaDesign, central: CentralLoop, clock: int, power: float, d_power: float
    ) -> list[SeaAction]:
        """Notches, the shaping in force, a new shaping, or the central loop: whichever the
        spectrum predicts best, by a clear margin (``min_gain``) over the loop in force."""
        self.solves += got.solved
        if got.central is not central:
            return []  # designed for a central loop that has since changed
        k = self.spec.min_gain
        d = got.design
        j_new, j_now, j_notch = got.j_new, got.j_now, got.j_notch
        # the loop in force: the shaping, or else the notches on the tones (or the central)
        j_in_force = j_now if (self.in_force and j_now is not None) else j_notch
        # tones that hold (nearly) all the disturbance's power are the notches' work: an
        # internal model rejects a line exactly and follows it as it moves, where a
        # shaping designed on 17 minutes of spectrum only dents it
        # (hysteresis: a shaping in force gives way only to a spectrum that is all line, or
        # that the notches are predicted to do clearly better on; a sea with a strong tone
        # in it sits near the threshold, and each switch cost it a degree, measured)
        tonal = got.tones and got.line >= self.guards.narrowband_fraction
        if self.in_force:
            if got.tones and (got.line >= 0.99 or j_notch < k * j_in_force):
                return [self.remove()]  # a tone's world now: the notches take over
        elif tonal:
            return []
        if j_new is None:
            quiet = d.status in ("tonal", "noise, no sea") or d.status.startswith("no disturb")
            if not self.in_force and not quiet:  # a failure worth saying (solver, infeasible)
                return [SeaAction("refuse", why=f"broadband shaping: {d.status}")]
            return []
        if not j_new < (0.9 if self.in_force else k) * j_in_force:
            return []
        newly = not self.in_force
        self.design = d
        jc = got.j_central
        ratio = math.sqrt(j_new / jc) if jc > 0 else None
        if newly:  # on trial and watched once faded in and settled
            g, ts = self.guards, self.ts_s
            self._watch = Watch.put_on(
                g, ts, clock, settle=round((g.fade_s + 30.0) / ts),
                window=round(g.broadband_trial_s / ts), before=power, d_before=d_power,
                threshold=g.harm_ratio,
            )  # fmt: skip
        return [SeaAction("install", design=d, ratio=ratio)]

    def clear(self) -> list[SeaAction]:
        """A new central loop: the spectrum is another signal on it (held for
        ``broadband_hold_s``), and a shaping designed for the old loop is taken out."""
        self.monitor.clear(hold_s=self.guards.broadband_hold_s)
        return [self.remove()] if self.in_force else []


def _sea_job(args: tuple[Any, ...], kw: dict[str, Any]) -> SeaDesign:
    return sea_design(*args, **kw)
