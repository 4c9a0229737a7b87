"""hil sweep: a bad file refused in one line; --group and --skip-group."""

from __future__ import annotations

from pathlib import Path

import pytest

from hil.cli import main
from tests.helpers.sweeps import scenario_results


def test_the_command_refuses_a_bad_file_in_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    f = tmp_path / "bad.toml"
    f.write_text('[[scenario]]\nname = "fast one"\nts_s = -1\n')
    assert main(["sweep", str(f)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "scenario 'fast one': ts_s must be > 0" in err[0]
    assert main(["sweep", str(tmp_path / "missing.toml")]) == 2


def test_groups_can_be_run_or_left_out_and_a_wrong_name_is_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """--group runs only a group's scenarios, --skip-group leaves one out (CI leaves the
    hull and Monte Carlo groups out); a name that is no group of the file is refused in
    one line that lists the groups there are, and nothing runs."""
    f = tmp_path / "g.toml"
    f.write_text(
        "[defaults]\nduration_s = 60.0\n"
        '[[grid]]\nname = "a"\nts_s = [1.0]\ntones = [[{ hz = 0.05, deg = 1.0 }]]\n'
        '[[grid]]\nname = "b"\nts_s = [1.0]\nnoise_deg = [0.02, 0.05]\n'
    )
    out = tmp_path / "o.json"
    assert main(["sweep", str(f), "--jobs", "1", "--skip-group", "b", "--json", str(out)]) == 0
    assert {s["group"] for s in scenario_results(out)} == {"a"}
    assert main(["sweep", str(f), "--jobs", "1", "--group", "b", "--json", str(out)]) == 0
    got = scenario_results(out)
    assert {s["group"] for s in got} == {"b"} and len(got) == 2
    capsys.readouterr()
    assert main(["sweep", str(f), "--group", "c", "--json", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--group 'c'" in err[0] and "'a', 'b'" in err[0]
    assert main(["sweep", str(f), "--group", "a", "--skip-group", "a"]) == 2
