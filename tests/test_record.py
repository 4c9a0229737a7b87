"""The Rerun recording: read back, and rotated into files of bounded size on request."""

from __future__ import annotations

from pathlib import Path

import pytest
import rerun.chunk

from hil.config import ConfigError, RecordConfig
from hil.record import Recorder


def _read(path: Path) -> tuple[str, dict[str, int]]:
    reader = rerun.chunk.RrdReader(path)
    (entry,) = reader.recordings()
    rows: dict[str, int] = {}
    for chunk in reader.stream():
        rows[chunk.entity_path] = rows.get(chunk.entity_path, 0) + chunk.num_rows
    return entry.recording_id, rows


def test_recording_rotates_into_bounded_files_with_one_recording_id(tmp_path: Path) -> None:
    rec = Recorder("rrd", str(tmp_path / "rec.rrd"), max_file_mb=0.03, keep_files=3)
    for k in range(20_000):
        rec.tick(k * 0.1, -0.3, -0.3, 0.001, 3, 0.05, 0.5)
        if k % 10 == 0:
            rec.frame(k * 0.1, "PITCH_STATE", {"pitch_rad": -0.3, "seq": float(k % 256)})
    rec.close()
    files = sorted(tmp_path.glob("rec*.rrd"))
    assert rec.removed >= 1  # it rotated past keep_files, the oldest went first
    assert len(files) == 3 and files == sorted(rec.files)
    assert not (tmp_path / "rec.rrd").exists()  # the first file was the oldest
    ids = set()
    total = 0
    for f in files:
        rid, rows = _read(f)
        ids.add(rid)
        total += rows.get("/pitch/measured", 0)
        assert "/design/unit_circle" in rows  # each file has the static entities again
    assert ids == {rec.recording_id}  # one recording, so the viewer joins the files
    assert 0 < total < 20_000  # the newest ticks are kept, the oldest removed


def test_without_a_limit_the_recording_is_one_file(tmp_path: Path) -> None:
    rec = Recorder("rrd", str(tmp_path / "one.rrd"))
    for k in range(3000):
        rec.tick(k * 0.1, -0.3, -0.3, 0.001, 1, float("nan"), float("nan"))
    rec.close()
    assert [p.name for p in tmp_path.iterdir()] == ["one.rrd"]
    _, rows = _read(tmp_path / "one.rrd")
    assert rows["/pitch/measured"] == 3000 + 1  # every tick, and the static series style
    assert "/estimate/freq_hz" not in rows  # no estimate, nothing logged


def test_record_limits_are_validated() -> None:
    with pytest.raises(ConfigError, match=r"record\.max_file_mb"):
        RecordConfig(sink="rrd", max_file_mb=0)
    with pytest.raises(ConfigError, match=r"record\.keep_files"):
        RecordConfig(sink="rrd", keep_files=0)
