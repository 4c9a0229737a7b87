"""Building the controllers from a set-up: the gain schedule's cache of models is bounded."""

from __future__ import annotations

import copy
import functools
import math

import pytest

from tests.helpers.control import setup_at


def test_the_gain_schedules_model_cache_is_bounded() -> None:
    """An operator can ask for any reference: the linearisations kept for reuse are
    bounded (32), the newest kept."""
    from hil.controllers import make_rs

    sched = make_rs(setup_at(1.0), freq_hz=None, adaptive=True)
    y = sched.setup.theta0_rad
    refs = [math.radians(-42.0 + 2.1 * k) for k in range(40)]  # each past the 2 deg step
    for r in refs:
        sched.act(r, y)
        sched.learn()
    assert len(sched._cache) == 32
    assert round(refs[-1], 9) in sched._cache and round(refs[0], 9) not in sched._cache


class _Rig:
    """The supervisor against the board simulator on simulated time, one tick a period
    (the health monitor on, as on the vehicle)."""

    def __init__(self, ts_s: float) -> None:
        from hil.controllers import LoopSetup
        from hil.onboard.supervisor import Supervisor
        from plant_sim.board import BoardConfig, BoardCore
        from plant_sim.glider import GliderParams

        params = GliderParams()
        self.ts_s = ts_s
        self.core = BoardCore(params, BoardConfig(period_s=ts_s, watchdog_s=2.5 * ts_s))
        self.sup = Supervisor(LoopSetup(params, ts_s, math.radians(-17.0)))
        self.t_s = 0.0

    def run(self, seconds: float) -> None:
        from protocols.codec import SliderSetpoint

        for _ in range(max(1, round(seconds / self.ts_s))):
            sample = self.core.sample()
            self.sup.on_status(self.core.status())
            res = self.sup.tick(self.t_s, sample)
            self.core.on_setpoint(SliderSetpoint(res.command_m, self.core.seq, int(res.mode)))
            self.core.advance(self.ts_s)
            self.t_s += self.ts_s

    def enter(self, mode: str) -> None:
        from hil.onboard.supervisor import Mode

        ok, why = self.sup.request_mode(int(Mode[mode]), self.t_s)
        assert ok, why

    def error_deg(self) -> float:
        return math.degrees(self.core.true_pitch() - self.sup.reference_rad)

    @property
    def mode(self) -> str:
        return self.sup.mode.name


@functools.cache
def _fresh(ts_s: float) -> _Rig:
    return _Rig(ts_s)  # the designs take seconds: made once a period, copied for each run


def _entered(ts_s: float, ref_deg: float, mode: str, *, origin: str) -> _Rig:
    """``mode`` asked 1 s after the reference was set to ``ref_deg`` in ``origin``
    (FAILSAFE: the pitch still swinging from the release; PID: on its way), then 300 s
    in it."""
    rig = copy.deepcopy(_fresh(ts_s))
    rig.run(0.5)
    if origin == "PID":
        rig.enter("PID")
    rig.sup.set_reference(math.radians(ref_deg))
    rig.run(1.0)
    rig.enter(mode)
    rig.run(300.0)
    return rig


@pytest.mark.parametrize("ts_s", [0.1, 0.2, 0.5, 1.0])
@pytest.mark.parametrize("mode", ["RS", "ADAPTIVE_RS"])
def test_an_rs_mode_entered_far_from_its_reference_settles_on_it(ts_s: float, mode: str) -> None:
    """RS or ADAPTIVE_RS entered from FAILSAFE or PID with the reference already at
    -45..45 deg and the pitch elsewhere keeps its mode and settles within 1 deg in 300 s.
    At Ts = 0.1 s the design at the reference's trim (+-30..45 deg: up to 30 times the
    feedback of -17..17 deg) took over at once from a restart made while the pitch was
    moving, and the slider's rate limit locked the loop into a cycle where the pitch was
    (30-60 deg off), or the health monitor handed the mode to PID."""
    for origin in ("FAILSAFE", "PID"):
        for ref_deg in (-45.0, -30.0, 0.0, 30.0, 45.0):
            rig = _entered(ts_s, ref_deg, mode, origin=origin)
            where = (origin, ref_deg)
            assert rig.mode == mode, (*where, rig.mode, list(rig.sup.events)[-2:])
            assert abs(rig.error_deg()) < 1.0, (*where, rig.error_deg())


@pytest.mark.parametrize(
    ("ts_s", "step_deg"),
    [
        (0.1, (-45.0, 45.0)),
        (0.1, (45.0, -45.0)),
        (0.1, (-17.0, 45.0)),
        (0.1, (0.0, -45.0)),
        (1.0, (-45.0, 45.0)),
        (1.0, (45.0, -45.0)),
        (1.0, (-17.0, 45.0)),
        (1.0, (0.0, -45.0)),
    ],
)
def test_a_reference_step_in_rs_settles_across_the_range(
    ts_s: float, step_deg: tuple[float, float]
) -> None:
    """RS entered at the first reference, settled, then the reference stepped across the
    operator's range: the mode kept and the pitch within 1 deg 200 s after the step (on
    main the steps from +-45 deg at Ts 0.1 s start from an entry that never settled). The
    step reaches RS as a ramp at PITCH_REF_RATE (2 deg/s); handed over whole, +45 -> -45
    and 0 -> -45 deg at Ts 0.1 s gave the -45 deg design the whole transient and ended in
    a cycle at the slider's rate limit ('RS unhealthy: at rate limit 50%; -> PID')."""
    rig = copy.deepcopy(_fresh(ts_s))
    rig.run(0.5)
    rig.sup.set_reference(math.radians(step_deg[0]))
    rig.enter("RS")
    rig.run(150.0)
    assert abs(rig.error_deg()) < 1.0, ("before the step", rig.error_deg())
    rig.sup.set_reference(math.radians(step_deg[1]))
    rig.run(200.0)
    assert rig.mode == "RS", (rig.mode, list(rig.sup.events)[-2:])
    assert abs(rig.error_deg()) < 1.0, rig.error_deg()


def test_the_schedule_holds_the_restart_trim_until_the_pitch_arrives() -> None:
    """After a restart the model stays at the trim of the pitch there until the pitch is
    within the schedule's tolerance of the reference, then follows the reference; without
    a restart it follows the reference at once (the paper's step, unchanged)."""
    from hil.controllers import make_rs

    sched = make_rs(setup_at(0.1), freq_hz=0.05, adaptive=False)
    u0 = sched.setup.x0()[2]
    ref, tol = math.radians(45.0), sched.schedule_tol_rad
    sched.reset(y0=math.radians(14.0), u0=u0)
    sched.act(ref, math.radians(14.0))
    assert sched.theta_rad == pytest.approx(math.radians(14.0))
    sched.act(ref, ref - 2 * tol)  # still on the way
    assert sched.theta_rad == pytest.approx(math.radians(14.0))
    sched.act(ref, ref - 0.5 * tol)  # arrived: handed over once
    assert sched.theta_rad == pytest.approx(ref)
    sched.act(math.radians(-17.0), ref)  # a step while running: the reference's at once
    assert sched.theta_rad == pytest.approx(math.radians(-17.0))
    # a restart beyond the reference range holds the range's end; a nan changes nothing
    sched.reset(y0=math.radians(60.0), u0=u0)
    sched.act(0.0, math.radians(60.0))
    assert sched.theta_rad == pytest.approx(math.radians(45.0))
    sched.reset(y0=math.nan, u0=u0)
    sched.act(0.0, math.radians(50.0))
    assert sched.theta_rad == pytest.approx(math.radians(45.0))
