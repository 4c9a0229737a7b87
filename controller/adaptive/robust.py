"""The robust adaptive scheme: a shaped central loop, a three-tone tracker, guarded notches
that must keep 6 dB and one sample of delay margin, a watch of every installed change for
as long as it is in, and for a sea a loop shaped for the spectrum it measures.

The real-time path is :meth:`RobustAdaptive.act` (observe, apply what was staged,
command); everything else runs in :meth:`~RobustAdaptive.learn`, after the setpoint has
gone out, and stages its changes (:mod:`controller.adaptive.changes`) for the next
sample. The parts: :mod:`.notch` designs a tone set's model, :mod:`.checks` and
:mod:`.noise` judge it, :mod:`.watch` watches it once in (its trial: :mod:`.trial`),
:mod:`.hold` and :mod:`.sea` decide when tones or a shaping are wanted, :mod:`.jobs` runs
the slow designs.
"""

from __future__ import annotations

import math
from typing import Any

from numpy.typing import ArrayLike

from controller.adaptive.base import AdaptiveBase
from controller.adaptive.central import CentralLoop
from controller.adaptive.changes import SetBroadband
from controller.adaptive.detune import DetuneMemory, detune_all
from controller.adaptive.guards import AdaptiveGuards, same_tone
from controller.adaptive.hold import StepHold
from controller.adaptive.jobs import Job
from controller.adaptive.noise import NoiseMeter
from controller.adaptive.notch import NotchDesigner
from controller.adaptive.sea import SeaAction, SeaShaping
from controller.adaptive.trial import ErrorPower
from controller.adaptive.watch import BanBook, DisturbancePower, Watch
from controller.design import Plant
from controller.intersample import Intersample
from controller.shaping import BroadbandSpec
from controller.tones import Tone, ToneTracker, TrackerConfig


class RobustAdaptive(AdaptiveBase):
    """The robust scheme (see the module's docstring). ``fixed_w_rad`` (and its
    ``fixed_amplitude``) installs that tone's model and adapts nothing (mode RS)."""

    method = "robust"
    shaped_central = True

    def __init__(
        self,
        plant: Plant,
        p0: ArrayLike,
        *,
        tracker: TrackerConfig | None = None,
        fixed_w_rad: float | None = None,
        fixed_amplitude: float | None = None,
        **kw: Any,
    ) -> None:
        super().__init__(plant, p0, **kw)
        self.estimator = ToneTracker(plant.a, plant.ts_s, tracker)  #: the tones it follows
        self.estimator.set_model(plant.a, level=self._p_level())
        g = self.guards
        self.clock = 0  #: samples learned from (the watches' and bans' time)
        self.power = ErrorPower()  #: the tracking error's power (60 s)
        self.d_power = DisturbancePower()  #: the disturbance estimate's power (60 s)
        self.watch: Watch | None = None  #: the watch of the tone set installed
        self._trial_grown = 0  # tones added to the set on trial
        self.bans = BanBook()  #: frequency bands (and the sea's shaping) barred after harm
        self._tried: tuple[float, ...] = ()  # the tone set last designed for
        self._refined = -(10**9)
        self._to_learn: tuple[float, float, float] | None = None  # (r, y, w) of act
        self.sea = SeaShaping(plant.ts_s, g, self.estimator.cfg.min_amplitude)  #: a sea
        self._jumps = 0  # the tracker's count of tones replaced at once, last seen
        self.noise = NoiseMeter()  #: the sensor noise's variance, as last measured
        self.hold = StepHold()  #: the hold after a reference step
        self.detune = DetuneMemory()  #: the detuned notch's warm starts
        self._detune_job: Job | None = None
        self.notch = NotchDesigner(self)  #: designs a tone set's model
        self._shape_central()
        self.fixed_w_rad = fixed_w_rad
        self.adapt = fixed_w_rad is None
        if fixed_w_rad is not None:
            amp = fixed_amplitude if fixed_amplitude is not None else 0.0
            self.install_tones((Tone(fixed_w_rad, amp, math.inf),))

    @property
    def broadband_spec(self) -> BroadbandSpec:
        return self.sea.spec

    @property
    def spectrum(self) -> Any:
        """The observer's spectrum monitor."""
        return self.sea.monitor

    @property
    def guards(self) -> AdaptiveGuards:
        """The rules, read by every part at each use: new rules apply from the next
        sample (the sea's part included)."""
        return self._guards

    @guards.setter
    def guards(self, g: AdaptiveGuards) -> None:
        self._guards = g
        sea = getattr(self, "sea", None)
        if sea is not None:
            sea.guards = g

    def put_tones(self, tones: tuple[Tone, ...]) -> None:
        """The tones whose model is now in (the designer's, having installed it)."""
        self._tones = tones

    def _shape_central(self) -> None:
        sh = self.central.shaped
        assert sh is not None
        self.status.shaping = sh.status
        self.rst.set_shaping(sh.pole, sh.coef, sh.fixed)
        self.notch.recent.forget()  # a new central design: every notch is checked again

    # --- changes -------------------------------------------------------------------

    def install_tones(self, tones: tuple[Tone, ...]) -> bool:
        """Install the internal model of ``tones`` with the widest notch that keeps the
        margins (:meth:`NotchDesigner.install`); False (with a reason) if no tone could
        be. Staged while learning."""
        return self.notch.install(tones)

    def set_plant(
        self,
        plant: Plant,
        p0: ArrayLike,
        intersample: Intersample | None = None,
        *,
        central: CentralLoop | None = None,
    ) -> None:
        """Re-linearised model (gain scheduling): a new central loop, same signals; the
        installed tones are designed again on it (their resonators' state carries on).
        ``intersample``: the new model's continuous form (None: a plain internal model);
        ``central``: its central loop if a background job designed it already
        (:meth:`central_designer`), which leaves only the cheap part here. Not on the
        real-time path."""
        staged = self.changes.discard()  # a decision staged on the old model is made anew
        self._new_central(plant, p0, intersample, central)
        # the bans stay: the same hull at another trim (forget_harm: a new hull model)
        self.watch = None  # the tones designed anew below are watched afresh
        self._shape_central()
        # no tone is added for tone_hold_s but those known at the step: installed, and
        # (a sea's shaping in force, which set the notches aside) those the tracker shows
        known = [*self._tones, *self.estimator.tones()]
        until = self.clock + round(self.guards.tone_hold_s / plant.ts_s)
        self.hold.start(until, tuple(t.w_rad for t in known))
        self._sea_do(self.sea.clear())  # the observer is another signal on the new model
        self.estimator.set_model(plant.a, level=self._p_level())
        if self._tones:
            self.install_tones(self._tones)
        elif staged:  # the staged decision was a fall-back
            self.fall_back()

    def _sea_do(self, actions: list[SeaAction]) -> None:
        """Carry out what the sea's logic decided, in order."""
        st = self.status
        for a in actions:
            if a.kind == "refuse":
                st.harm_trips += a.harm
                st.watch_trips += a.watch
                if a.harm:
                    self._hold_after_harm()
                self.refuse(a.why)
            elif a.kind == "remove":
                self.changes.do(SetBroadband(0.0, (), ()))
                st.broadband = False
                st.broadband_rms_ratio = None
                st.fallback = not self._tones
            else:
                assert a.design is not None
                if self._tones:  # the sea's peaks were notched: the shaping replaces them
                    self.fall_back()
                    self._tried = ()
                self.watch = None  # the shaping is watched by the sea's part
                d = a.design
                self.changes.do(SetBroadband(d.pole, d.coef, d.fixed))
                st.broadband = True
                st.broadband_designs += 1
                st.redesigns += 1
                st.broadband_rms_ratio = a.ratio
                st.fallback = False
        st.broadband_solves = self.sea.solves

    # --- the real-time path ------------------------------------------------------------

    def act(self, r: float, y: float) -> float:
        """The sample's command: observe ``y``, apply what the last :meth:`learn` staged,
        compute, saturate, commit. The real-time path: the command waits only for the
        RST law; a redesign decided from w(t) acts from t + 1."""
        self._check_input(r, y)
        if self._to_learn is not None:  # the last sample's learning never ran: run it
            self.learn()
        w = self.rst.observe(y)
        self.changes.apply_all()
        self._to_learn = (r, y, w)
        return self._command(r)

    # --- learning, after the command ------------------------------------------------

    def learn(self) -> None:
        """The estimation and redesign for the sample :meth:`act` just commanded
        (nothing if it ran already): the tracker takes w(t), the trials the tracking
        error, and what is decided is staged for the next sample."""
        todo, self._to_learn = self._to_learn, None
        if todo is None:
            return
        r, y, w = todo
        self.changes.staging = True
        try:
            est = self.estimator
            est.update(w)
            self.d_power.push(est.last_p, math.exp(-self.plant.ts_s / self.guards.harm_window_s))
            if est.jumps != self._jumps:  # the disturbance changed at once: the
                self._jumps = est.jumps  # spectrum of its past describes another one
                self.sea.monitor.clear()
            self.sea.monitor.push(est.last_p)
            if self.adapt:
                self.judge(r - y)
                self.follow()
                if self.guards.broadband and self.fixed_w_rad is None:
                    self._sea_do(
                        self.sea.step(
                            self.clock, r - y, central=self.central, tones=self._sea_tones,
                            power=self.power.value, d_power=self.d_power.value,
                            noise=self.noise, bans=self.bans,
                            background=self.background,
                        )
                    )  # fmt: skip
        finally:
            self.changes.staging = False

    def _sea_tones(self) -> list[float]:
        return [t.w_rad for t in self.estimator.tones() if not self.bans.banned(t.w_rad)]

    def judge(self, e: float) -> None:
        """Do no harm (:mod:`.watch`): the tone set installed is watched from its settling
        on for as long as it is in. Its trial compares the error's mean power over
        ``harm_window_s``, once the set has had its fade and three time constants of its
        notch, with the power before it (no better by ``harm_ratio`` is harm); the CUSUM
        and the growth test keep comparing it after. A set found doing harm has its new
        tones taken out (the set before it stays, and is watched against the power it
        had) and their bands barred (:class:`~.watch.BanBook`: ``harm_ban_s``, doubled at
        each repeat, at most ``harm_ban_max_s``). The trial's window starts after the
        settling: an average that still remembered the install's transient took out
        notches that were working (0.2 deg of noise at Ts = 0.1 s)."""
        g = self.guards
        self.power.push(e, math.exp(-self.plant.ts_s / g.harm_window_s))
        self.clock += 1
        self.bans.expire(self.clock)
        watch = self.watch
        if watch is None:
            return
        if not self._tones:
            self.watch = None  # nothing in to watch: the central loop runs
            return
        why = watch.observe(self.clock, e, self.d_power.value)
        if why is None:
            if not watch.in_trial and not watch.continuous:
                self.watch = None  # the one-shot rule: passed, and no longer watched
            return
        self.watch = None
        added = watch.subject
        if not added:
            return
        ts = self.plant.ts_s
        self.bans.add(
            added, self.clock, first=round(g.harm_ban_s / ts), cap=round(g.harm_ban_max_s / ts)
        )
        self.status.harm_trips += 1
        self.status.watch_trips += not why.startswith("no better")
        self.refuse(
            "harm with the tone model at "
            + ", ".join(f"{w / (2 * math.pi * ts):.3g} Hz" for w in added)
            + f": {why}, taken out"
        )
        keep = tuple(t for t in self._tones if not any(same_tone(t.w_rad, w) for w in added))
        self._tried = ()
        self._hold_after_harm(keep)
        if keep and self.install_tones(keep):
            # the set before the harmful one, watched against the power it had then
            self.watch = Watch.put_on(
                g, ts, self.clock, settle=round(g.fade_s / ts), window=0,
                before=watch.before, d_before=watch.d_before, threshold=watch.trial.threshold,
                subject=tuple(t.w_rad for t in keep), trial=False,
            )  # fmt: skip
        elif not keep:
            self.fall_back()

    def _hold_after_harm(self, keep: tuple[Tone, ...] = ()) -> None:
        """After a harm the loop rings as after a reference step: no tone is added for
        ``tone_hold_s`` unless steady (a notch on the ringing chases the mode it moves)."""
        until = self.clock + round(self.guards.tone_hold_s / self.plant.ts_s)
        self.hold.start(until, tuple(t.w_rad for t in keep))

    def forget_harm(self) -> None:
        """A new hull model (not a re-linearisation of the same one): what did harm on
        the old hull is no evidence on this one, and every ban ends with its count. Not
        on the real-time path."""
        self.bans.clear()

    def follow(self) -> None:
        """Follow the tracker's significant tones: design a new or moved tone set once,
        and put a set with a new tone on trial."""
        if self.status.broadband:
            return  # the loop is shaped for the measured spectrum: the sea decides
        self._detune_step()
        found = tuple(t for t in self.estimator.tones() if not self.bans.banned(t.w_rad))
        if self.hold.active(self.clock):  # after a reference step: no ringing
            need = round(self.guards.hold_steady_s / self.plant.ts_s)
            found = self.hold.admit(found, self._tones, self.clock, need)
        g = self.guards
        rate = self.status.notch_rate_rad_s or g.notch_rates_rad_s[0]
        width = rate * self.plant.ts_s
        # a refinement (a settled tone that moved a little) at most once a minute: a
        # slowly drifting tone would otherwise be redesigned every estimation step
        settled = all(t.wander < 1e-3 for t in found)
        refine = settled and self.clock - self._refined >= round(60.0 / self.plant.ts_s)
        tol = (g.refine_tol_frac if refine else g.redesign_tol_frac) * width
        if not found:
            self._tried = ()
            if self._tones or not self.status.fallback:
                self.fall_back()
            return
        seen = tuple(sorted(t.w_rad for t in found))  # by frequency: the order is no news
        tried = self._tried
        same = len(seen) == len(tried) and all(
            abs(a - b) <= tol for a, b in zip(seen, tried, strict=True)
        )
        if same:
            return
        self._tried = seen  # a new tone set (or one that moved): design it once
        if refine:
            self._refined = self.clock
        before = self._tones
        trial = self.watch if self.watch is not None and self.watch.in_trial else None
        if self.install_tones(found) and (trial is None or self._trial_grown < 2):
            added = tuple(
                t.w_rad for t in self._tones if not any(same_tone(t.w_rad, b.w_rad) for b in before)
            )
            if added:
                self._start_trial(trial, added)

    def _start_trial(self, trial: Watch | None, added: tuple[float, ...]) -> None:
        """Put a set with new tones on trial and under watch, judged once it has had its
        chance (its notch converges with time constant 1 / rate). A tone added while
        another is on trial: the whole set is judged, from now, against the loop before
        the first (judged alone, the first's window held the second tone coming in and its
        notch's transient: 0.2 Hz beside 0.05 Hz was taken out at every rate); at most
        twice, or a flickering tone would put the verdict off. A verdict held for the set
        it judged: a tone barred once beside an unmodelled larger one is tried again (a
        tone barred twice stays barred: :meth:`~.watch.BanBook.lift_first`)."""
        g = self.guards
        ts = self.plant.ts_s
        rate_now = self.status.notch_rate_rad_s or g.notch_rates_rad_s[0]
        settle = round((g.fade_s + 3.0 / rate_now) / ts)
        self.bans.lift_first()
        prev: tuple[float, ...] = ()
        if trial is None:
            self._trial_grown = 0
            base, d_base = self.power.value, self.d_power.value
        else:
            self._trial_grown += 1
            base, d_base, prev = trial.before, trial.d_before, trial.subject
        threshold = g.harm_ratio * (1.0 + g.harm_tolerance)
        self.watch = Watch.put_on(
            g, ts, self.clock, settle=settle, window=round(g.harm_window_s / ts), before=base,
            d_before=d_base, threshold=threshold, subject=prev + added,
        )  # fmt: skip

    # --- the detuned notch's background search --------------------------------------

    def _detune_step(self) -> None:
        """Take a finished search (its solution becomes the warm start and the same
        tones are designed again now), or let a put-off search run."""
        mem = self.detune
        job = self._detune_job
        if job is not None:
            done = self.background.take(job, self.clock)
            if done is None:
                return
            self._detune_job = None
            if done.error is not None:
                self.refuse(f"detuned notch search failed: {type(done.error).__name__}")
                return
            central, found = done.result
            if found is None or central is not self.central:
                return
            mem.warm[len(found.offsets)] = (found.rate, found.offsets, found.f)
            self._tried = ()  # the same tones, designed again now
        elif mem.retry and self.clock >= mem.next_at:
            mem.retry = False
            self._tried = ()  # the put-off search may run now: the same tones again

    def search_detuned(self, ws: list[float], s0_at: list[complex]) -> Any:
        """A detuned notch's search for ``ws`` (:func:`detune_all`): its result now
        (inline), or None with the search started in the background."""
        mem = self.detune
        warm = mem.warm.get(len(ws))
        if self.background.inline:
            return detune_all(self.central, self.guards, ws, s0_at, warm)
        self._detune_job = self.background.start(
            "detune", self.clock, _detune_job, self.central, self.guards, ws, s0_at, warm
        )
        return None

    @property
    def detune_busy(self) -> bool:
        """A search is under way."""
        return self._detune_job is not None

    def bar_noise(self) -> float:
        """The sensor noise's variance the noise bar weighs; 0 when there is no bar
        (turned off, or the controller told its tone)."""
        if self.guards.noise_pay_factor <= 0 or self.fixed_w_rad is not None:
            return 0.0
        stale = round(2.0 * self.guards.broadband_every_s / self.plant.ts_s)
        return self.noise.variance(self.sea.monitor, self.clock, stale)

    def reset(self, *, y0: float, u0: float) -> None:
        """Bumpless restart from a steady state."""
        self._to_learn = None  # a sample from before the restart teaches nothing now
        self.rst.reset(y0=y0, u0=u0)
        self.estimator.set_model(self.plant.a, level=self._p_level())


def _detune_job(central: Any, g: Any, ws: list[float], s0_at: list[complex], warm: Any) -> Any:
    """A background search: (the snapshot it was for, its result)."""
    return central, detune_all(central, g, ws, s0_at, warm)
