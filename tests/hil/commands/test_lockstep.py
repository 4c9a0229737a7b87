"""The CAN path adds transport and nothing else; across processes it survives a lossy link."""

from __future__ import annotations

import json
import math
import subprocess
from pathlib import Path

import can
import numpy as np
import pytest

from hil import netns
from hil.cli import main
from hil.commands.bench import bench_can
from hil.commands.lockstep import lockstep_virtual
from hil.controllers import LoopSetup, make_rs
from hil.study.scenarios import case2
from hil.study.sim import simulate, substeps_for
from plant_sim.board import BoardConfig
from plant_sim.glider import GliderParams
from protocols.codec import wire_command, wire_pitch
from tests.helpers.procs import HIL

NETNS_OK, NETNS_WHY = netns.available()


def test_offline_with_wire_quantisation_equals_lockstep_over_virtual_to_1e9() -> None:
    params = GliderParams()
    ts, n = 1.0, 400
    setup = LoopSetup(params, ts, math.radians(-17.0))
    dist = case2()
    t_step = 200.0

    def ref(t: float) -> float:
        return math.radians(-17.0) if t <= t_step else math.radians(17.0)

    off = simulate(
        params,
        make_rs(setup, freq_hz=None, adaptive=True),
        ts_s=ts,
        t_end_s=n * ts,
        reference=lambda t: np.where(t <= t_step, math.radians(-17.0), math.radians(17.0)),
        disturbance=dist.at,
        x0=setup.x0(),
        measure=wire_pitch,
        actuate=wire_command,
    )
    ls = lockstep_virtual(
        params,
        make_rs(setup, freq_hz=None, adaptive=True),
        cfg=BoardConfig(period_s=ts, watchdog_s=2.5 * ts),
        n_samples=n,
        reference=ref,
        disturbance=lambda t: float(dist.at(np.array([t]))[0]),
    )
    m = substeps_for(ts)
    np.testing.assert_allclose(ls.pitch_rad, off.pitch_fine[::m][:n], rtol=0, atol=1e-9)
    np.testing.assert_allclose(ls.u_m, off.u, rtol=0, atol=1e-12)
    assert not ls.board_drops and not ls.link_drops
    # the run did something: the reference step was tracked (the mean over the last 50 s:
    # Case 2's tone is still being rejected 200 s after the step)
    assert abs(float(np.mean(ls.pitch_rad[-50:])) - math.radians(17.0)) < math.radians(0.5)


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


def test_plant_refuses_an_unknown_fault(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["plant", "--fault", "pitch_sideways", "--duration-s", "0.1"]) == 2
    assert "pitch_sideways" in capsys.readouterr().err


@pytest.mark.skipif(
    not NETNS_OK, reason=f"multi-process CAN test needs a private netns: {NETNS_WHY}"
)
def test_board_and_controller_processes_over_udp_multicast_in_a_private_netns(
    tmp_path: Path,
) -> None:
    out = tmp_path / "client.json"
    board_json = tmp_path / "board.json"
    with netns.private_namespace("petrel-test") as ns:
        board = subprocess.Popen(
            netns.in_namespace(
                ns,
                [
                    *HIL,
                    "plant",
                    "--interface",
                    "udp_multicast",
                    "--clock",
                    "lockstep",
                    "--duration-s",
                    "1e9",
                    "--lockstep-timeout-s",
                    "0.05",
                    "--fault",
                    "pitch_intermittent=0.2",
                    "--json",
                    str(board_json),
                ],
            ),
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
        )
        try:
            client = subprocess.run(
                netns.in_namespace(
                    ns,
                    [
                        *HIL,
                        "lockstep",
                        "--interface",
                        "udp_multicast",
                        "--samples",
                        "300",
                        "--timeout-s",
                        "0.3",
                        "--max-timeouts",
                        "200",
                        "--json",
                        str(out),
                    ],
                ),
                capture_output=True,
                text=True,
                timeout=120,
            )
        finally:
            board.terminate()
            board.wait(timeout=20)
    assert client.returncode == 0, client.stderr
    res = json.loads(out.read_text())
    assert res["samples"] == 300
    # a lossy link: samples were lost, each loss counted, and nothing crashed
    assert res["missed_samples"] > 0
    assert board.returncode == 0
    board_res = json.loads(board_json.read_text())
    assert board_res["cycles"] >= 300 + res["missed_samples"]
    assert board_res["lockstep_timeouts"] >= res["missed_samples"]


def test_bench_can_reports_its_keys(tmp_path: Path) -> None:
    res = bench_can(runs=2, cycles=300, udp_runs=1)
    assert res["virtual_cycles_per_s"] > 0 and res["frames_per_cycle"] >= 2.0
    if NETNS_OK:
        assert res["udp_multicast_cycles_per_s"] > 0
    else:
        assert res["udp_multicast_cycles_per_s"] is None and res["udp_multicast_skipped"]
