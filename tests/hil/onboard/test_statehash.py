"""The tick record's state hash covers every piece of the supervisor that decides a
command: perturbing any one of them changes it, the same run hashes the same (in this
process and in another with another hash seed), and what decides nothing leaves it be."""

from __future__ import annotations

import math
import subprocess
import sys
from collections.abc import Callable
from concurrent.futures import Executor, Future
from typing import Any

import pytest

from controller.adaptive import Background
from hil.config import AdaptiveConfig, Config
from hil.onboard.build import loop_setup
from hil.onboard.statehash import StateDigest, state_hash
from hil.onboard.supervisor import Mode, Supervisor
from protocols.codec import PitchState

THETA = math.radians(-17.0)


def _sample(k: int) -> PitchState:
    return PitchState(THETA + 0.02 * math.sin(0.7 * k), 0.01 * math.cos(0.7 * k), k % 256, 1000 * k)


def _run(method: str = "robust", ticks: int = 30, mode: Mode = Mode.ADAPTIVE_RS) -> Supervisor:
    """A supervisor built from a configuration and ticked on a made-up pitch."""
    cfg = Config(adaptive=AdaptiveConfig(method=method))
    sup = Supervisor(loop_setup(cfg), cfg.supervisor)
    for k in range(ticks):
        if k == 3:
            assert sup.request_mode(int(mode), float(k - 1))[0]
        sup.tick(float(k), _sample(k))
    return sup


class _Never(Executor):
    """An executor whose jobs never finish: a background design left under way."""

    def submit(self, fn: Callable[..., Any], /, *args: Any, **kwargs: Any) -> Future[Any]:
        return Future()


def _adaptive(sup: Supervisor) -> Any:
    ctrl = sup.controller(Mode.ADAPTIVE_RS)
    assert ctrl is not None
    return ctrl


def _pid_integrator(sup: Supervisor) -> None:
    pid = sup.controller(Mode.PID)
    assert pid is not None
    pid.reset(y0=sup.last_pitch_rad, u0=sup.last_command_m + 1e-4)  # only the integral moves


def _paper_covariance(sup: Supervisor) -> None:
    est = _adaptive(sup).ctrl.estimator
    est.p = est.p * 1.5


def _tracker_estimates(sup: Supervisor) -> None:
    _adaptive(sup).ctrl.estimator.update(1e-3)


def _rs_memories(sup: Supervisor) -> None:
    rs = sup.controller(Mode.RS)
    assert rs is not None
    rs.ctrl.rst.commit(sup.last_command_m + 1e-5)


def _schedule_hold(sup: Supervisor) -> None:
    _adaptive(sup).hold_rad = math.radians(-10.0)


def _pending_redesign(sup: Supervisor) -> None:
    sup.use_background(sup.background, redesign=Background(_Never()))
    sup.request_redesign("RS_TONE_HZ", 0.03)


def _reference_step_allowance(sup: Supervisor) -> None:
    ref = sup.reference_rad
    sup.set_reference(ref + 0.1)
    sup.set_reference(ref)  # the reference as it was; the health monitor's allowance not


def _health_trips(sup: Supervisor) -> None:
    sup.health_trips += 1


def _sensor_check(sup: Supervisor) -> None:
    assert sup.sensor_check is not None
    sup.sensor_check.step(THETA, 0.0, sup.last_command_m, 10_000)


def _bus_memory(sup: Supervisor) -> None:
    sup.on_bus_state(30.0, "warning")
    sup.on_bus_state(30.0, "active")  # the state as it was; its unsaid changes counted


def _adaptive_status(sup: Supervisor) -> None:
    _adaptive(sup).ctrl.refuse("a refusal")


PIECES: dict[str, tuple[str, Callable[[Supervisor], None]]] = {
    "PID integrator": ("robust", _pid_integrator),
    "paper estimator covariance": ("paper", _paper_covariance),
    "tone tracker estimates": ("robust", _tracker_estimates),
    "RS law memories": ("robust", _rs_memories),
    "schedule hold": ("robust", _schedule_hold),
    "pending redesign job": ("robust", _pending_redesign),
    "reference step allowance": ("robust", _reference_step_allowance),
    "health trips": ("robust", _health_trips),
    "sensor check": ("robust", _sensor_check),
    "bus-state memory": ("robust", _bus_memory),
    "adaptive status counters": ("robust", _adaptive_status),
}


@pytest.mark.parametrize("piece", list(PIECES))
def test_perturbing_any_piece_of_the_state_changes_the_hash(piece: str) -> None:
    method, perturb = PIECES[piece]
    sup, twin = _run(method), _run(method)
    assert state_hash(sup) == state_hash(twin)
    perturb(twin)
    assert state_hash(sup) != state_hash(twin), piece


def test_two_identical_runs_hash_the_same_at_every_tick() -> None:
    cfg = Config()
    a = Supervisor(loop_setup(cfg), cfg.supervisor)
    b = Supervisor(loop_setup(cfg), cfg.supervisor)
    da, db = StateDigest(), StateDigest()
    seen = set()
    for k in range(40):
        if k == 3:
            a.request_mode(int(Mode.ADAPTIVE_RS), float(k - 1))
            b.request_mode(int(Mode.ADAPTIVE_RS), float(k - 1))
        a.tick(float(k), _sample(k))
        b.tick(float(k), _sample(k))
        ha = state_hash(a, da)
        assert ha == state_hash(b, db) == state_hash(a), k  # the memo changes nothing
        seen.add(ha)
    assert len(seen) == 40  # and the state moves every tick


def test_what_decides_nothing_leaves_the_hash_alone() -> None:
    sup = _run()
    before = state_hash(sup)
    sup.report(31.0, "info", "an operator's message")  # the events decide nothing
    sup.use_background(Background(_Never()), redesign=Background(_Never()))  # where jobs run
    assert state_hash(sup) == before


_CHILD = """
import math
from hil.config import Config
from hil.onboard.build import loop_setup
from hil.onboard.statehash import state_hash
from hil.onboard.supervisor import Mode, Supervisor
from protocols.codec import PitchState
cfg = Config()
sup = Supervisor(loop_setup(cfg), cfg.supervisor)
for k in range(20):
    if k == 3:
        sup.request_mode(int(Mode.ADAPTIVE_RS), float(k - 1))
    th = math.radians(-17.0) + 0.02 * math.sin(0.7 * k)
    sup.tick(float(k), PitchState(th, 0.01 * math.cos(0.7 * k), k % 256, 1000 * k))
print(state_hash(sup))
"""


@pytest.mark.wallclock
def test_the_hash_does_not_depend_on_the_process_or_its_hash_seed() -> None:
    got = {
        subprocess.run(
            [sys.executable, "-c", _CHILD],
            env={"PYTHONHASHSEED": seed, "PATH": "/usr/bin:/bin"},
            capture_output=True,
            text=True,
            timeout=120,
            check=True,
        ).stdout.strip()
        for seed in ("1", "2")
    }
    assert len(got) == 1 and len(next(iter(got))) == 16


def test_a_snapshots_caches_and_the_tables_size_leave_the_hash_alone() -> None:
    """A frozen snapshot's digest is remembered; its caches fill as it is asked, and a
    table that forgets it (a long run) makes it again: the hash must not see either (a
    soak hour's replay differed at tick 4000, where the table began to forget)."""
    sup = _run(ticks=0)  # its central loop not yet asked for anything
    small, big = StateDigest(memo_max=1), StateDigest()
    before = state_hash(sup, big)
    assert state_hash(sup, small) == before
    central = _adaptive(sup).ctrl.central
    assert central.check is not None  # a cached property, made now
    central.dense_grid()
    central.local(0.3, 0.05)
    assert central.intersample is not None
    central.intersample.kappa(0.3)  # its caches filled, and its inter-sample model's
    assert state_hash(sup, big) == before == state_hash(sup, small) == state_hash(sup)
