"""The configuration file: every section validated, the error naming the field."""

from __future__ import annotations

from pathlib import Path

import pytest

from hil.cli import main
from hil.config import ConfigError, RecordConfig, load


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


@pytest.mark.parametrize(
    ("text", "field"),
    [('[adaptive]\nmethod = "fast"\n', "adaptive.method"), ("[adaptive]\ntones = 4\n", "tones")],
)
def test_the_adaptive_section_is_checked(tmp_path, text: str, field: str) -> None:
    from hil.config import ConfigError, load

    f = tmp_path / "c.toml"
    f.write_text(text)
    with pytest.raises(ConfigError, match=field):
        load(f)


def test_record_limits_are_validated() -> None:
    with pytest.raises(ConfigError, match=r"record\.max_file_mb"):
        RecordConfig(sink="rrd", max_file_mb=0)
    with pytest.raises(ConfigError, match=r"record\.keep_files"):
        RecordConfig(sink="rrd", keep_files=0)


def test_persist_section_is_validated(tmp_path: Path) -> None:
    cfg = tmp_path / "c.toml"
    cfg.write_text('[persist]\npath = "x.json"\nrestart_policy = "sometimes"\n')
    with pytest.raises(ConfigError, match=r"persist\.restart_policy"):
        load(cfg)
    cfg.write_text('[persist]\npath = "x.json"\nkeep = 1\n')
    with pytest.raises(ConfigError, match=r"persist\.keep"):
        load(cfg)


@pytest.mark.parametrize("text", ["0", "-1.0", "20.5", "nan", "inf", "true", '"2"'])
def test_the_reference_rate_is_range_checked_naming_the_field(tmp_path: Path, text: str) -> None:
    """supervisor.pitch_ref_rate_dps: a number in (0, 20] deg/s (the model's check, which
    is stricter, is made when the loop is built)."""
    cfg = tmp_path / "c.toml"
    cfg.write_text(f"[supervisor]\npitch_ref_rate_dps = {text}\n")
    with pytest.raises(ConfigError, match=r"supervisor\.pitch_ref_rate_dps"):
        load(cfg)
    cfg.write_text("[supervisor]\npitch_ref_rate_dps = 2.5\n")
    assert load(cfg).supervisor.pitch_ref_rate_dps == 2.5
