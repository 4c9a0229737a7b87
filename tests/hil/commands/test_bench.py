"""hil bench: controller and can report their keys."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from hil import netns
from hil.cli import main
from hil.commands.bench import bench_can

#: bench can's udp_multicast runs need a private network namespace
NETNS_OK = netns.available()[0]


def test_bench_controller_prints_the_json_keys(tmp_path: Path) -> None:
    out = tmp_path / "b.json"
    assert main(["bench", "controller", "--samples", "10000", "--json", str(out)]) == 0
    b = json.loads(out.read_text())
    assert b["samples"] == 10000
    assert 0 < b["median_us"] <= b["p99_us"]
    assert b["worst_redesigns"] >= 9000  # every sample redesigned: the worst path measured
    assert b["tones_installed"] == 3 and b["redesigns"] < b["worst_redesigns"]
    assert b["paper_redesigns"] >= 9000 and b["paper_p99_us"] > 0
    # one redesign's convex solve, afresh and from the design cache (the same design)
    assert b["redesign_solve_ms"] > 0 and b["redesign_status"].startswith("optimal")
    assert b["redesign_cache_identical"] is True
    assert b["redesign_cached_us"] < 1e3 * b["redesign_solve_ms"]


@pytest.mark.wallclock
def test_bench_can_reports_its_keys(tmp_path: Path) -> None:
    res = bench_can(runs=2, cycles=300, udp_runs=1)
    assert res["virtual_cycles_per_s"] > 0 and res["frames_per_cycle"] >= 2.0
    if NETNS_OK:
        assert res["udp_multicast_cycles_per_s"] > 0
    else:
        assert res["udp_multicast_cycles_per_s"] is None and res["udp_multicast_skipped"]
