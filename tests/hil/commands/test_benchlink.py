"""``hil bench link``: spoofed sources do not grow the vehicle's process."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from hil.commands.benchlink import SOURCES_MAX, datagrams, source, vm_rss_mb
from hil.ground.mav import split_packets
from hil.onboard.canforward import CanForwarding
from hil.onboard.groundlink import GroundLink


def _bench(tmp_path: Path, sources: int) -> dict[str, object]:
    out = tmp_path / f"link-{sources}.json"
    proc = subprocess.run(
        [
            sys.executable,
            *("-m", "hil.cli", "bench", "link"),
            "--sources",
            str(sources),
            "--json",
            str(out),
        ],
        capture_output=True,
        text=True,
        timeout=600,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "growth" in proc.stdout
    res: dict[str, object] = json.loads(out.read_text())
    return res


@pytest.mark.wallclock
def test_growth_is_bounded_and_does_not_depend_on_the_sources(tmp_path: Path) -> None:
    small, large = _bench(tmp_path, 1000), _bench(tmp_path, 10000)
    queue_bound = GroundLink.TEXT_QUEUE + 64 + CanForwarding.CLIENTS_MAX * 64
    for res, n in ((small, 1000), (large, 10000)):
        assert res["sources"] == n
        # every message reached the link (none lost on loopback): the N were really fed
        assert res["messages_received"] == res["messages_sent"] == 4 * (n + 500)
        assert isinstance(res["rss_growth_mb"], float)
        assert res["rss_growth_mb"] < 5.0
        assert isinstance(res["queued_max"], int)
        assert res["queued_max"] <= queue_bound
        assert isinstance(res["can_clients"], int)
        assert res["can_clients"] <= CanForwarding.CLIENTS_MAX
        counts = res["counts"]
        assert isinstance(counts, dict)
        assert counts["param_list_in_flight"] > 0  # the lists joined the one streaming
        assert counts["can_clients_full"] > 0  # and the strangers were turned away
    grow_small, grow_large = small["rss_growth_mb"], large["rss_growth_mb"]
    assert isinstance(grow_small, float) and isinstance(grow_large, float)
    assert abs(grow_large - grow_small) < 2.0
    # one object kept per source would be 9,000 more at the larger N
    objs_small, objs_large = small["objects_growth"], large["objects_growth"]
    assert isinstance(objs_small, int) and isinstance(objs_large, int)
    assert abs(objs_large - objs_small) < 2000


def test_the_memory_reading_sees_an_allocation() -> None:
    before = vm_rss_mb()
    block = b"\x01" * (24 * 2**20)  # written, so its pages are resident
    after = vm_rss_mb()
    assert len(block) == 24 * 2**20
    assert after - before > 16.0


def test_a_status_file_without_vmrss_reads_nan(tmp_path: Path) -> None:
    status = tmp_path / "status"
    status.write_text("Name:\tx\nVmRSS:\tnan kB\n")
    assert vm_rss_mb(status) != vm_rss_mb(status)  # NaN
    status.write_text("Name:\tx\n")
    assert vm_rss_mb(status) != vm_rss_mb(status)


def test_the_sources_are_distinct_and_never_the_vehicle() -> None:
    pairs = {source(i) for i in range(SOURCES_MAX)}
    assert len(pairs) == SOURCES_MAX
    assert all(s != 1 for s, _ in pairs)


def test_each_source_sends_four_well_formed_packets_with_its_ids() -> None:
    from pymavlink.dialects.v20 import all as mavlink

    parser = mavlink.MAVLink(None)
    got = []
    for data in datagrams(300, 2, target=1, param="PITCH_REF_DEG"):
        packets, bad = split_packets(data)
        assert not bad and len(packets) == 1
        msg = parser.parse_char(bytearray(packets[0]))
        got.append((msg.get_type(), msg.get_srcSystem(), msg.get_srcComponent()))
    kinds = ["PARAM_REQUEST_LIST", "PARAM_SET", "COMMAND_LONG", "CAN_FILTER_MODIFY"]
    assert got == [(k, *source(300)) for k in kinds] + [(k, *source(301)) for k in kinds]
