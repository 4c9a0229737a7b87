"""The sweep's report: a figure per group, and an index."""

from __future__ import annotations

from pathlib import Path

from hil.cli import main


def test_the_report_has_a_figure_per_group_and_an_index(tmp_path: Path) -> None:
    f = tmp_path / "g.toml"
    f.write_text(
        '[defaults]\nduration_s = 200.0\n[grid]\nname = "noise"\nnoise_deg = [0.0, 0.1]\n'
        '[[scenario]]\nname = "plain"\n'
    )
    out = tmp_path / "report"
    assert main(["sweep", str(f), "--jobs", "1", "--report", str(out)]) == 0
    assert sorted(p.suffix for p in out.iterdir()) == [".html", ".json", ".png", ".png"]
    index = (out / "index.html").read_text()
    assert "noise: noise_deg=0.1" in index and "<img" in index
    assert "<h2>Targets</h2>" in index and "of 3 scenarios meet all" in index
    assert "<th>targets missed</th>" in index
