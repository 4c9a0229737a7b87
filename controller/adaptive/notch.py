"""A tone set's internal model: the widest notch that keeps the margins, else a detuned
notch, else (one tone) the deepest partial notch; the weakest tone dropped while none
does (the robust scheme's designer).

:class:`NotchDesigner` decides; the checks that judge a design are the pure functions of
:mod:`.checks` and :mod:`.noise`; what it installs goes through the scheme's staged
changes. Nothing here runs on the real-time path: the scheme calls it from ``learn``.
"""

from __future__ import annotations

from typing import Any, ClassVar, Protocol

from controller.adaptive.central import CentralLoop
from controller.adaptive.changes import SetResonators, Staged
from controller.adaptive.checks import Verdict, robust_check
from controller.adaptive.detune import DetuneFound, DetuneMemory, rho_of
from controller.adaptive.guards import AdaptiveGuards, AdaptiveStatus
from controller.adaptive.noise import noise_check, tone_check
from controller.design import resonator_q
from controller.poly import DesignError
from controller.tones import Tone


class NotchHost(Protocol):
    """What the designer needs of its scheme (public names only)."""

    guards: AdaptiveGuards
    status: AdaptiveStatus
    changes: Staged
    detune: DetuneMemory

    @property
    def central(self) -> CentralLoop: ...
    @property
    def clock(self) -> int: ...
    @property
    def tones_installed(self) -> tuple[Tone, ...]: ...
    @property
    def detune_busy(self) -> bool: ...
    def put_tones(self, tones: tuple[Tone, ...]) -> None: ...
    def refuse(self, why: str) -> bool: ...
    def fall_back(self) -> None: ...
    def bar_noise(self) -> float: ...
    def search_detuned(self, ws: list[float], s0_at: list[complex]) -> DetuneFound | None: ...


class RecentPass:
    """The last notch that passed the grid check, and whether it had slack: the same
    width and tones within 2 % of its width of a design that passed with 1-2 % to spare
    still keep the margins (continuous in the tones; a tracked tone moves a little every
    estimation step, and the grid check is the redesign's largest cost)."""

    __slots__ = ("last", "slack")

    def __init__(self) -> None:
        self.last: tuple[tuple[float, ...], float] | None = None  #: (tones, width)
        self.slack = False  #: the last grid check had slack

    def forget(self) -> None:
        self.last = None

    def note(self, v: Verdict) -> None:
        """What a check's verdict says of the slack and of the remembered pass."""
        if v.forget:
            self.last = None
        if v.slack is not None:
            self.slack = v.slack

    def holds(self, ws: list[float], rate: float, ts_s: float) -> bool:
        last = self.last
        if last is None or last[1] != rate or len(last[0]) != len(ws) or not self.slack:
            return False
        tol = 0.02 * rate * ts_s
        return all(abs(a - b) <= tol for a, b in zip(last[0], ws, strict=True))


class NotchDesigner:
    """Designs and installs a tone set's model for its scheme (``host``)."""

    #: what a digest of its state leaves out: its scheme, a reference back to the owner
    #: whose state it is part of
    NOT_STATE: ClassVar[frozenset[str]] = frozenset({"host"})

    def __init__(self, host: NotchHost) -> None:
        self.host = host
        self.recent = RecentPass()  #: the grid check's remembered pass
        self.noise_barred = False  #: the last design was barred for its noise (said then)

    def install(self, tones: tuple[Tone, ...]) -> bool:
        """Install the internal model of ``tones`` with the widest notch whose loop keeps
        max |Syp| <= ``max_syp`` and the delay bound; drop the weakest tone while none
        does. False (with a reason) if no tone could be installed."""
        h = self.host
        g, c = h.guards, h.central
        ts = c.plant.ts_s
        self.noise_barred = False
        cand, why = self._candidates(tones)
        while cand:
            ws = sorted(t.w_rad for t in cand)
            s0_at = [c.tone_target(w) for w in ws]
            for rate in self._rates(len(cand)):
                rho = rho_of(rate, ts)
                try:
                    coef = resonator_q(c.b, c.plant.d, s0_at, ws, hr=c.hr, rho=rho)
                except DesignError as exc:
                    why = str(exc)
                    break
                if self.recent.holds(ws, rate, ts) or self._check(ws, rho, coef):
                    self.recent.last = (tuple(ws), rate)
                    if self.put_in(tuple(cand), tuple(ws), rate, rho, coef, depth=1.0):
                        return True
                    # the noise it lets in outweighs the tones: fewer tones, not another
                    # notch on the same (a detuned or partial one costs the same noise)
                    why = ""  # said (and counted) by the refusal
                    break
            else:
                why = f"no notch keeps |Syp| <= {g.max_syp:g} and {g.min_delay_samples:g} sample"
                if self._detuned(tuple(cand), s0_at) or (
                    len(cand) == 1 and self._partial(cand[0], s0_at)
                ):
                    return True
            cand = cand[:-1]
        if why and not self.noise_barred:
            h.refuse(why)
        h.fall_back()
        return False

    def _check(self, ws: list[float], rho: float, coef: tuple[float, ...]) -> bool:
        v = robust_check(self.host.central, self.host.guards, ws, rho, coef)
        self.recent.note(v)
        return v.ok

    def _candidates(self, tones: tuple[Tone, ...]) -> tuple[list[Tone], str]:
        """The tones a model may be tried for, the largest first, and why any was left
        out: inside the band, within the slider's speed (shared by every tone), each
        paying for the noise its own notch lets in (a small one would ride on a large one
        in the set's account), none closer to another than the notches' width."""
        h = self.host
        g, c = h.guards, h.central
        cand = [t for t in tones if g.w_min_rad <= t.w_rad <= g.w_max_rad]
        why = "" if len(cand) == len(tones) else "a tone outside the rejectable band"
        cand.sort(key=lambda t: -t.amplitude)
        if g.max_rate_per_s is not None:
            kept, need = [], 0.0
            for t in cand:
                rate = c.required_rate(t.w_rad, t.amplitude)
                if need + rate <= g.max_rate_per_s:
                    kept.append(t)
                    need += rate
                else:
                    why = (
                        f"actuator cannot follow: the tone needs {rate:.3g}/s, limit"
                        f" {g.max_rate_per_s:.3g}/s"
                    )
            cand = kept
        paying = [t for t in cand if self._tone_pays(t)]
        if len(paying) < len(cand):
            why = ""  # said by the refusal
        merged: list[Tone] = []
        for t in paying:
            if all(
                abs(t.w_rad - m.w_rad) > 2 * g.notch_rates_rad_s[0] * c.plant.ts_s for m in merged
            ):
                merged.append(t)
        return merged, why

    def _rates(self, n: int) -> list[float]:
        """The notch widths to try: the one now in use first (for the same number of
        tones): switching widths cross-fades the whole bank, and a tone near a width's
        limit would flip between two widths at every small move."""
        h = self.host
        rates = list(h.guards.notch_rates_rad_s)
        now = h.status.notch_rate_rad_s
        if now in rates and len(h.tones_installed) == n:
            rates.remove(now)
            rates.insert(0, now)
        return rates

    def _tone_pays(self, tone: Tone) -> bool:
        h = self.host
        g = h.guards
        s2 = h.bar_noise()
        if s2 <= 0.0:
            return True
        rho = rho_of(g.notch_rates_rad_s[0], h.central.plant.ts_s)
        return self._said(tone_check(h.central, g.noise_pay_factor, s2, tone, rho))

    def _said(self, v: Verdict) -> bool:
        """A noise verdict: a refusal is said, and bars the design."""
        if not v.ok:
            self.noise_barred = True
            self.host.refuse(v.why)
        return v.ok

    def put_in(
        self,
        tones: tuple[Tone, ...],
        ws: tuple[float, ...],
        rate: float,
        rho: float,
        coef: tuple[float, ...],
        *,
        depth: float,
        poles: tuple[float, ...] | None = None,
        fixed: tuple[float, ...] | None = None,
    ) -> bool:
        """Install the resonators for ``tones`` (the largest first; ``ws`` sorted) and
        say so in the status. ``poles``, ``fixed``: a detuned notch's resonator angles
        and numerator factor (default: on the tones, the plain fixed factor). False (and
        nothing installed) when the design would pass more sensor noise than it takes
        out of the tones."""
        h = self.host
        c = h.central
        fixed_f = fixed or c.qfixed
        s2 = h.bar_noise()
        verdict = noise_check(
            c, h.guards.noise_pay_factor, s2, tones, ws, rho, coef, poles or ws, fixed_f,
            depth=depth,
        )  # fmt: skip
        if not self._said(verdict):
            return False
        h.changes.do(SetResonators(poles or ws, rho, coef, fixed_f))
        st = h.status
        st.notch_detune_rad = (
            0.0 if poles is None else max((p - w for p, w in zip(poles, ws, strict=True)), key=abs)
        )
        st.tone_residual = abs(c.kappa(tones[0].w_rad))
        st.installed_w_rad = tones[0].w_rad
        st.installed_tones = ws
        st.notch_rate_rad_s = rate
        st.notch_depth = depth
        st.redesigns += 1
        st.fallback = False
        h.put_tones(tones)
        return True

    def _partial(self, tone: Tone, s0_at: list[complex]) -> bool:
        """A tone no full internal model can take within the margins (0.4 Hz at Ts = 1 s,
        0.1 Hz from Nyquist): the deepest *partial* notch that keeps them. With the
        resonators scaled by ``kappa``, ``Syp = g1 - kappa g2 Q`` is ``(1 - kappa)`` times
        the central loop's at the tone, and at every frequency an affine function of
        ``kappa``: |Syp| and the small-gain delay bound are convex in it, so the feasible
        depths are an interval from 0 (the central loop, which meets both) and bisection
        finds its end. The widest notch with the deepest feasible ``kappa`` is installed
        if it takes out at least ``min_partial_depth`` of the tone."""
        h = self.host
        g, c = h.guards, h.central
        if g.min_partial_depth >= 1.0:
            return False
        ws = [tone.w_rad]
        best: tuple[float, float, float, tuple[float, ...]] | None = None
        for rate in g.notch_rates_rad_s:
            rho = rho_of(rate, c.plant.ts_s)
            try:
                coef = resonator_q(c.b, c.plant.d, s0_at, ws, hr=c.hr, rho=rho)
            except DesignError:
                continue
            lo, hi = 0.0, 1.0
            for _ in range(8):
                mid = 0.5 * (lo + hi)
                if robust_check(c, g, ws, rho, tuple(mid * v for v in coef)).ok:
                    lo = mid
                else:
                    hi = mid
            if lo >= g.min_partial_depth and (best is None or lo > best[0] + 1e-9):
                best = (lo, rate, rho, tuple(lo * v for v in coef))
        self.recent.forget()
        self.recent.slack = False  # on the edge by construction: every move is checked again
        if best is None:
            return False
        kappa, rate, rho, ck = best
        return self.put_in((tone,), tuple(ws), rate, rho, ck, depth=kappa)

    def _detuned(self, tones: tuple[Tone, ...], s0_at: list[complex]) -> bool:
        """A tone set that no notch *on* its tones can take within the margins: the
        detuned notch (:mod:`.detune`), from the last solution moved with the tones when
        it still passes, else a new search (at most once per ``detune_every_s``; in the
        background on the vehicle, whose result is designed with at the tick it lands)."""
        h = self.host
        g, c = h.guards, h.central
        if g.detune_degree <= 0:
            return False
        ws = sorted(t.w_rad for t in tones)
        self.recent.forget()
        self.recent.slack = False  # every move is checked again
        mem = h.detune
        moved = mem.warm_design(c, g, ws, s0_at)
        if moved is not None:
            rate, rho, offs, f, got = moved
            return self._put_detuned(tones, ws, rate, rho, offs, f, got)
        if h.clock < mem.next_at or h.detune_busy:
            # searched lately, or a search under way: the partial notch meanwhile, and the
            # tones designed again once a search may run (they may not move till then)
            mem.retry = True
            return False
        mem.next_at = h.clock + round(g.detune_every_s / c.plant.ts_s)
        h.status.detune_searches += 1
        found = h.search_detuned(ws, s0_at)
        if found is None:  # none, or under way in the background
            if not h.detune_busy:
                mem.warm.pop(len(ws), None)
            return False
        rho = rho_of(found.rate, c.plant.ts_s)
        return self._put_detuned(tones, ws, found.rate, rho, found.offsets, found.f, found.design)

    def _put_detuned(
        self,
        tones: tuple[Tone, ...],
        ws: list[float],
        rate: float,
        rho: float,
        offs: tuple[float, ...],
        f: tuple[float, ...],
        got: Any,
    ) -> bool:
        phis, coef, fixed = got
        self.host.detune.warm[len(ws)] = (rate, offs, f)
        return self.put_in(tones, tuple(ws), rate, rho, coef, depth=1.0, poles=phis, fixed=fixed)
