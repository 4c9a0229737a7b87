"""The checks an operator's controller parameter passes on the model before it applies.

Every loop a parameter would make is judged on the sampled hull model at the trim of
the pitch reference in force (:meth:`hil.controllers.LoopSetup.plant`), whatever mode
is active: a PID gain applies when PID is next engaged, so it is checked when it is
set. The loop must be stable and keep the margins the designs keep
(:data:`MIN_MODULUS_MARGIN`, :data:`MIN_DELAY_MARGIN_SAMPLES`). The reference's slew
rate is judged by what its ramp asks of the slider over the whole reference range
(:func:`check_reference_rate`). Pure: numbers in, a :class:`Verdict` out; the
supervisor refuses a parameter whose verdict is not ok.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass

from controller.pid import LoopMargins, PIDGains, pid_margins
from controller.poly import DesignError
from hil.controllers import LoopSetup, ScheduledRS, make_rs
from plant_sim.glider import ModelError, trim

#: the least modulus margin (1 / max |Syp|) a loop set from the ground may have
MIN_MODULUS_MARGIN = 0.5
#: the least delay margin (samples) a loop set from the ground may have
MIN_DELAY_MARGIN_SAMPLES = 1.0
#: the share of the slider's speed limit a reference ramp may ask for in steady state (the
#: rest is the loop's own: its transient at the ramp's ends and the disturbance's
#: rejection). Measured in mode RS on the nonlinear plant at Ts 0.1 s, a ramp from +45 to
#: -45 deg asking 18 % (2 deg/s) or 28 % (3 deg/s) of it at -45 deg peaks at 16 % and 23 %
#: and settles; 37 % (4 deg/s) peaks at 88 % with a 13 deg excursion at the ramp's end,
#: 46 % (5 deg/s) runs into the rate limit
REF_RATE_SLIDER_SHARE = 0.25
#: the operator's reference range (PITCH_REF_DEG): a ramp may cross any trim in it
REFERENCE_RANGE_DEG = (-45.0, 45.0)
#: how far below a limit a margin may read and still pass: the PID tuner holds its
#: 0.5 on its own frequency grid, and the tuned loop reads 0.49999 on another
GRID_TOL = 1e-3


@dataclass(frozen=True, slots=True)
class Verdict:
    """What a check decided about one loop."""

    #: the loop is stable and keeps both margins
    ok: bool
    #: the first requirement it fails: "", "trim", "design", "stability", "modulus margin",
    #: "delay margin"; for the reference's rate "range" or "slider rate"
    failed: str
    #: the reason, short enough for one STATUSTEXT after ``refused NAME: ``
    text: str
    #: the loop's numbers (None when no loop was made: no trim, no design)
    margins: LoopMargins | None = None


def judge(margins: LoopMargins) -> Verdict:
    """The verdict on a loop with ``margins``: stability first, then each margin."""
    if not margins.stable:
        why = f"unstable loop (pole |z| {margins.spectral_radius:.3g})"
        return Verdict(False, "stability", why, margins)
    if not margins.modulus_margin >= MIN_MODULUS_MARGIN - GRID_TOL:
        why = f"modulus margin {margins.modulus_margin:.3f} < {MIN_MODULUS_MARGIN:g}"
        return Verdict(False, "modulus margin", why, margins)
    if not margins.delay_margin_samples >= MIN_DELAY_MARGIN_SAMPLES - GRID_TOL:
        why = f"delay margin {margins.delay_margin_samples:.2f} < 1 sample"
        return Verdict(False, "delay margin", why, margins)
    return Verdict(True, "", "", margins)


def check_trim(setup: LoopSetup, reference_rad: float) -> Verdict:
    """A trim exists at ``reference_rad`` within the slider's travel."""
    try:
        trim(setup.params, reference_rad)
    except ModelError:
        return Verdict(False, "trim", f"no trim at {math.degrees(reference_rad):.1f} deg")
    return Verdict(True, "", "")


def check_pid(setup: LoopSetup, reference_rad: float, gains: PIDGains) -> Verdict:
    """The PID of ``gains`` on the model at the trim of ``reference_rad``."""
    at = check_trim(setup, reference_rad)
    if not at.ok:
        return at
    return judge(pid_margins(setup.plant(reference_rad), gains))


def check_reference(setup: LoopSetup, reference_rad: float, gains: PIDGains | None) -> Verdict:
    """A new pitch reference: a trim exists there, and the PID of ``gains`` (None: no PID
    design) is stable on the model at that trim.

    Its margins are not demanded there: the PID is tuned to 0.5 of modulus margin at the
    start trim and has 0.42-0.47 elsewhere between -10 and 20 deg, so demanding them would
    pin the reference to the start; the RS modes redesign themselves at the new trim."""
    if gains is None:
        return check_trim(setup, reference_rad)
    v = check_pid(setup, reference_rad, gains)
    if v.failed in ("trim", "stability"):
        return v
    return Verdict(True, "", "", v.margins)


def rs_margins(ctrl: ScheduledRS) -> LoopMargins:
    """The margins of the RS loop ``ctrl`` runs now."""
    mm, dm_s = ctrl.ctrl.margins()
    return LoopMargins(ctrl.ctrl.spectral_radius(), mm, dm_s / ctrl.setup.ts_s)


def check_rs(setup: LoopSetup, reference_rad: float, *, freq_hz: float | None) -> Verdict:
    """The RS design of ``setup`` (its poles; the known tone ``freq_hz``, None: the
    central design only) made on the model at the trim of ``reference_rad``.

    The design is made afresh at that trim, inline, for this check only: the modes'
    own designs follow the reference by gain scheduling."""
    at = check_trim(setup, reference_rad)
    if not at.ok:
        return at
    here = dataclasses.replace(setup, theta0_rad=reference_rad)
    try:
        ctrl = make_rs(here, freq_hz=freq_hz, adaptive=False)
    except (DesignError, ValueError) as exc:
        return Verdict(False, "design", f"no valid design: {exc}")
    return judge(rs_margins(ctrl))


@functools.lru_cache(maxsize=8)
def least_static_gain(setup: LoopSetup) -> tuple[float, float]:
    """(|K| rad/m, pitch deg): the smallest static gain ``B(1) / A(1)`` from slider to
    pitch of the sampled model over the trims of the operator's reference range, every
    5 deg, and where it is. A ramp of the reference at ``rate`` holds the slider, once the
    loop follows it, at ``rate / |K|``: the least gain asks the most of the slider.
    Hundreds of ms of linearisations, kept per set-up."""
    lo, hi = REFERENCE_RANGE_DEG
    worst = (math.inf, math.nan)
    for k in range(round((hi - lo) / 5.0) + 1):
        deg = lo + 5.0 * k
        plant = setup.plant(math.radians(deg))
        gain = abs(float(sum(plant.b)) / float(sum(plant.a)))
        worst = min(worst, (gain, deg))
    return worst


def check_reference_rate(setup: LoopSetup, rate_rad_s: float) -> Verdict:
    """A slew-rate limit ``rate_rad_s`` of the operator's reference, judged by what its
    ramp asks of the slider on the model: at the trim of least static gain in the
    reference range the ramp needs the slider at ``rate / |K|``, and that may be at most
    :data:`REF_RATE_SLIDER_SHARE` of the slider's speed limit (a step's ramp faster than
    that drives the slider into its rate limit, where the loop leaves its design)."""
    if not (math.isfinite(rate_rad_s) and rate_rad_s > 0):
        return Verdict(False, "range", "the rate must be finite and above 0")
    gain, at_deg = least_static_gain(setup)
    limit = setup.params.slider.speed_max_m_s
    share = rate_rad_s / gain / limit
    if not share <= REF_RATE_SLIDER_SHARE:
        most = math.degrees(REF_RATE_SLIDER_SHARE * limit * gain)
        why = (
            f"{math.degrees(rate_rad_s):.3g} deg/s asks {100 * share:.0f}% of the slider's"
            f" rate limit at {at_deg:g} deg (max {100 * REF_RATE_SLIDER_SHARE:.0f}%:"
            f" {most:.2f} deg/s)"
        )
        return Verdict(False, "slider rate", why)
    return Verdict(True, "", "")
