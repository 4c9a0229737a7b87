"""hil sweep: a bad file refused in one line; --group and --skip-group."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from hil.cli import main
from tests.helpers.sweeps import scenario_results


def test_the_command_refuses_a_bad_file_in_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    f = tmp_path / "bad.toml"
    f.write_text('[[scenario]]\nname = "fast one"\nts_s = -1\n')
    assert main(["sweep", str(f)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "scenario 'fast one': ts_s must be > 0" in err[0]
    assert main(["sweep", str(tmp_path / "missing.toml")]) == 2


def test_groups_can_be_run_or_left_out_and_a_wrong_name_is_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """--group runs only a group's scenarios, --skip-group leaves one out (CI leaves the
    hull and Monte Carlo groups out); a name that is no group of the file is refused in
    one line that lists the groups there are, and nothing runs."""
    f = tmp_path / "g.toml"
    f.write_text(
        "[defaults]\nduration_s = 60.0\n"
        '[[grid]]\nname = "a"\nts_s = [1.0]\ntones = [[{ hz = 0.05, deg = 1.0 }]]\n'
        '[[grid]]\nname = "b"\nts_s = [1.0]\nnoise_deg = [0.02, 0.05]\n'
    )
    out = tmp_path / "o.json"
    assert main(["sweep", str(f), "--jobs", "1", "--skip-group", "b", "--json", str(out)]) == 0
    assert {s["group"] for s in scenario_results(out)} == {"a"}
    assert main(["sweep", str(f), "--jobs", "1", "--group", "b", "--json", str(out)]) == 0
    got = scenario_results(out)
    assert {s["group"] for s in got} == {"b"} and len(got) == 2
    capsys.readouterr()
    assert main(["sweep", str(f), "--group", "c", "--json", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--group 'c'" in err[0] and "'a', 'b'" in err[0]
    assert main(["sweep", str(f), "--group", "a", "--skip-group", "a"]) == 2


def test_a_missed_target_exits_0_unless_strict_and_a_failed_run_exits_1(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    """Too short for the tracker to acquire its tone, the adaptive controller misses
    "Es <= 1.05 x PID" (as measured on this seed): the JSON says so per scenario and in
    the summary, the table lists it with its numbers, and only --strict makes it exit 1.
    A run that raises exits 1 with or without --strict."""
    from hil.study import sweep

    f = tmp_path / "t.toml"
    f.write_text(
        '[[scenario]]\nname = "short"\nduration_s = 300.0\ncontrollers = ["pid", "adaptive"]\n'
        "tones = [{ hz = 0.05, deg = 1.0 }]\n"
    )
    out = tmp_path / "o.json"
    # a bar no controller meets, so the plumbing is tested whatever the adaptive one does
    # on a short run (it used to lean on the adaptive RS losing to PID in 300 s)
    from hil.study import targets

    monkeypatch.setattr(targets, "ES_RATIO_MAX", 1e-6)
    monkeypatch.setattr(targets, "ES_EQUAL_DEG", -1e9)  # no "as good as PID" either
    assert main(["sweep", str(f), "--jobs", "1", "--json", str(out)]) == 0
    doc = json.loads(out.read_text())
    (sc,) = doc["scenarios"]
    assert sc["targets"]["missed"] == ["es_vs_pid"] and sc["targets"]["ratio"] > 1e-6
    assert doc["summary"]["targets"]["missed"] == 1
    assert [m["name"] for m in doc["summary"]["target_misses"]] == ["short"]
    text = capsys.readouterr().out
    assert "scenarios that miss a target: 1" in text and "0 of 1 scenarios meet all" in text
    assert main(["sweep", str(f), "--jobs", "1", "--strict"]) == 1

    def boom(kind: str, spec: sweep.ScenarioSpec, setup: object) -> object:
        raise RuntimeError("the hull fell off")

    monkeypatch.setattr(sweep, "_controller", boom)
    assert main(["sweep", str(f), "--jobs", "1", "--json", str(out)]) == 1
    assert doc["summary"]["failed_runs"] == 0
    assert json.loads(out.read_text())["summary"]["failed_runs"] == 2


def test_strict_fails_on_a_sensor_trip_of_a_stable_run_not_of_one_that_diverged(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    """The same trip of the check on PID's run: with the sweep's own verdict "unstable"
    it is the loop's true fault, reported apart and --strict passes; with "stable" it is a
    false trip and --strict exits 1. On main both exited 1."""
    from hil.study import sweep

    f = tmp_path / "t.toml"
    f.write_text('[[scenario]]\nname = "s"\nduration_s = 60.0\ncontrollers = ["pid"]\n')
    trip = {"t_s": 30.0, "check": "rate", "text": "pitch vs rate 3.00 deg"}
    monkeypatch.setattr(
        sweep,
        "sensor_trips",
        lambda res, setup: {"sensor_trips": 1, "sensor_first_trip": trip, "sensor_peaks": {}},
    )
    out = tmp_path / "o.json"
    monkeypatch.setattr(sweep, "stability", lambda res, params, ts_s: (False, "diverged"))
    assert main(["sweep", str(f), "--jobs", "1", "--strict", "--json", str(out)]) == 0
    summary = json.loads(out.read_text())["summary"]
    assert summary["sensor_trips"] == 0 and summary["sensor_trips_unstable"] == 1
    text = capsys.readouterr().out
    assert "tripped on a run that diverged: s (pid)" in text
    monkeypatch.setattr(sweep, "stability", lambda res, params, ts_s: (True, ""))
    assert main(["sweep", str(f), "--jobs", "1", "--strict", "--json", str(out)]) == 1
    summary = json.loads(out.read_text())["summary"]
    assert summary["sensor_trips"] == 1 and summary["sensor_trips_unstable"] == 0
    assert "--strict: the sensor check tripped in 1 stable run(s)" in capsys.readouterr().out


def test_heldout_replaces_the_file_and_one_of_them_is_needed(
    capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    f = tmp_path / "t.toml"
    f.write_text('[[scenario]]\nname = "s"\nduration_s = 60.0\n')
    assert main(["sweep"]) == 2
    assert "SCENARIOS.toml or --heldout SEED N" in capsys.readouterr().err
    assert main(["sweep", str(f), "--heldout", "1", "3"]) == 2
    assert main(["sweep", "--heldout", "1", "0"]) == 2
    assert "--heldout N must lie in 1..1000" in capsys.readouterr().err
    assert main(["sweep", "--heldout", "1", "3", "--group", "wrong model"]) == 2
    assert "'held out'" in capsys.readouterr().err
