"""Typed changes to the RST law: decided in learn, staged, and applied at the next act,
after that sample's observation; a staged one survives a model switch."""

from __future__ import annotations

import math

from controller.adaptive import (
    SetBroadband,
    SetQ,
)
from controller.adaptive.changes import Staged
from controller.design import tone_w
from controller.tones import Tone
from hil.controllers import make_rs
from tests.helpers.control import THETA0, robust, robust_scheme


def test_the_command_waits_only_for_the_rst_law_and_decisions_land_a_sample_later() -> None:
    """``act`` computes the command from the controller as it stands; the tracker and the
    redesign run in ``learn`` (after the setpoint has gone out), and what they decide
    reaches the RST law at the next ``act``, after that sample's observation."""
    ts = 1.0
    sched = make_rs(robust(ts), freq_hz=None, adaptive=True, schedule_tol_rad=10.0)
    ctrl = sched.ctrl
    seen: list[float] = []
    update = ctrl.estimator.update

    def counting(w: float) -> None:
        seen.append(w)
        update(w)

    ctrl.estimator.update = counting  # type: ignore[method-assign]
    w_tone = tone_w(0.05, ts)
    decided_at = applied_at = None
    for k in range(1500):
        y = THETA0 + math.radians(1.0) * math.sin(w_tone * k)
        before = len(seen)
        sched.act(THETA0, y)
        assert len(seen) == before  # act: no estimation
        if decided_at is not None and applied_at is None and ctrl.rst.resonators is not None:
            applied_at = k
        had = ctrl.status.redesigns
        sched.learn()
        sched.learn()  # a second call has nothing left to learn
        assert len(seen) == before + 1 and seen[-1] == ctrl.rst.last_w
        if had == 0 and ctrl.status.redesigns == 1:
            decided_at = k
            assert ctrl.rst.resonators is None  # staged, not yet in the law
    assert decided_at is not None, "the tone was never installed"
    assert applied_at == decided_at + 1


def test_a_staged_fall_back_survives_a_model_switch() -> None:
    """A fall-back decided on the old model, then a re-linearisation before the next
    sample: the new model runs without the tone model, as decided."""
    from controller.tones import Tone

    setup = robust(0.1)
    a = make_rs(setup, freq_hz=None, adaptive=True).ctrl
    assert a.install_tones((Tone(tone_w(0.05, 0.1), math.radians(0.5), 100.0),))
    assert a.rst.resonators is not None
    a.changes.staging = True  # as inside learn()
    a.fall_back()
    a.changes.staging = False
    assert a.rst.resonators is not None  # staged
    new = setup.plant(math.radians(-10.0))
    a.set_plant(new, setup.p0(new))
    assert a.rst.resonators is None and a.status.fallback
    assert not a.changes.pending


def test_staged_changes_land_in_order_at_the_next_sample_only() -> None:
    a = robust_scheme()
    st = Staged(a.rst)
    st.staging = True
    st.do(SetQ((0.0, 0.1)))
    st.do(SetQ((0.0, 0.2)))
    st.do(SetBroadband(0.0, (), ()))
    assert a.rst.q[0] != (0.0, 0.2) and len(st.pending) == 3
    st.apply_all()
    assert a.rst.q[0] == (0.0, 0.2) and st.pending == ()
    st.staging = False
    st.do(SetQ((0.0,)))  # not staging: at once
    assert a.rst.q[0] == (0.0,)


def test_a_scheme_learning_stages_and_the_next_act_applies() -> None:
    a = robust_scheme()
    a.changes.staging = True
    a.install_tones((Tone(2 * math.pi * 0.05, math.radians(1.0), 0.0),))
    a.changes.staging = False
    assert a.rst.resonators is None and a.changes.pending  # decided, not in force
    a.act(THETA0, THETA0)
    assert a.rst.resonators is not None and not a.changes.pending
