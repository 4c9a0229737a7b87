"""The command line: design JSON, configuration errors, the paper reproduction end to end."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from controller.poly import residual, roots
from hil.cli import main
from hil.config import ConfigError, load


def test_design_json_has_the_issue_keys_and_holds_the_identity(tmp_path: Path) -> None:
    out = tmp_path / "d.json"
    assert main(["design", "--ts", "0.5", "--disturbance-hz", "0.07", "--json", str(out)]) == 0
    d = json.loads(out.read_text())
    for key in ("ts_s", "a", "b", "d", "p", "r", "s", "t", "disturbance_d", "closed_loop_poles"):
        assert key in d
    assert d["ts_s"] == 0.5
    assert residual(d["a"], d["b"], d["s"], d["r"], d["p"], d["d"]) < 1e-9
    poles = np.array([complex(re, im) for re, im in d["closed_loop_poles"]])
    assert np.max(np.abs(poles)) < 1.0
    assert len(poles) == len(roots(d["p"]))
    w = 2 * math.pi * 0.07 * 0.5
    np.testing.assert_allclose(d["disturbance_d"], [1.0, -2 * math.cos(w), 1.0], atol=1e-12)


def test_design_with_hinf_poles(tmp_path: Path) -> None:
    out = tmp_path / "h.json"
    assert main(["design", "--poles", "hinf", "--json", str(out)]) == 0
    d = json.loads(out.read_text())
    assert d["hinf_gamma"] > 0 and d["bezout_residual"] < 1e-9


def test_bad_configuration_names_the_field(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    cfg = tmp_path / "bad.toml"
    cfg.write_text("[design]\nts_s = -1.0\n")
    assert main(["design", "--config", str(cfg)]) == 2
    assert "design.ts_s" in capsys.readouterr().err
    cfg.write_text("[glider.slider]\nspeed_max_m_s = 0\n")
    with pytest.raises(ConfigError, match=r"slider\.speed_max_m_s"):
        load(cfg)
    cfg.write_text("[design]\nbogus = 1\n")
    with pytest.raises(ConfigError, match=r"design\.bogus"):
        load(cfg)
    assert main(["design", "--ts", "0"]) == 2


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


def test_bench_controller_prints_the_json_keys(tmp_path: Path) -> None:
    out = tmp_path / "b.json"
    assert main(["bench", "controller", "--samples", "10000", "--json", str(out)]) == 0
    b = json.loads(out.read_text())
    assert b["samples"] == 10000
    assert 0 < b["median_us"] <= b["p99_us"]
    assert b["worst_redesigns"] >= 9000  # every sample redesigned: the worst path measured
    assert b["tones_installed"] == 3 and b["redesigns"] < b["worst_redesigns"]
    assert b["paper_redesigns"] >= 9000 and b["paper_p99_us"] > 0
