"""The adaptive controller's rules (:class:`AdaptiveGuards`) and what it says it did
(:class:`AdaptiveStatus`): plain values, no behaviour."""

from __future__ import annotations

import math
from dataclasses import dataclass

#: the adaptive schemes: the seed's (reproduces its Table 2) and the robust one (default)
METHODS = ("paper", "robust")

#: two tone frequencies within this fraction of the second are the same tone (a ban, a
#: hold, a trial's added tones, a tone kept after a harm verdict)
SAME_TONE_FRAC = 0.05


def same_tone(w_rad: float, ref_rad: float) -> bool:
    """``w_rad`` is the tone ``ref_rad`` (within :data:`SAME_TONE_FRAC` of it)."""
    return abs(w_rad - ref_rad) <= SAME_TONE_FRAC * ref_rad


@dataclass(frozen=True, slots=True)
class AdaptiveGuards:
    """When a redesign is installed, refused, or replaced by the central controller.

    Parameters
    ----------
    min_modulus_margin : a redesign whose loop has ``1/max|Syp|`` below this is refused.
    w_min_rad, w_max_rad : tones outside this band (rad/sample) are not rejected: the
        central controller (integrator only) is the fallback.
    redesign_tol_rad : the estimate must move this much before Q is recomputed.
    max_rate_per_s : the fastest command change the actuator follows (the
        slider's speed limit, m/s). A tone whose cancellation needs a faster
        slider is refused: an internal model the actuator cannot realise only
        drives it into its rate limit. None: not checked.
    """

    min_modulus_margin: float = 0.15
    w_min_rad: float = 0.005
    w_max_rad: float = 0.9 * math.pi
    redesign_tol_rad: float = 1e-5
    max_rate_per_s: float | None = None
    #: robust scheme: every installed loop has max |Syp| <= max_syp (6 dB) and, by the
    #: small-gain bound, tolerates an extra delay of min_delay_samples
    max_syp: float = 1.99
    min_delay_samples: float = 1.0
    #: robust scheme: the notch widths tried, widest (fastest) first (rad/s)
    notch_rates_rad_s: tuple[float, ...] = (0.06, 0.035, 0.02, 0.012, 0.006)
    #: robust scheme: a new tone's internal model is faded in (and a lost one out) over
    #: this time: switched in at once, its transient carried DC that the loop amplified
    #: into degrees of pitch at Ts = 0.1 s
    fade_s: float = 6.0
    #: robust scheme, do no harm: once a new tone's model has had its fade, the window and
    #: three time constants of its notch, the tracking error's power (over
    #: ``harm_window_s``) must be below ``harm_ratio`` times what it was before, or the
    #: tone is taken out and its frequency barred for ``harm_ban_s``
    harm_window_s: float = 60.0
    harm_ratio: float = 1.0
    harm_ban_s: float = 600.0
    #: a tone set's verdict allows this much more (a tie is no harm): notches on real
    #: tones beside a larger one not yet found leave the power as it was (0.25 and 0.1 Hz
    #: beside 1 deg at 0.03 Hz at Ts = 0.5 s: 1.003 of it), and were taken out
    harm_tolerance: float = 0.05
    #: robust scheme, the watch of an installed change (controller.adaptive.watch): from
    #: its settling (at most ``fade_s`` + 10 s) on, for as long as it is in, a CUSUM on the
    #: error power's ratio to the power before it (scaled by the disturbance estimate's
    #: growth, at most ``watch_cap``), tuned to find ``watch_rho`` times it, alarm at
    #: ``watch_h``, on blocks of ``watch_block_s``; and a growth test of the envelope. A
    #: change found doing harm is taken out and its band barred for ``harm_ban_s``,
    #: doubled for each further harm there, at most ``harm_ban_max_s`` (or ``harm_ban_s``
    #: if longer); the bans are the hull's: a re-linearisation keeps them, a new hull
    #: model ends them (``RobustAdaptive.forget_harm``). After a harm no tone is added
    #: for ``tone_hold_s`` unless steady (the loop rings as after a reference step).
    #: ``watch = False``: the one-shot trial alone (the issue-10 rule)
    watch: bool = True
    watch_rho: float = 2.0
    watch_h: float = 9.2
    watch_block_s: float = 2.0
    watch_cap: float = 4.0
    harm_ban_max_s: float = 4800.0
    #: robust scheme: redesign when a tone moved by this fraction of the installed notch's
    #: width (the rejection at the tone is then within about this fraction of perfect),
    #: or by ``refine_tol_frac`` once the tone has settled (its wander below 1e-3)
    redesign_tol_frac: float = 0.03
    refine_tol_frac: float = 0.003
    #: robust scheme, broadband (a sea): every ``broadband_every_s`` of loop time, once
    #: ``broadband_min_s`` of the observer's past is in the spectrum monitor, the loop is
    #: shaped for the measured spectrum (controller.broadband) unless the tones the
    #: tracker shows hold at least ``narrowband_fraction`` of the disturbance's power (then
    #: the notches do the work), and only when the spectrum predicts it better than the
    #: loop in force by ``BroadbandSpec.min_gain``; a shaping is kept only if, after
    #: ``broadband_trial_s``, the tracking error's power is below what it was before
    broadband: bool = True
    broadband_every_s: float = 120.0
    broadband_min_s: float = 512.0
    narrowband_fraction: float = 0.95
    broadband_trial_s: float = 120.0
    #: after a re-linearisation (a reference step) the spectrum takes nothing in for this
    #: long: the new trim's transient in the observer is no sea
    broadband_hold_s: float = 300.0
    #: and for this long no tone is added to those the loop holds (the ones it holds are
    #: followed): under a wrong hull the step leaves the loop's own mode ringing, which
    #: the tracker reports as a tone, and a notch on it moves the mode it chases
    tone_hold_s: float = 300.0
    #: unless it is steady: seen for this long, and its amplitude now at least 0.8 of what
    #: it was when first seen (a ringing decays; a tone that was there before does not)
    hold_steady_s: float = 20.0
    #: robust scheme: a single tone that no full notch can take within the margins gets
    #: the deepest partial notch that keeps them, if it takes out at least this fraction
    #: of the tone (1: never; the tone is refused and the central loop runs)
    min_partial_depth: float = 0.25
    #: robust scheme: a tone set that no notch on its tones can take within the margins is
    #: tried with a *detuned* notch first (each pole pair moved off its tone, a fixed
    #: numerator factor of this degree beside them, searched for the margins); 0: never
    detune_degree: int = 3
    #: a detuned notch's search (0.1-1.4 s of CPU) runs at most once per this much loop
    #: time; a tracked tone's small moves re-use the last solution and cost 10 ms
    detune_every_s: float = 30.0
    #: a tone model is installed only if it takes out of the output at least this many
    #: times the sensor noise's power it lets in (predicted, on the measured noise;
    #: ``controller.adaptive.noise.noise_check``); 0: no such bar
    noise_pay_factor: float = 2.0

    def __post_init__(self) -> None:
        if not 0.0 < self.min_modulus_margin < 1.0:
            raise ValueError("adaptive.min_modulus_margin must lie in (0, 1)")
        if not 0.0 < self.w_min_rad < self.w_max_rad <= math.pi:
            raise ValueError("adaptive needs 0 < w_min_rad < w_max_rad <= pi")
        if not (math.isfinite(self.harm_tolerance) and 0.0 <= self.harm_tolerance < 1.0):
            raise ValueError("adaptive.harm_tolerance must lie in [0, 1)")
        if self.redesign_tol_rad < 0 or self.redesign_tol_frac < 0 or self.refine_tol_frac < 0:
            raise ValueError("adaptive redesign tolerances must be >= 0")
        if not 0.0 < self.min_partial_depth <= 1.0:
            raise ValueError("adaptive.min_partial_depth must lie in (0, 1]")
        if not 0 <= self.detune_degree <= 4:
            raise ValueError("adaptive.detune_degree must be an integer in 0-4")
        if not (math.isfinite(self.noise_pay_factor) and self.noise_pay_factor >= 0):
            raise ValueError("adaptive.noise_pay_factor must be a finite number >= 0")
        if not (math.isfinite(self.detune_every_s) and self.detune_every_s >= 0):
            raise ValueError("adaptive.detune_every_s must be a finite time >= 0")
        for name in ("broadband_hold_s", "tone_hold_s", "hold_steady_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"adaptive.{name} must be a finite time >= 0")
        for name in ("watch_rho", "watch_h", "watch_block_s", "watch_cap", "harm_ban_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"adaptive.{name} must be a finite number > 0")
        if self.watch_rho <= 1.0 or self.watch_cap < 1.0:
            raise ValueError("adaptive.watch_rho must be > 1 and adaptive.watch_cap >= 1")
        if not (math.isfinite(self.harm_ban_max_s) and self.harm_ban_max_s > 0):
            raise ValueError("adaptive.harm_ban_max_s must be a finite time > 0")
        if self.max_rate_per_s is not None and not self.max_rate_per_s > 0:
            raise ValueError("adaptive.max_rate_per_s must be > 0")


@dataclass(slots=True)
class AdaptiveStatus:
    """What the supervisor did, for telemetry and failsafe decisions."""

    installed_w_rad: float | None = None
    installed_tones: tuple[float, ...] = ()
    notch_rate_rad_s: float | None = None
    #: the fraction of the tone(s) the notch takes out at the tone: 1 for an internal
    #: model, less for a partial notch where no full one keeps the margins
    notch_depth: float = 1.0
    #: a detuned notch: its pole pair's angle minus the tone's (rad/sample); 0 on the tone
    notch_detune_rad: float = 0.0
    #: |Syp| at the (largest) tone the design leaves: the sampled error that leaves the
    #: least error between samples (controller.intersample); 0 for a plain internal model
    tone_residual: float = 0.0
    detune_searches: int = 0  # detuned-notch searches run
    shaping: str = ""
    redesigns: int = 0
    harm_trips: int = 0
    #: of those, the trips of the continuous watch (CUSUM or growth), after or beside the
    #: one-shot trial's verdict
    watch_trips: int = 0
    #: the broadband shaping in force, and its predicted RMS against the loop without it
    broadband: bool = False
    broadband_rms_ratio: float | None = None
    broadband_designs: int = 0
    broadband_solves: int = 0  # convex solves run (installed or not)
    refusals: int = 0
    last_refusal: str = ""
    fallback: bool = True
    fault: str = ""
