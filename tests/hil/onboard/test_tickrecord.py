"""The tick record's framing: records read back exactly, a torn or corrupt tail read up to
the tear, the size cap, and a run folder's configuration written so that it loads equal."""

from __future__ import annotations

import dataclasses
import math
import threading
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest

from controller.adaptive import Background
from hil.config import AdaptiveConfig, Config, load, load_over, to_toml
from hil.onboard import tickrecord


def _write(path: Path, records: list[dict[str, object]], **kw: int) -> tickrecord.TickWriter:
    w = tickrecord.TickWriter(path, **kw)
    for rec in records:
        w.put(rec)
    w.close()
    return w


def _records(n: int) -> list[dict[str, object]]:
    return [{"k": k, "t": 0.1 * k, "u": math.sin(k) * 1e-3, "pre": []} for k in range(n)]


def test_records_come_back_bit_for_bit(tmp_path: Path) -> None:
    recs = _records(50)
    w = _write(tmp_path / "ticks", recs)
    got = tickrecord.read(tmp_path / "ticks")
    assert got.torn == "" and got.records == recs  # floats exact: msgpack float64
    assert w.written == 50 and w.bytes == (tmp_path / "ticks").stat().st_size


@pytest.mark.parametrize("cut", [1, 3, 9])
def test_a_torn_last_record_is_detected_and_the_rest_read(tmp_path: Path, cut: int) -> None:
    path = tmp_path / "ticks"
    _write(path, _records(20))
    data = path.read_bytes()
    path.write_bytes(data[:-cut])  # a SIGKILL mid-write: the last record cut short
    got = tickrecord.read(path)
    assert len(got.records) == 19 and got.records == _records(19)
    assert "torn" in got.torn


def test_a_corrupt_record_ends_the_read_there(tmp_path: Path) -> None:
    path = tmp_path / "ticks"
    _write(path, _records(10))
    data = bytearray(path.read_bytes())
    data[-3] ^= 0xFF  # a flipped byte inside the last payload
    path.write_bytes(bytes(data))
    got = tickrecord.read(path)
    assert len(got.records) == 9 and "CRC" in got.torn


def test_a_file_that_is_not_a_tick_record_is_refused(tmp_path: Path) -> None:
    (tmp_path / "ticks").write_bytes(b"not a record")
    with pytest.raises(ValueError, match="not a tick record"):
        tickrecord.read(tmp_path / "ticks")


def test_the_cap_stops_the_record_and_says_so_once(tmp_path: Path) -> None:
    w = _write(tmp_path / "ticks", _records(100), max_bytes=1000)
    assert w.capped > 0 and w.written + w.capped == 100
    assert (tmp_path / "ticks").stat().st_size <= 1000
    assert "full at 1000 bytes" in w.trouble
    assert len(tickrecord.read(tmp_path / "ticks").records) == w.written


def test_a_failing_disk_is_counted_not_raised(tmp_path: Path) -> None:
    if not Path("/dev/full").exists():
        pytest.skip("no /dev/full on this machine")
    w = tickrecord.TickWriter("/dev/full")
    for rec in _records(5000):  # more than the file's buffer: the writes reach the disk
        w.put(rec)
    w.close()
    assert w.errors > 0 and "tick record" in w.trouble


def test_the_run_folders_configuration_loads_equal(tmp_path: Path) -> None:
    cfg = load(Path(__file__).resolve().parents[3] / "configs" / "vehicle.toml")
    (tmp_path / "config.toml").write_text(to_toml(cfg))
    assert load(tmp_path / "config.toml") == cfg
    assert load_from_defaults(tmp_path) == Config()


def load_from_defaults(tmp_path: Path) -> Config:
    (tmp_path / "d.toml").write_text(to_toml(Config()))
    return load(tmp_path / "d.toml")


def test_a_what_if_lays_its_tables_over_the_folders(tmp_path: Path) -> None:
    base = dataclasses.replace(
        Config(), loop=dataclasses.replace(Config().loop, period_s=1.0, clock="lockstep")
    )
    (tmp_path / "config.toml").write_text(to_toml(base))
    (tmp_path / "paper.toml").write_text('[adaptive]\nmethod = "paper"\n')
    got = load_over(tmp_path / "config.toml", tmp_path / "paper.toml")
    assert got == dataclasses.replace(base, adaptive=AdaptiveConfig(method="paper"))


def test_a_designs_install_is_recorded_and_replayed_at_the_same_clock() -> None:
    """A real-time job lands when its thread is done (wait=False), at a clock thread
    timing decides; the record numbers it, and the replay installs it exactly there."""
    gate = threading.Event()
    installs: list[list[object]] = []
    with ThreadPoolExecutor(max_workers=1) as pool:
        live = tickrecord.RecordedBackground(
            Background(pool, wait=False, delay_ticks=2),
            "design",
            lambda *a: installs.append(["design", *a[1:]]),
        )
        jobs = [live.start("sea", 0, lambda x: x, 10), live.start("sea", 1, gate.wait, 30)]
        landed: dict[int, int] = {}
        for clock in range(2, 40):
            if clock == 7:
                gate.set()  # the second design finishes late
                jobs[1].future.result(timeout=10)
            for i, job in enumerate(jobs):
                if i not in landed and live.take(job, clock) is not None:
                    landed[i] = clock
    assert landed == {0: 2, 1: 7}
    assert installs == [["design", 0, "sea", 0, 2], ["design", 1, "sea", 1, 7]]
    replay = tickrecord.ReplayBackground(
        tickrecord.landings([{"jobs": installs}], "design"), delay_ticks=2
    )
    again = [replay.start("sea", 0, lambda x: x, 10), replay.start("sea", 1, lambda: True)]
    when = {}
    for clock in range(2, 40):
        for i, job in enumerate(again):
            if i not in when and (out := replay.take(job, clock)) is not None:
                when[i] = (clock, out.result)
    assert when == {0: (2, 10), 1: (7, True)}
    unlogged = replay.start("sea", 5, lambda: 1)  # the record never installed it
    assert all(replay.take(unlogged, c) is None for c in range(5, 100))
