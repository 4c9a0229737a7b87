"""Parameter changes that need a new design (the central poles, mode RS's tone), made off
the control loop and installed at a tick boundary.

A PARAM_SET of ``POLE_WN``, ``POLE_ZETA``, ``POLE_AUX_RATE`` or ``RS_TONE_HZ`` costs
seconds of CPU: the check on the model (:func:`hil.onboard.paramcheck.check_rs`) and
the designs of the RS modes. :class:`Redesigns` runs each as one background job
(:class:`~controller.adaptive.jobs.Background`, on the loop's design worker) from a
:class:`Basis` handed over by value; the job's check decides, and the supervisor
installs what it made at the tick the job is taken on: in lockstep exactly
``delay_ticks`` after the tick it was asked on (two runs of one script decide the same
commands), in real time at the first tick after it is done. Until then the loop runs
the design in force. One job at a time: a request while one is under way waits, the
latest value per parameter (bounded by the number of parameters).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

from controller.adaptive import Background
from controller.adaptive.jobs import Job
from controller.poly import DesignError
from hil.controllers import LoopSetup, ScheduledRS, make_rs
from hil.onboard.paramcheck import check_rs
from protocols.modes import Mode

#: the parameters a redesign job serves, and the field of the central poles each sets
POLE_FIELDS = {"POLE_WN": "wn_rad_s", "POLE_ZETA": "zeta", "POLE_AUX_RATE": "aux_rate_rad_s"}
REDESIGNED = (*POLE_FIELDS, "RS_TONE_HZ")


@dataclass(frozen=True, slots=True)
class Basis:
    """What a redesign is made from, by value (taken under the loop's lock)."""

    setup: LoopSetup
    reference_rad: float
    rs_tone_hz: float


@dataclass(frozen=True, slots=True)
class Designed:
    """A redesign job's result: refused (``why``), or the controllers it made."""

    name: str
    value: float
    why: str = ""
    setup: LoopSetup | None = None
    rs_tone_hz: float = math.nan
    controllers: tuple[tuple[Mode, ScheduledRS], ...] = ()

    @property
    def ok(self) -> bool:
        return not self.why


def design(name: str, value: float, basis: Basis) -> Designed:
    """Check ``name = value`` on the model and, if it passes, make the RS modes it
    changes, already linearised at the reference's trim. Pure (a background job): new
    objects only, designed inline."""
    setup, ref, tone = basis.setup, basis.reference_rad, basis.rs_tone_hz
    try:
        if name == "RS_TONE_HZ":
            ny = 0.5 / setup.ts_s
            if not (math.isfinite(value) and 0 < value < ny):
                return Designed(name, value, f"{value:g} Hz >= Nyquist {ny:g} Hz")
            tone = value
        else:
            poles = dataclasses.replace(setup.poles, **{POLE_FIELDS[name]: value})  # type: ignore[arg-type]
            setup = dataclasses.replace(setup, poles=poles)
        verdict = check_rs(setup, ref, freq_hz=tone if name == "RS_TONE_HZ" else None)
        if not verdict.ok:
            return Designed(name, value, verdict.text)
        made = [(Mode.RS, make_rs(setup, freq_hz=tone, adaptive=False))]
        if name != "RS_TONE_HZ":
            made.append((Mode.ADAPTIVE_RS, make_rs(setup, freq_hz=None, adaptive=True)))
    except (DesignError, ValueError) as exc:
        return Designed(name, value, f"no valid design: {exc}")
    for _, ctrl in made:
        if abs(ref - ctrl.theta_rad) > ctrl.schedule_tol_rad:
            ctrl.schedule(ref)
    return Designed(name, value, "", setup, tone, tuple(made))


class Redesigns:
    """The redesign jobs of one supervisor (see the module's docstring)."""

    __slots__ = ("_inline", "_job", "_waiting", "asked")

    def __init__(self) -> None:
        self._job: Job | None = None
        self._inline: Designed | None = None  # made at once (no executor)
        self._waiting: dict[str, float] = {}  # asked while a job was under way
        #: (name, value) of the job under way, or None
        self.asked: tuple[str, float] | None = None

    def pending(self) -> dict[str, float]:
        """What has been asked and is not in force yet (name: value)."""
        out = dict(self._waiting)
        if self.asked is not None:
            out.setdefault(*self.asked)
        return out

    def request(
        self, name: str, value: float, basis: Basis, background: Background, clock: int
    ) -> str:
        """Ask for ``name = value`` at tick ``clock``; what became of the request
        (ValueError: the design worker could not take it)."""
        if self.asked == (name, value):
            self._waiting.pop(name, None)  # the latest value is the one under way
            return "under way"
        if self.asked is not None:
            self._waiting[name] = value
            return "waiting for the redesign under way"
        self._start(name, value, basis, background, clock)
        return "checking on the model"

    def _start(
        self, name: str, value: float, basis: Basis, background: Background, clock: int
    ) -> None:
        self.asked = (name, value)
        if background.inline:
            self._job, self._inline = None, design(name, value, basis)
            return
        try:
            job = background.start("redesign", clock, design, name, value, basis)
        except Exception as exc:  # a broken worker: refused, and nothing is under way
            self.asked = None
            raise ValueError(f"the design worker failed ({type(exc).__name__})") from exc
        self._job = job

    def take(self, background: Background, clock: int) -> Designed | None:
        """The result to install at tick ``clock``, if this is its tick."""
        if self.asked is None:
            return None
        if self._job is None:  # inline: made when asked, installed at the next tick
            done = self._inline
            self._inline = None
            if done is None:
                return None
        else:
            out = background.take(self._job, clock)
            if out is None:
                return None
            name, value = self.asked
            done = out.result if out.error is None else Designed(name, value, str(out.error))
        self._job, self.asked = None, None
        return done

    def next_request(self) -> tuple[str, float] | None:
        """The next waiting request (oldest parameter first), removed from the queue."""
        if self.asked is not None or not self._waiting:
            return None
        name = next(iter(self._waiting))
        return name, self._waiting.pop(name)

    def start_next(
        self, basis: Basis, background: Background, clock: int
    ) -> tuple[str, float, str] | None:
        """Start the next waiting request on ``basis`` (the design now in force); the
        request that could not be started, with why, or None."""
        got = self.next_request()
        if got is None:
            return None
        try:
            self._start(*got, basis, background, clock)
        except ValueError as exc:
            return got[0], got[1], str(exc)
        return None
