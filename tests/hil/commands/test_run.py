"""hil run: no board is said, with exit 1 and the status line; as a process, a NaN packet
is refused and a command for another system ignored."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import pytest
from pymavlink.dialects.v20 import common as mavlink

from hil.cli import main
from hil.ground.mav import MavLink
from hil.onboard.supervisor import Mode
from tests.helpers.loop import Rig
from tests.helpers.mav import CUSTOM, do_set_mode


def test_hil_run_says_no_board_and_exits_1(tmp_path: Path, capsys: object) -> None:
    from hil.commands.run import status_line

    cfg = tmp_path / "run.toml"
    cfg.write_text(
        '[can]\ninterface = "virtual"\nchannel = "nobody-here"\n'
        '[loop]\nperiod_s = 0.1\nclock = "lockstep"\n'
        '[mavlink]\nsigning = "off"\nurl = "udpout:127.0.0.1:9"\n'
    )
    summary = tmp_path / "out" / "summary.json"
    summary.parent.mkdir()
    code = main(["run", "--config", str(cfg), "--duration-s", "0.3", "--quiet",
                 "--summary", str(summary)])  # fmt: skip
    got = capsys.readouterr()  # type: ignore[attr-defined]
    err = got.err
    assert code == 1
    assert "never received a PITCH_STATE on nobody-here" in err
    last = got.out.strip().splitlines()[-1]  # words, not the JSON (that is in the file)
    assert last.startswith("hil run: done: 3 ticks, 0 samples") and str(summary) in last, last
    assert not any(ln.startswith("{") for ln in got.out.splitlines())
    data = json.loads(summary.read_text())
    assert data["samples"] == 0 and data["ticks"] == 3 and data["mode"] == "FAILSAFE"
    rig = Rig()
    try:
        rig.loop.sup.auto_mode = Mode.PID
        rig.loop.run(ticks=20)
        line = status_line(rig.loop, silent_s=0.0, channel="x")
        assert "PID" in line and "samples 20/20" in line and "NO BOARD" not in line
        pitch = math.degrees(rig.loop.snapshot().pitch_rad)
        assert f"pitch {pitch:6.1f} deg ref  -17.0 err" in line, line
        assert "NO BOARD: no PITCH_STATE on x for 12 s" in status_line(
            rig.loop, silent_s=12.0, channel="x"
        )
        assert "errors" not in line
        rig.loop.link.stats.recv_errors = 3
        assert "errors: can 3" in status_line(rig.loop, silent_s=0.0, channel="x")
    finally:
        rig.close()


@pytest.mark.wallclock
def test_the_real_process_survives_a_nan_packet_and_ignores_foreign_targets(
    tmp_path: Path,
) -> None:
    """hil run as a process: a NaN DO_SET_MODE is refused, a command for system 42 changes
    nothing, and the next valid DO_SET_MODE is ACCEPTED, the HEARTBEAT flowing throughout."""
    import subprocess
    import sys

    from hil.ground.gcs import GroundStation

    gcs = GroundStation(MavLink("udpin:127.0.0.1:0", system_id=255, component_id=190))
    cfg = tmp_path / "run.toml"
    cfg.write_text(
        '[can]\ninterface = "virtual"\nchannel = "nan-test"\n'
        '[loop]\nperiod_s = 0.1\nclock = "realtime"\n'
        f'[mavlink]\nsigning = "off"\nurl = "udpout:127.0.0.1:{gcs.link.local_port}"\n'
    )
    proc = subprocess.Popen(
        [sys.executable, "-m", "hil.cli", "run", "--config", str(cfg), "--quiet"],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        gcs.connect(timeout_s=60.0)

        def ack_for(msg: Any, timeout_s: float = 5.0) -> Any:
            gcs.link.send(msg)
            return gcs.pump(timeout_s, lambda m: m.get_type() == "COMMAND_ACK")

        nan_ack = ack_for(do_set_mode(CUSTOM, math.nan))
        assert nan_ack is not None and nan_ack.result == mavlink.MAV_RESULT_DENIED
        assert ack_for(do_set_mode(CUSTOM, 0.0, target=(42, 1)), timeout_s=1.0) is None
        ok = ack_for(do_set_mode(CUSTOM, 0.0))  # FAILSAFE: accepted without a board
        assert ok is not None and ok.result == mavlink.MAV_RESULT_ACCEPTED
        gcs.heartbeat = None
        assert gcs.connect(timeout_s=5.0) is not None  # still beating
    finally:
        proc.terminate()
        out, _ = proc.communicate(timeout=30)
        gcs.close()
    assert "Traceback" not in out


def _run_config(tmp_path: Path, mavlink_table: str) -> str:
    cfg = tmp_path / "run.toml"
    cfg.write_text(
        '[can]\ninterface = "virtual"\nchannel = "nobody-here"\n'
        '[loop]\nperiod_s = 0.1\nclock = "lockstep"\n'
        f'[mavlink]\nurl = "udpout:127.0.0.1:9"\n{mavlink_table}'
    )
    return str(cfg)


def test_a_key_that_others_can_read_is_refused_naming_the_file_mode_and_fix(
    tmp_path: Path, capsys: Any
) -> None:
    key = tmp_path / "mavlink.key"
    key.write_text(bytes(range(32)).hex() + "\n")
    key.chmod(0o644)
    cfg = _run_config(tmp_path, f'key_file = "{key}"\n')
    assert main(["run", "--config", cfg, "--duration-s", "0.2", "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1
    assert str(key) in err[0] and "0644" in err[0] and f"chmod 600 {key}" in err[0]
    key.chmod(0o640)  # group-readable is refused too
    assert main(["run", "--config", cfg, "--duration-s", "0.2", "--quiet"]) == 2
    assert "0640" in capsys.readouterr().err


def test_unsigned_runs_only_when_the_configuration_says_so_and_warns(
    tmp_path: Path, capsys: Any
) -> None:
    cfg = _run_config(tmp_path, "")
    assert main(["run", "--config", cfg, "--duration-s", "0.2", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "mavlink.key_file is not set" in err and 'mavlink.signing = "off"' in err
    assert main(["run", "--duration-s", "0.2", "--quiet"]) == 2  # no configuration at all
    capsys.readouterr()
    cfg = _run_config(tmp_path, 'signing = "off"\n')
    assert main(["run", "--config", cfg, "--duration-s", "0.2", "--quiet"]) == 1  # no board
    assert "WARNING: MAVLink signing is off" in capsys.readouterr().out
    both = _run_config(tmp_path, 'signing = "off"\nkey_file = "/k"\n')
    assert main(["run", "--config", both, "--duration-s", "0.2", "--quiet"]) == 2
    assert "remove one of the two" in capsys.readouterr().err


#: in a fresh interpreter: what ``hil run`` imports and builds with the recorder off
#: (the default configuration), then which of the heavy packages it pulled in
IMPORT_PROBE = """
import json, sys
import can
from hil.cli import main  # noqa: F401  (the entry point's own imports)
import hil.commands.run  # noqa: F401
from hil.bus import unique_virtual_channel
from hil.config import load
from hil.onboard.build import build_loop

cfg = load(None)
assert cfg.record.sink == "none"
bus = can.Bus(interface="virtual", channel=unique_virtual_channel("imports"))
loop = build_loop(cfg, bus, mav_url="udpout:127.0.0.1:9")
loop.sup.adaptive()  # the design the loop runs on, as at the first ADAPTIVE_RS tick
loaded = {name: name in sys.modules for name in ("rerun", "pyarrow", "matplotlib", "joblib")}
loop.shutdown()
loop.ground.link.close()
bus.shutdown()
print(json.dumps(loaded))
"""


def test_hil_run_with_the_recorder_off_imports_no_recording_or_study_package() -> None:
    """Rerun (with pyarrow, 59 MB resident and a 1 GB reserved region) came in with
    hil.record whether or not anything was recorded. With ``record.sink = "none"`` hil
    run imports neither, nor the study's plotting and process pools."""
    import os
    import subprocess
    import sys

    env = dict(os.environ, PYTHONPATH=os.getcwd())
    done = subprocess.run(
        [sys.executable, "-c", IMPORT_PROBE],
        capture_output=True, text=True, timeout=120, env=env,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr[-3000:]
    loaded = json.loads(done.stdout.strip().splitlines()[-1])
    assert loaded == dict.fromkeys(loaded, False), loaded
