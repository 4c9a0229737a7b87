"""The robustness sweep: the scenario parser, the runs against independent computations,
the executors (joblib, Dask), the verdict, the shipped scenario files."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from hil.cli import main
from hil.config import ConfigError
from hil.controllers import LoopSetup, make_pid
from hil.study import metrics, sweep
from hil.study.paper import Job, run_job
from hil.study.scenarios import Wander
from hil.study.sim import simulate
from plant_sim.glider import GliderParams
from tests.helpers import ROOT
from tests.helpers.control import THETA0
from tests.helpers.sweeps import scenario_results


def _wt(**wander: Any) -> dict[str, Any]:
    """A 0.05 Hz tone with a wander (+-20 % over 600 s unless ``wander`` says otherwise)."""
    return {"hz": 0.05, "deg": 1.0, "wander": {"fraction": 0.2, "period_s": 600.0, **wander}}


def _one(**raw: Any) -> sweep.ScenarioSpec:
    (spec,) = sweep.parse({"scenario": [{"name": "s", **raw}]})
    return spec


# --- the parser -------------------------------------------------------------------------


def test_every_key_is_parsed() -> None:
    spec = _one(
        ts_s=0.1,
        duration_s=1000.0,
        seed=4,
        tones=[{"hz": 0.07, "deg": 1.0}, {"hz": 0.2, "deg": 0.3, "t0_s": 100.0, "t1_s": 300.0}],
        chirp={"from_hz": 0.02, "to_hz": 0.08, "deg": 1.0},
        sea={"peak_period_s": 8.0, "hs_deg": 2.0, "seed": 3},
        noise_deg=0.05,
        quantise=True,
        delay_s=0.1,
        perturb={"j2_kg_m2": 0.8, "k_q_kg_s": 1.2},
        controllers=["pid", "adaptive"],
    )
    assert spec.ts_s == 0.1 and spec.duration_s == 1000.0 and spec.seed == 4
    assert spec.tones[1].t0_s == 100.0 and spec.tones[1].t1_s == 300.0
    assert math.isinf(spec.tones[0].t1_s)
    assert spec.chirp == sweep.Chirp(0.02, 0.08, 1.0)
    assert spec.sea == sweep.Sea(8.0, 2.0, 3)
    assert spec.noise_deg == 0.05 and spec.quantise and spec.delay_s == 0.1
    assert dict(spec.perturb) == {"j2_kg_m2": 0.8, "k_q_kg_s": 1.2}
    assert spec.runs() == ("pid", "adaptive")
    true = sweep.true_params(spec)
    assert true.j2_kg_m2 == pytest.approx(0.8 * GliderParams().j2_kg_m2)
    assert true.k_q_kg_s == pytest.approx(1.2 * GliderParams().k_q_kg_s)


def test_defaults_apply_rs_only_with_one_tone_impid_with_known_tones() -> None:
    specs = sweep.parse(
        {
            "defaults": {"ts_s": 0.5, "noise_deg": 0.02},
            "scenario": [
                {"name": "one", "tones": [{"hz": 0.05, "deg": 1.0}]},
                {"name": "two", "tones": [{"hz": 0.05, "deg": 1}, {"hz": 0.1, "deg": 1}]},
                {"name": "none", "ts_s": 1.0},
            ],
        }
    )
    assert [s.ts_s for s in specs] == [0.5, 0.5, 1.0]
    assert all(s.noise_deg == 0.02 for s in specs)
    assert specs[0].runs() == ("pid", "adaptive", "rs", "impid")
    assert specs[1].runs() == ("pid", "adaptive", "impid")  # a resonant term per tone
    assert specs[2].runs() == ("pid", "adaptive")  # no tone: nothing to tell the IMPID
    with pytest.raises(ConfigError, match="impid"):
        sweep.parse({"scenario": [{"name": "x", "controllers": ["pid", "impid"]}]})


def test_wanders_named_hulls_and_groups_are_parsed_and_reported() -> None:
    """A tone's wander, a hull named in [hulls] and a [[scenario]]'s group reach the spec,
    its JSON and the grid's scenario names (a wandering tone is not named as a steady one)."""
    specs = sweep.parse(
        {
            "hulls": {"A": {"j2_kg_m2": 1.3, "k_q_kg_s": 0.75}},
            "scenario": [{"name": "s", "group": "wrong", "hull": "A", "tones": [_wt()]}],
            "grid": {
                "name": "g",
                "hull": ["A"],
                "tones": [
                    [{"hz": 0.05, "deg": 1.0}],
                    [_wt()],
                    [_wt(shape="random", seed=4)],
                ],
            },
        }
    )
    s = specs[0]
    assert s.group == "wrong" and s.hull == "A"
    assert dict(s.perturb) == {"j2_kg_m2": 1.3, "k_q_kg_s": 0.75}
    assert s.tones[0].wander == Wander(0.2, 600.0)
    got = s.to_json()
    assert got["hull"] == "A" and got["perturb"] == {"j2_kg_m2": 1.3, "k_q_kg_s": 0.75}
    assert got["tones"][0]["wander"] == {"fraction": 0.2, "period_s": 600.0, "shape": "sine"}
    assert specs[3].to_json()["tones"][0]["wander"]["seed"] == 4
    assert [x.name for x in specs[1:]] == [
        "g: hull=A tones=0.05Hz/1.0deg",
        "g: hull=A tones=0.05Hz/1.0deg~0.2/600.0s",
        "g: hull=A tones=0.05Hz/1.0deg~random:0.2/600.0s",
    ]
    assert sweep.true_params(specs[1]).j2_kg_m2 == pytest.approx(1.3 * GliderParams().j2_kg_m2)


def test_grid_crosses_its_lists_into_named_scenarios() -> None:
    specs = sweep.parse({"grid": {"name": "g", "ts_s": [0.1, 0.5, 1.0], "noise_deg": [0.0, 0.05]}})
    assert len(specs) == 6
    assert specs[0].name == "g: ts_s=0.1 noise_deg=0.0" and specs[0].group == "g"
    assert {(s.ts_s, s.noise_deg) for s in specs} == {
        (t, n) for t in (0.1, 0.5, 1.0) for n in (0.0, 0.05)
    }


def test_monte_carlo_draws_seeded_perturbations_of_every_parameter() -> None:
    doc = {"monte_carlo": {"n": 5, "perturb_pct": 20, "seed": 9}}
    a, b = sweep.parse(doc), sweep.parse(doc)
    assert [s.perturb for s in a] == [s.perturb for s in b]  # seeded
    assert len({s.perturb for s in a}) == 5
    for s in a:
        factors = dict(s.perturb)
        assert set(factors) == set(sweep.PERTURBABLE)
        assert all(0.8 <= f <= 1.2 for f in factors.values())


@pytest.mark.parametrize(
    ("raw", "needle"),
    [
        ({"bogus": 1}, "bogus is not a known key"),
        ({"ts_s": 0}, "ts_s must be > 0"),
        ({"ts_s": "fast"}, "ts_s must be a finite number"),
        ({"ts_s": True}, "ts_s must be a finite number"),
        ({"duration_s": float("inf")}, "duration_s must be a finite number"),
        ({"duration_s": 10.0}, "shorter than 20 periods"),
        ({"seed": -1}, "seed must be a whole number"),
        ({"tones": {"hz": 1}}, "tones must be a list"),
        ({"tones": [{"hz": 0.05}]}, "tones[0] needs deg"),
        ({"tones": [{"hz": 0.05, "deg": 1, "phase": 2}]}, "tones[0].phase is not a known key"),
        ({"tones": [{"hz": 0.6, "deg": 1}]}, "Nyquist frequency 0.5 Hz"),
        ({"tones": [{"hz": 0.05, "deg": 1, "t0_s": 5, "t1_s": 5}]}, "t1_s must be after t0_s"),
        ({"tones": [{"hz": 0.01 * i, "deg": 1} for i in range(1, 5)]}, "at most three"),
        ({"chirp": {"from_hz": 0.02, "to_hz": 0.8, "deg": 1}}, "chirp reaches the Nyquist"),
        ({"chirp": {"from_hz": 0.02, "deg": 1}}, "chirp needs to_hz"),
        ({"sea": {"peak_period_s": -8}}, "sea.peak_period_s must be > 0"),
        ({"sea": {"swell": 1}}, "sea.swell is not a known key"),
        ({"noise_deg": -0.1}, "noise_deg must be >= 0"),
        ({"noise_deg": float("nan")}, "noise_deg must be a finite number"),
        ({"quantise": "yes"}, "quantise must be true or false"),
        ({"delay_s": -1}, "delay_s must be >= 0"),
        ({"perturb": {"hull_colour": 1.1}}, "perturb.hull_colour is not a known key"),
        ({"perturb": {"j2_kg_m2": 0}}, "perturb.j2_kg_m2 must be > 0"),
        ({"controllers": ["lqr"]}, "controllers must be a list drawn from"),
        ({"controllers": ["pid", "pid"]}, "twice"),
        ({"controllers": ["rs"]}, "rs (the RS told the true tone) needs exactly one tone"),
        ({"tones": [_wt(fraction=1.2)]}, "tones[0].wander.fraction must be < 1"),
        ({"tones": [_wt(fraction=-0.1)]}, "tones[0].wander.fraction must be > 0"),
        ({"tones": [_wt(fraction=math.nan)]}, "tones[0].wander.fraction must be a finite number"),
        ({"tones": [_wt(fraction="20 %")]}, "tones[0].wander.fraction must be a finite number"),
        ({"tones": [{"hz": 0.05, "deg": 1, "wander": {"fraction": 0.2}}]}, "wander needs period_s"),
        ({"tones": [_wt(period_s=math.inf)]}, "tones[0].wander.period_s must be a finite number"),
        ({"tones": [_wt(period_s=1.5)]}, "wander.period_s must be at least two periods"),
        ({"tones": [_wt(shape="square")]}, 'tones[0].wander.shape must be "sine" or "random"'),
        ({"tones": [_wt(seed=3)]}, 'tones[0].wander.seed is for shape = "random" only'),
        ({"tones": [_wt(shape="random", seed=-3)]}, "tones[0].wander.seed must be a whole"),
        ({"tones": [_wt(centre=0.1)]}, "tones[0].wander.centre is not a known key"),
        ({"tones": [{**_wt(), "hz": 0.45}]}, "tones[0].wander reaches 0.54 Hz, at or above the"),
        ({"tones": [{"hz": 0.05, "deg": 1, "wander": 0.2}]}, "tones[0].wander must be a table"),
        ({"hull": "Z"}, "hull must name an entry of [hulls] (none: the file has no [hulls])"),
    ],
)
def test_bad_scenarios_are_refused_naming_the_scenario_and_key(
    raw: dict[str, Any], needle: str
) -> None:
    with pytest.raises(ConfigError) as err:
        _one(**raw)
    assert "scenario 's'" in str(err.value)
    assert needle in str(err.value)


@pytest.mark.parametrize(
    ("doc", "needle"),
    [
        ({}, "no scenario"),
        ({"scenarios": []}, "[scenarios] is not a known section"),
        ({"scenario": [{"ts_s": 1.0}]}, "needs a name"),
        ({"scenario": [{"name": "a"}, {"name": "a"}]}, "named twice"),
        ({"defaults": {"name": "x"}}, "cannot set a name"),
        ({"defaults": {"colour": 1}}, "colour is not a known key"),
        ({"grid": {"ts_s": 1.0}}, "ts_s must be a non-empty list"),
        ({"grid": {"speed": [1]}}, "speed is not a known key"),
        ({"grid": {"name": "g", "ts_s": [0, 1]}}, "ts_s must be > 0"),
        ({"monte_carlo": {"n": 0}}, "n must be a whole number"),
        ({"monte_carlo": {"n": 3, "perturb_pct": 120}}, "perturb_pct must lie in"),
        ({"monte_carlo": {"n": 3, "perturb": {}}}, "perturb is drawn"),
        ({"hulls": {"A": {"colour": 1.1}}}, "[hulls] 'A': perturb.colour is not a known key"),
        ({"hulls": {"A": {"j2_kg_m2": -1}}}, "[hulls] 'A': perturb.j2_kg_m2 must be > 0"),
        ({"hulls": {"A": 1.3}}, "[hulls] 'A': perturb must be a table"),
        ({"hulls": [1]}, "[hulls] must be a table"),
        (
            {"hulls": {"A": {"r_m": 1.1}}, "scenario": [{"name": "s", "hull": "B"}]},
            "scenario 's': hull must name an entry of [hulls] ('A'), not 'B'",
        ),
        (
            {"hulls": {"A": {"r_m": 1.1}}, "scenario": [{"name": "s", "hull": "A", "perturb": {}}]},
            "hull and perturb are exclusive",
        ),
        ({"scenario": [{"name": "s", "group": ""}]}, "group must be a non-empty string"),
        ({"scenario": [{"name": "s", "group": 3}]}, "group must be a non-empty string"),
    ],
)
def test_bad_files_are_refused(doc: dict[str, Any], needle: str) -> None:
    with pytest.raises(ConfigError, match=None) as err:
        sweep.parse(doc)
    assert needle in str(err.value)


# --- the runs, against independent computations ---------------------------------------------


def test_a_tone_scenario_reproduces_the_paper_case_1_numbers_exactly() -> None:
    spec = _one(tones=[{"hz": 0.05, "deg": 1.0}], method="paper")
    for kind in ("pid", "rs"):
        ours = sweep.run_one(spec, kind)
        paper = run_job(Job("1", kind, 1.0, 0.05, "k"))
        assert ours["es_deg"] == paper["es_deg"], kind
        assert ours["settling_s"] == paper["settling_s"], kind


def test_no_disturbance_and_no_noise_gives_the_step_response_alone() -> None:
    spec = _one(ts_s=1.0, duration_s=600.0, controllers=["pid"])
    ours = sweep.run_one(spec, "pid")
    setup = LoopSetup(GliderParams(), 1.0, THETA0)
    res = simulate(
        setup.params,
        make_pid(setup),
        ts_s=1.0,
        t_end_s=600.0,
        reference=lambda t: np.where(t <= 300.0, math.radians(-17), math.radians(17)),
        disturbance=np.zeros_like,
        x0=setup.x0(),
    )
    err = res.pitch_fine - res.ref_fine
    es = max(
        metrics.steady_error_deg(res.t_fine, err, t0_s=0.0, t1_s=300.0),
        metrics.steady_error_deg(res.t_fine, err, t0_s=300.0, t1_s=600.0 + 1e-9),
    )
    assert ours["es_deg"] == es
    assert ours["transient_events"] == 0 and ours["transient_s"] is None
    assert ours["stable"] and ours["settling_s"] is not None


def test_stability_marks_divergence_and_limit_cycles() -> None:
    spec = _one(tones=[{"hz": 0.05, "deg": 1.0}], controllers=["pid"])
    ok = sweep.run_one(spec, "pid")
    assert ok["stable"] and ok["unstable_because"] == ""
    # a hull far from the model, and a long unmodelled delay: the PID loop cannot hold it
    wild = _one(delay_s=30.0, perturb={"k_q_kg_s": 0.2}, controllers=["pid"])
    bad = sweep.run_one(wild, "pid")
    assert not bad["stable"] and bad["unstable_because"]


# --- executors ------------------------------------------------------------------------------


def _small_file(tmp_path: Path) -> Path:
    f = tmp_path / "small.toml"
    f.write_text(
        "[defaults]\nduration_s = 300.0\n"
        '[[scenario]]\nname = "tone"\ntones = [{ hz = 0.05, deg = 1.0 }]\n'
        '[[scenario]]\nname = "noisy"\nnoise_deg = 0.05\nquantise = true\nseed = 3\n'
        '[[scenario]]\nname = "sea"\nsea = { peak_period_s = 12.0, hs_deg = 1.0 }\n'
        "delay_s = 0.5\n"
    )
    return f


def test_local_jobs_and_a_dask_cluster_give_identical_results(tmp_path: Path) -> None:
    distributed = pytest.importorskip("distributed")
    f = _small_file(tmp_path)
    one, two, dask = tmp_path / "1.json", tmp_path / "2.json", tmp_path / "dask.json"
    assert main(["sweep", str(f), "--jobs", "1", "--json", str(one)]) == 0
    assert main(["sweep", str(f), "--jobs", "2", "--json", str(two)]) == 0
    with distributed.LocalCluster(
        n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
        dashboard_address=None,
    ) as cluster:  # fmt: skip
        assert main(["sweep", str(f), "--scheduler", cluster.scheduler_address,
                     "--json", str(dask)]) == 0  # fmt: skip
    assert scenario_results(one) == scenario_results(two) == scenario_results(dask)
    assert json.loads(dask.read_text())["summary"]["scheduler"].startswith("tcp://127.0.0.1")


def test_a_scenario_that_raises_is_reported_and_the_others_finish(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    specs = sweep.parse(
        {
            "defaults": {"duration_s": 200.0, "controllers": ["pid"]},
            "scenario": [{"name": "fine"}, {"name": "boom"}, {"name": "after"}],
        }
    )
    real = sweep._controller

    def exploding(kind: str, spec: sweep.ScenarioSpec, setup: LoopSetup) -> Any:
        if spec.name == "boom":
            raise RuntimeError("the hull fell off")
        return real(kind, spec, setup)

    monkeypatch.setattr(sweep, "_controller", exploding)
    done = sweep.execute(specs, jobs=1)
    assert [d["name"] for d in done] == ["fine", "boom", "after"]
    assert done[1]["results"]["pid"] == {"failed": "RuntimeError: the hull fell off"}
    assert "es_deg" in done[0]["results"]["pid"] and "es_deg" in done[2]["results"]["pid"]
    summary = sweep.summarise(done)
    assert summary["failed_runs"] == 1 and summary["pid"]["stable"] == 2


def test_a_sensor_trip_counts_as_false_only_on_a_run_that_stayed_stable() -> None:
    """PID diverging on a hull where PID itself is unstable trips the check truly: that
    trip is reported apart (``sensor_trips_unstable``), not as a false trip of the check
    (``sensor_trips``, which ``--strict`` fails on). On main both counted as false."""
    trip = {"t_s": 12.3, "check": "rate", "text": "pitch vs rate 3.00 deg"}

    def run(stable: bool, trips: int) -> dict[str, Any]:
        why = "" if stable else "diverged"
        return {"stable": stable, "unstable_because": why, "es_deg": 1.0,
                "sensor_trips": trips, "sensor_first_trip": trip if trips else None}  # fmt: skip

    done = [
        {"name": "soft hull", "group": "hull", "results": {"pid": run(False, 2),
                                                           "adaptive": run(True, 0)}},
        {"name": "noisy", "group": "noise", "results": {"pid": run(True, 1),
                                                        "adaptive": run(True, 0)}},
        {"name": "clean", "group": "noise", "results": {"pid": run(True, 0)}},
    ]  # fmt: skip
    summary = sweep.summarise(done)
    assert summary["sensor_trips"] == 1
    assert summary["sensor_tripped"] == [{"name": "noisy", "controller": "pid", **trip}]
    assert summary["sensor_trips_unstable"] == 1
    assert summary["sensor_tripped_unstable"] == [
        {"name": "soft hull", "controller": "pid", **trip}
    ]


def test_the_verdict_marks_worse_but_not_rounding() -> None:
    ok = {"stable": True, "unstable_because": ""}
    assert sweep.verdict({"pid": {**ok, "es_deg": 0.5}, "adaptive": {**ok, "es_deg": 0.6}})
    assert not sweep.verdict({"pid": {**ok, "es_deg": 1.9e-14}, "adaptive": {**ok, "es_deg": 7e-7}})
    bad = {"stable": False, "unstable_because": "diverged", "es_deg": 0.0}
    assert "unstable" in sweep.verdict({"pid": {**ok, "es_deg": 1.0}, "adaptive": bad})


@pytest.mark.parametrize("name", ["robustness.toml", "noise-seeds.toml"])
def test_the_shipped_scenario_files_parse(name: str) -> None:
    """The files docs/robustness.md measures with: every scenario valid, names unique, and
    what the issue's targets name is in them (every rate with noise and CAN resolution, the
    hull at every rate, 0.3 Hz at every rate, two and three tones at every rate)."""
    from hil.study.sweep import load

    specs = load(ROOT / "configs" / "sweeps" / name)
    assert specs and len({s.name for s in specs}) == len(specs)
    if name == "robustness.toml":
        rates = {0.1, 0.2, 0.5, 1.0}
        noisy = {s.ts_s for s in specs if s.noise_deg == 0.05 and s.quantise and not s.tones}
        assert noisy == rates
        assert {s.ts_s for s in specs if s.group == "hull"} == rates
        edge = {s.ts_s for s in specs if len(s.tones) == 1 and s.tones[0].freq_hz == 0.3}
        assert rates <= edge
        for n in (2, 3):  # two and three tones at once, at every rate
            assert {s.ts_s for s in specs if len({t.freq_hz for t in s.tones}) == n} >= rates
        _check_wrong_model_group([s for s in specs if s.group == "wrong model"])
    else:
        assert len({s.seed for s in specs}) == 12


def _check_wrong_model_group(specs: list[sweep.ScenarioSpec]) -> None:
    """Issue 21's group: 40-60 scenarios at Ts 0.2, 0.5 and 1 s covering what it names."""
    assert 40 <= len(specs) <= 60
    rates = {0.2, 0.5, 1.0}
    assert {s.ts_s for s in specs} == rates
    hulls = [s for s in specs if s.perturb]
    assert {s.ts_s for s in hulls} == rates
    for s in hulls:
        assert all(0.25 - 1e-9 <= abs(f - 1.0) <= 0.35 + 1e-9 for _, f in s.perturb)
        assert {f > 1 for _, f in s.perturb} == {True, False}  # mixed directions
    assert sum(len(s.perturb) == len(sweep.PERTURBABLE) for s in hulls) >= len(hulls) // 2
    assert {len(s.tones) for s in hulls} >= {0, 1, 2, 3}
    assert {s.sea.peak_period_s for s in hulls if s.sea} >= {8.0, 20.0}
    delayed = [s for s in specs if s.delay_s]
    assert all(
        1.0 <= s.delay_s / s.ts_s + 1e-9 and s.delay_s / s.ts_s <= 2.5 + 1e-9 for s in delayed
    )
    assert {len(s.tones) for s in delayed} >= {1, 2, 3} and any(s.sea for s in delayed)
    assert any(t.freq_hz > 0.45 for s in specs for t in s.tones)  # above the tracker's band
    assert any(t.freq_hz == 0.3 and t.amp_deg == 8.0 for s in specs for t in s.tones)
    wander = [t.wander for s in specs for t in s.tones if t.wander]
    assert {w.shape for w in wander} == {"sine", "random"}
    assert all(w.fraction == 0.2 and w.period_s == 600.0 for w in wander)
    chirps = [s.chirp for s in specs if s.chirp]
    assert {c.to_hz / c.from_hz for c in chirps} == {2.0, 0.5}


def test_the_counts_the_docs_give_are_the_parsers() -> None:
    """docs/robustness.md's scenarios and scenario-runs, and README's count of what CI's
    sweep runs (the file less the hull and Monte Carlo groups), are what the parser makes
    of configs/sweeps/robustness.toml (they once said 290 where it held 302)."""
    from hil.commands.sweep import select_groups

    specs = sweep.load(ROOT / "configs" / "sweeps" / "robustness.toml")
    runs = sum(len(s.runs()) for s in specs)
    ci = select_groups(specs, only=None, skip=["hull", "monte carlo"])

    def text(name: str) -> str:
        return " ".join((ROOT / name).read_text().split())

    assert f"({len(specs)} scenarios, {runs} scenario-runs)" in text("docs/robustness.md")
    assert f'"monte carlo"`: {len(ci)} of {len(specs)} scenarios' in text("README.md")


# --- the design caches ------------------------------------------------------------------------


def test_the_design_caches_leave_every_row_of_a_sample_of_the_sweep_unchanged(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A sample of the robustness file (every controller, three rates, a delay; shortened
    to 400 s) run with every design cache off (the oracle), then on twice
    (filling, then answering from memory and from the shared folder): the same rows, to
    the bit, and the caches were used."""
    from controller import memo
    from hil import tunecache

    specs = sweep.load(ROOT / "configs/sweeps/robustness.toml")
    by_name = {s.name: s for s in specs}
    names = [
        "rate x tone: ts_s=1.0 tones=0.05Hz/1.0deg",
        "rate x tone: ts_s=0.5 tones=0.3Hz/1.0deg",
        "delay: ts_s=0.2 delay_s=0.2 tones=0.05Hz/1.0deg",
    ]
    assert all(n in by_name for n in names), sorted(by_name)[:20]
    sample = [dataclasses.replace(by_name[n], duration_s=400.0) for n in names]

    def rows() -> str:
        return json.dumps([sweep.run_scenario(s) for s in sample], sort_keys=True)

    monkeypatch.setenv(tunecache.FOLDER_ENV, str(tmp_path / "tunings"))
    memo.clear_all()
    tunecache.forget()
    monkeypatch.setenv(memo.SWITCH, "off")
    oracle = rows()
    assert not (tmp_path / "tunings").exists()
    monkeypatch.delenv(memo.SWITCH)
    assert rows() == oracle
    hits = memo.MEMOS["controller.pid.tune_pid"].hits
    assert hits > 0 and len(list((tmp_path / "tunings").iterdir())) >= 5
    tunecache.forget()  # as a new worker: the tunings from the folder
    assert rows() == oracle
