"""hil soak: a short soak runs the whole process with faults and bad input, and nothing raises."""

from __future__ import annotations

import json
from pathlib import Path

from hil.cli import main


def test_a_short_soak_has_no_exceptions_and_reports_its_keys(tmp_path: Path) -> None:
    out = tmp_path / "soak.json"
    assert main(["soak", "--hours", "0.1", "--seed", "4", "--json", str(out)]) == 0
    doc = json.loads(out.read_text())
    for key in (
        "cycles",
        "faults",
        "exceptions",
        "missed_ticks",
        "rss_start_mb",
        "rss_end_mb",
        "rss_growth_mb_per_h",
        "es_deg_by_mode",
    ):
        assert key in doc, key
    assert doc["exceptions"] == 0, doc["exception_messages"]
    assert doc["cycles"] >= 3600  # 0.1 h at Ts = 0.1 s
    assert doc["junk"]["can_frames"] > 10 and doc["junk"]["mavlink_datagrams"] > 10
    assert doc["requests"]["param"] >= 1 and doc["requests"]["mode"] >= 1
    assert sum(doc["can_drops"].values()) > 0  # the junk was dropped, and counted
