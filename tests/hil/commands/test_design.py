"""hil design: the JSON has the issue's keys and holds the Bezout identity, H-infinity
poles, and the margins of both schemes."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from controller.poly import residual, roots
from hil.cli import main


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


def test_hil_design_reports_the_margins(tmp_path) -> None:
    import json

    from hil.cli import main

    for method, ts in (("robust", 0.1), ("robust", 1.0), ("paper", 1.0)):
        out = tmp_path / f"{method}{ts}.json"
        argv = ["design", "--ts", str(ts), "--method", method, "--json", str(out)]
        assert main(argv) == 0
        d = json.loads(out.read_text())
        assert d["method"] == method
        assert d["delay_margin_samples"] == pytest.approx(d["delay_margin_s"] / ts)
        assert d["max_syp_db"] == pytest.approx(20 * math.log10(1 / d["modulus_margin"]))
        assert d["noise_vs_pid"] == pytest.approx(d["noise_gain"] / d["noise_gain_pid"])
        assert 0 < d["noise_gain_pid"] < 1 and d["noise_gain"] > 0
        if method == "robust":  # the issue's bounds, for the design it installs
            assert d["max_syp_db"] <= 6.0 and d["delay_margin_s"] >= ts
            assert d["tone_installed"] and d["bezout_residual"] < 1e-8
        else:  # the paper's design is as thin as issue 10 measured it
            assert d["modulus_margin"] < 0.35 and d["delay_margin_s"] < ts
