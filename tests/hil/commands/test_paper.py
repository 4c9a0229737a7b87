"""hil paper: the whole offline reproduction, and the targets of the issue, as numbers."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from hil.cli import main


@pytest.mark.slow
def test_paper_reproduction_meets_the_targets(tmp_path: Path) -> None:
    """The whole offline reproduction, and the targets of the issue, as numbers."""
    out = tmp_path / "paper.json"
    plots = tmp_path / "plots"
    assert main(["paper", "--case", "all", "--json", str(out), "--plots", str(plots)]) == 0
    rep = json.loads(out.read_text())
    rows = {(r["f_hz"], r["ts_s"]): r for r in rep["case1"]}
    for f in (0.01, 0.05, 0.1):
        row = rows[(f, 1.0)]
        assert row["rs"]["settling_s"] < row["paper"]["rs"]["settling_s"]
        assert row["rs"]["es_deg"] < row["paper"]["rs"]["es_deg"]
    for f in (0.01, 0.05):
        assert rows[(f, 1.0)]["rs"]["es_deg"] <= 0.05
    assert (1.0, 0.1) in rows and (1.0, 1.0) in rows
    for seg in rep["case2"]["segments"]:
        assert seg["f_err_pct"] < 2.0
        assert seg["a_err_pct"] < 5.0
        assert seg["rs"]["es_deg"] < seg["paper"]["rs"]["es_deg"]
        assert seg["rs"]["es_deg"] < seg["pid"]["es_deg"]
    c3 = rep["case3"]
    assert c3["rs"]["es_deg"] < c3["paper"]["rs"]["es_deg"]
    assert c3["rs"]["es_deg"] < c3["pid"]["es_deg"]
    names = sorted(p.name for p in plots.glob("*.png"))
    assert len(names) == 8 and names[0].startswith("fig04")
