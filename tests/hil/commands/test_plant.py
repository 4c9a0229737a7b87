"""hil plant: the [can] table opens the bus, a raw CAN log is written, an unknown fault is
refused."""

from __future__ import annotations

from pathlib import Path

import can
import pytest

from hil.cli import main


def test_config_can_table_opens_the_bus(tmp_path) -> None:  # type: ignore[no-untyped-def]
    from hil.cli import main

    cfg = tmp_path / "c.toml"
    cfg.write_text('[can]\ninterface = "virtual"\nchannel = "cfg-test"\n')
    assert (
        main(["plant", "--config", str(cfg), "--duration-s", "0.2", "--lockstep-timeout-s", "0.01"])
        == 0
    )
    cfg.write_text('[can]\nchannel = "x"\n')
    assert main(["plant", "--config", str(cfg), "--duration-s", "0.2"]) == 2


def test_plant_command_writes_a_raw_can_log(tmp_path: Path) -> None:
    log = tmp_path / "bus.log"
    assert (
        main(
            [
                "plant",
                "--interface",
                "virtual",
                "--channel",
                "log-test",
                "--clock",
                "lockstep",
                "--duration-s",
                "0.5",
                "--lockstep-timeout-s",
                "0.01",
                "--log",
                str(log),
            ]
        )
        == 0
    )
    frames = list(can.LogReader(str(log)))
    ids = {f.arbitration_id for f in frames}
    assert 0x100 in ids and 0x110 in ids and 0x701 in ids
    assert len([f for f in frames if f.arbitration_id == 0x100]) >= 5


def test_plant_says_it_runs_and_makes_its_log_folder(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """``hil plant --log runs/sim/board.log`` on a fresh checkout (docs/operations.md's
    line) was refused before the folder existed, and the board was silent until Ctrl-C."""
    log = tmp_path / "runs" / "sim" / "board.log"
    argv = ["plant", "--interface", "virtual", "--channel", "log-folder", "--clock", "lockstep"]
    argv += ["--duration-s", "0.3", "--lockstep-timeout-s", "0.01", "--log", str(log)]
    assert main(argv) == 0
    assert log.is_file() and list(can.LogReader(str(log)))
    err = capsys.readouterr().err
    assert "hil plant: board on log-folder, lockstep clock" in err and str(log) in err


def test_plant_refuses_an_unknown_fault(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["plant", "--fault", "pitch_sideways", "--duration-s", "0.1"]) == 2
    assert "pitch_sideways" in capsys.readouterr().err


def test_plant_refuses_a_bad_fault_start_time(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["plant", "--fault", "silent_bias=2@soon", "--duration-s", "0.1"]) == 2
    assert "start time" in capsys.readouterr().err
    assert main(["plant", "--fault", "silent_drift=6@-1", "--duration-s", "0.1"]) == 2
    assert "start time" in capsys.readouterr().err
