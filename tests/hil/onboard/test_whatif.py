"""The what-if replay: a demo's folder replayed through the paper's scheme writes its JSON
(where the open loop stops being exact, the closed loop's start and errors) and a Rerun
recording with the logged and replayed signals side by side; the closed-loop what-if
re-simulates the plant from the first differing command, and lands on what a demo run
with the paper's scheme really did, where the open loop does not."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import rerun.chunk

from hil.cli import main
from hil.onboard import tickrecord
from hil.onboard.supervisor import Mode
from hil.onboard.whatif import ClosedLoop
from plant_sim.glider import GliderParams, trim
from protocols.codec import PitchState, SliderStatus

DEMO_S, SWITCH_S = 300, 150
PAPER = '[adaptive]\nmethod = "paper"\n'


def _demo(out: Path, config: Path | None = None) -> Path:
    argv = ["demo", "--out", str(out), "--duration-s", str(DEMO_S), "--switch-at-s", str(SWITCH_S)]
    assert main(argv + ([] if config is None else ["--config", str(config)])) == 0
    return out


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """A demo (the robust scheme), the paper what-if's configuration, and the same demo
    run with the paper's scheme: what the closed-loop what-if should find."""
    root = tmp_path_factory.mktemp("whatif")
    paper = root / "paper.toml"
    paper.write_text(PAPER)
    return {
        "robust": _demo(root / "robust"),
        "paper_config": paper,
        "paper": _demo(root / "paper", paper),
    }


def _series(path: Path, entity: str) -> np.ndarray:
    """An entity's scalars from an .rrd, by loop time."""
    got: dict[float, float] = {}
    for chunk in rerun.chunk.RrdReader(path).stream():
        if chunk.entity_path != entity:
            continue
        rb = chunk.to_record_batch()
        names = [f.name for f in rb.schema]
        if "sim_time" not in names or "Scalars:scalars" not in names:
            continue  # the static style
        times = rb.column(names.index("sim_time")).to_pylist()
        values = rb.column(names.index("Scalars:scalars")).to_pylist()
        for t, v in zip(times, values, strict=True):
            got[t.total_seconds()] = v[0]
    return np.array([got[t] for t in sorted(got)])


def _what_if(runs: dict[str, Path], tmp_path: Path, *extra: str) -> tuple[dict[str, Any], Path]:
    out, rrd = tmp_path / "r.json", tmp_path / "r.rrd"
    argv = ["replay", str(runs["robust"]), "--config", str(runs["paper_config"])]
    assert main([*argv, "--json", str(out), "--record", str(rrd), *extra]) == 1  # it differs
    return json.loads(out.read_text()), rrd


def _rms_deg(a: np.ndarray, b: np.ndarray) -> float:
    return math.degrees(float(np.sqrt(np.nanmean((a - b) ** 2))))


def test_the_paper_what_if_writes_its_json_and_a_recording_of_both_signals(
    runs: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    got, rrd = _what_if(runs, tmp_path)
    said = capsys.readouterr().out
    assert got["what_if"] and got["ticks_compared"] == DEMO_S
    fd = got["first_difference"]
    assert fd is not None and fd["tick"] >= SWITCH_S  # PID until the switch: the same
    assert got["open_loop_exact_until"] == {"tick": fd["tick"], "t_s": fd["t_s"]}
    assert "exact only up to the first differing command" in got["note"]
    assert "exact only up to the first differing command" in said
    assert f"open loop exact up to tick {fd['tick']}" in said
    assert got["closed_loop"] is None and got["recording"] == str(rrd)
    records = tickrecord.read(runs["robust"] / "ticks").records
    logged_u = np.array([r["u"] for r in records])
    for entity in (
        "/pitch/logged",
        "/pitch/replayed",
        "/command/logged",
        "/command/replayed",
        "/mode/logged",
        "/mode/replayed",
        "/pitch/reference",
    ):
        assert _series(rrd, entity).size == DEMO_S, entity
    np.testing.assert_array_equal(_series(rrd, "/command/logged"), 1e3 * logged_u)
    replayed = _series(rrd, "/command/replayed")
    k = fd["tick"]
    np.testing.assert_array_equal(replayed[:k], 1e3 * logged_u[:k])  # exact up to it
    assert replayed[k] == pytest.approx(1e3 * fd["replayed"], abs=0)
    assert set(_series(rrd, "/mode/replayed")[k:]) == {float(Mode.ADAPTIVE_RS)}
    texts = [
        c for c in rerun.chunk.RrdReader(rrd).stream() if c.entity_path == "/whatif"
    ]  # the notes, in words, in the recording too
    assert sum(c.num_rows for c in texts) >= 2


def test_the_closed_loop_what_if_finds_what_the_changed_controller_really_did(
    runs: dict[str, Path], tmp_path: Path
) -> None:
    got, rrd = _what_if(runs, tmp_path, "--closed-loop")
    cl = got["closed_loop"]
    k = got["first_difference"]["tick"]
    assert cl["from_tick"] == k and cl["ticks"] == DEMO_S - 1 - k
    assert "re-simulated" in cl["note"]
    assert cl["rms_error_replayed_deg"] is not None and cl["rms_error_logged_deg"] is not None
    truth = tickrecord.read(runs["paper"] / "ticks").records
    true_pitch = np.array([r["ps"][2] for r in truth])
    true_u = np.array([r["u"] for r in truth])
    closed_pitch = np.radians(_series(rrd, "/pitch/replayed"))
    closed_u = _series(rrd, "/command/replayed") / 1e3
    (tmp_path / "open").mkdir()
    open_got, open_rrd = _what_if(runs, tmp_path / "open")
    open_pitch = np.radians(_series(open_rrd, "/pitch/replayed"))
    after = slice(k + 1, None)
    # the board simulator's hull is the configured one and its tone an output
    # disturbance: the closed loop finds the paper run's pitch and commands closely
    assert _rms_deg(closed_pitch[after], true_pitch[after]) < 0.01
    assert 1e3 * float(np.sqrt(np.mean((closed_u[after] - true_u[after]) ** 2))) < 0.01  # mm
    # the open loop's pitch is the logged one, which answered other commands
    assert _rms_deg(open_pitch[after], true_pitch[after]) > 0.05
    assert open_got["closed_loop"] is None


def test_closed_loop_without_a_what_if_is_refused(
    runs: dict[str, Path], capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["replay", str(runs["robust"]), "--closed-loop"]) == 2
    assert "--closed-loop needs --config" in capsys.readouterr().err


def test_the_re_simulated_plant_moves_the_logged_sample_by_what_the_commands_did() -> None:
    params = GliderParams()
    x = trim(params, math.radians(-17.0))
    sample = PitchState(x[0] + 0.01, 0.0, 1, 0)  # 0.01 rad of disturbance on the model
    status = SliderStatus(x[2], 0.0, False, False, False, False, False, False, 0)
    same = ClosedLoop(params, t_s=0.0, sample=sample, status=status, command_m=x[2])
    same.advance(1.0, logged_m=x[2] + 0.002, whatif_m=x[2] + 0.002)
    assert same.sample(sample) == sample  # the same commands: the logged sample exactly
    moved = ClosedLoop(params, t_s=0.0, sample=sample, status=status, command_m=x[2])
    moved.advance(1.0, logged_m=x[2], whatif_m=x[2] + 0.002)
    got = moved.sample(sample)
    assert got.pitch_rad != sample.pitch_rad and got.seq == sample.seq
    assert moved.status(status).pos_m > status.pos_m  # the slider went where it was sent
