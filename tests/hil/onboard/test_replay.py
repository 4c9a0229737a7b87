"""hil replay on run folders made here on simulated time: a lockstep demo and a loop tuned
live over MAVLink (a mode switch, a PARAM_SET, a redesign in the worker process) replay
exactly over every tick; a torn record replays up to the tear; an incomplete folder or
one from another software version is refused, naming what is missing; a what-if with
other gains reports where it first differs."""

from __future__ import annotations

import json
import shutil
import threading
from pathlib import Path
from typing import Any

import pytest

from hil.cli import main
from hil.onboard import tickrecord
from hil.onboard.replay import Replayer, open_run, replay_folder
from hil.onboard.supervisor import Mode
from tests.helpers.loop import Rig

DEMO_S, SWITCH_S = 300, 150


@pytest.fixture(scope="module")
def demo(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("replay") / "demo"
    argv = ["demo", "--out", str(out), "--duration-s", str(DEMO_S), "--switch-at-s", str(SWITCH_S)]
    assert main(argv) == 0
    return out


def _copy(demo: Path, tmp_path: Path) -> Path:
    dst = tmp_path / "run"
    shutil.copytree(demo, dst)
    return dst


def _replay(argv: list[str], tmp_path: Path) -> tuple[int, dict[str, Any]]:
    out = tmp_path / "replay.json"
    rc = main(["replay", *argv, "--json", str(out)])
    return rc, json.loads(out.read_text()) if out.exists() else {}


def test_a_lockstep_demo_replays_exactly_over_every_tick(demo: Path, tmp_path: Path) -> None:
    records = tickrecord.read(demo / "ticks").records
    assert [r["k"] for r in records] == list(range(DEMO_S))  # every tick, none lost
    switch = [r for r in records if r["pre"]]  # the ground station's mode request, logged
    assert switch[0]["pre"] == [["mode", int(Mode.ADAPTIVE_RS), float(SWITCH_S)]]
    rc, got = _replay([str(demo)], tmp_path)
    assert rc == 0
    assert got["ticks_compared"] == DEMO_S
    assert got["max_abs_diff"] == 0.0 and got["first_difference"] is None
    assert got["first_state_difference"] is None and got["initial_state_hash_equal"]
    assert got["identical"] and got["torn"] == "" and got["stopped"] == ""


def test_a_torn_record_replays_up_to_the_tear(demo: Path, tmp_path: Path) -> None:
    run = _copy(demo, tmp_path)
    data = (run / "ticks").read_bytes()
    (run / "ticks").write_bytes(data[:-7])  # killed mid-write
    rc, got = _replay([str(run)], tmp_path)
    assert rc == 0 and got["ticks_compared"] == DEMO_S - 1
    assert "torn" in got["torn"] and got["max_abs_diff"] == 0.0


@pytest.mark.parametrize("missing", tickrecord.RUN_FILES)
def test_an_incomplete_folder_is_refused_naming_the_file(
    demo: Path, tmp_path: Path, missing: str, capsys: pytest.CaptureFixture[str]
) -> None:
    run = _copy(demo, tmp_path)
    (run / missing).unlink()
    rc, got = _replay([str(run)], tmp_path)
    err = capsys.readouterr().err
    assert rc == 2 and not got
    assert f"missing {missing}" in err and "incomplete" in err


def test_a_folder_from_another_software_version_is_refused(
    demo: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    run = _copy(demo, tmp_path)
    initial = json.loads((run / "initial.json").read_text())
    initial["software"]["decision_sources"] = "0123456789abcdef"
    (run / "initial.json").write_text(json.dumps(initial))
    rc, _ = _replay([str(run)], tmp_path)
    assert rc == 2 and "another software version" in capsys.readouterr().err


def test_a_what_if_with_other_gains_reports_its_first_difference(
    demo: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    what_if = tmp_path / "slower.toml"
    what_if.write_text("[poles]\nwn_rad_s = 0.5\n")
    rc, got = _replay([str(demo), "--config", str(what_if)], tmp_path)
    assert rc == 1 and got["what_if"]
    fd = got["first_difference"]
    assert fd is not None and fd["logged"] != fd["replayed"] and got["max_abs_diff"] > 0
    assert fd["state_hash"] is not None and fd["state_hash"]["tick"] <= fd["tick"]
    assert "exact only up to the first differing command" in got["note"]
    assert "exact only up to the first differing command" in capsys.readouterr().out


def test_the_paper_method_what_if_differs_only_once_it_is_engaged(
    demo: Path, tmp_path: Path
) -> None:
    what_if = tmp_path / "paper.toml"
    what_if.write_text('[adaptive]\nmethod = "paper"\n')
    rc, got = _replay([str(demo), "--config", str(what_if)], tmp_path)
    assert rc == 1 and got["first_difference"]["tick"] >= SWITCH_S  # PID until the switch
    assert got["ticks_compared"] == DEMO_S


def test_live_operator_changes_and_a_redesign_replay_exactly(tmp_path: Path) -> None:
    """Mode requests, PARAM_SETs and a redesign made in the worker process arrive from
    the MAVLink thread while the loop runs: each is replayed at the tick it was applied."""
    run = tmp_path / "run"
    run.mkdir()
    rig = Rig(run_dir=run)
    try:
        rig.loop.run(ticks=20)
        result: dict[str, object] = {}

        def operator() -> None:
            result["pid"] = rig.gcs.set_mode(int(Mode.PID))
            result["ref"] = rig.gcs.param_set("PITCH_REF_DEG", -12.0)
            result["lam"] = rig.gcs.param_set("RLS_LAMBDA", 0.99)
            result["wn"] = rig.gcs.param_set("POLE_WN", 0.8, timeout_s=60.0)
            result["rs"] = rig.gcs.set_mode(int(Mode.ADAPTIVE_RS))

        op = threading.Thread(target=operator)
        op.start()
        while op.is_alive():
            rig.loop.run(ticks=5)
        rig.loop.run(ticks=200)
        ticks = rig.loop.stats.ticks
    finally:
        rig.close()
    assert result["pid"] == (True, "ACCEPTED") and result["rs"] == (True, "ACCEPTED")
    assert all(result[k][0] for k in ("ref", "lam", "wn")), result  # type: ignore[index]
    records = tickrecord.read(run / "ticks").records
    assert len(records) == ticks
    events = [ev for r in records for ev in (*r["pre"], *r["mid"])]
    assert any(ev[:2] == ["param", "POLE_WN"] and ev[3] == "request" for ev in events)
    assert any(ev[:2] == ["param", "PITCH_REF_DEG"] and ev[3] == "set" for ev in events)
    assert sum(ev[0] == "mode" for ev in events) == 2
    assert any(job[0] == "redesign" for r in records for job in r["jobs"])  # installed
    got = replay_folder(run)
    assert got.ticks_compared == ticks and got.refused == []
    assert got.max_abs_diff == 0.0 and got.first_difference is None
    assert got.first_state_difference is None and got.identical


def test_a_value_applied_while_the_setpoint_goes_out_replays_before_that_ticks_learning(
    tmp_path: Path,
) -> None:
    """The loop sends each setpoint off its lock; a PARAM_SET from the ground link's thread
    may land then, between the decision and the learning. It was recorded as the next
    tick's change, so the replay learnt with the new RLS_LAMBDA one tick late: the state
    hash differed while the commands agreed (seen under load in CI). Here the set is made
    at exactly that point, in ADAPTIVE_RS, deterministically."""
    run = tmp_path / "run"
    run.mkdir()
    rig = Rig(run_dir=run)
    try:
        loop = rig.loop
        loop.sup.auto_mode = Mode.ADAPTIVE_RS
        send = loop.link.send_setpoint
        at = {"tick": 0}

        def send_then_set(cmd_m: float, seq: int, arrival_ns: int) -> bool:
            sent = send(cmd_m, seq, arrival_ns)
            at["tick"] += 1
            if at["tick"] == 40:  # the loop's lock is free here, as in a real run
                ok, why = loop.params.set("RLS_LAMBDA", 0.95)
                assert ok, why
            return sent

        loop.link.send_setpoint = send_then_set  # type: ignore[method-assign]
        loop.run(ticks=80)
    finally:
        rig.close()
    records = tickrecord.read(run / "ticks").records
    with_set = [r["k"] for r in records if any(ev[1] == "RLS_LAMBDA" for ev in r.get("mid", []))]
    assert with_set == [39], with_set  # the tick whose learning came after it
    got = replay_folder(run)
    assert got.first_state_difference is None and got.identical, got


GOLDEN = Path(__file__).resolve().parents[2] / "golden" / "run-demo"
REGENERATE = (
    "if the controller's commands are meant to change, regenerate the golden run with"
    " `bash scripts/regen-golden` and commit it with the change (docs/replay.md, 'The golden"
    " run')"
)


def test_the_golden_run_replays_exactly() -> None:
    """The committed run folder (a 600 s demo: PID, then ADAPTIVE_RS at 300 s) gives the
    same command and mode at every tick: judged on the commands, whatever the digest of
    the sources that recorded it (a comment or a refactor does not make it stale)."""
    run = open_run(GOLDEN, check_software=False)
    assert len(run.records) == 600 and run.torn == ""
    rp = Replayer(run)
    try:
        got = rp.replay()
    finally:
        rp.close()
    fd = got.first_difference
    assert got.ticks_compared == 600 and got.stopped == "", got.stopped
    assert fd is None and got.max_abs_diff == 0.0, (
        f"the golden run's command first differs at tick {fd and fd['tick']}"
        f" (logged {fd and fd['logged']!r}, replayed {fd and fd['replayed']!r},"
        f" max |difference| {got.max_abs_diff:g} m; state first differs at"
        f" {got.first_state_difference}): {REGENERATE}"
    )
    assert {r["mode"] for r in run.records[300:]} == {int(Mode.ADAPTIVE_RS)}  # it engaged


def test_a_folder_differing_only_in_the_package_version_string_replays(
    demo: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    run = _copy(demo, tmp_path)
    initial = json.loads((run / "initial.json").read_text())
    initial["software"]["version"] = "0.0.0-another-release"
    (run / "initial.json").write_text(json.dumps(initial))
    assert main(["replay", str(run)]) == 0
    assert "identical" in capsys.readouterr().out


def test_a_state_difference_between_sampled_hashes_is_located_exactly(
    demo: Path, tmp_path: Path
) -> None:
    """The hash compared every 10th tick finds a divergence at the next sample after it;
    a second replay, hashing every tick, names the tick it began at."""
    run = _copy(demo, tmp_path)
    records = tickrecord.read(run / "ticks").records
    for rec in records[137:]:  # the logged state diverges from tick 137 on
        rec["h"] = "0" * 16
    (run / "ticks").write_bytes(tickrecord.MAGIC + b"".join(map(tickrecord.frame, records)))
    got = replay_folder(run, hash_every=10)
    assert got.state_hash_every == 10 and got.first_difference is None
    assert got.first_state_difference is not None
    assert got.first_state_difference["tick"] == 137
    assert got.first_state_difference["logged"] == "0" * 16
    assert not got.identical and got.ticks_compared == DEMO_S
