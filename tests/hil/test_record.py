"""The Rerun recording: read back, and rotated into files of bounded size on request."""

from __future__ import annotations

import time
from pathlib import Path

import pytest
import rerun.chunk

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
    assert rows["/estimate/freq_hz"] == 1  # no estimate: its styling only, no samples


def _blueprint(path: Path) -> tuple[str, dict[tuple[str, str], str]]:
    """(default timeline, {(view class, origin): name}) of the blueprint stored in ``path``."""
    reader = rerun.chunk.RrdReader(path)
    (bp,) = reader.blueprints()
    timeline = ""
    views: dict[tuple[str, str], str] = {}
    for chunk in reader.stream(store=bp):
        rb = chunk.to_record_batch()
        cols = {f.name: rb.column(i) for i, f in enumerate(rb.schema) if "time" not in str(f.type)}
        if chunk.entity_path == "/time_panel":
            timeline = cols["TimePanelBlueprint:timeline"].to_pylist()[0][0]
        elif "ViewBlueprint:class_identifier" in cols:
            kind = cols["ViewBlueprint:class_identifier"].to_pylist()[0][0]
            origin = cols["ViewBlueprint:space_origin"].to_pylist()[0][0]
            views[(kind, origin)] = cols["ViewBlueprint:display_name"].to_pylist()[0][0]
    return timeline, views


def test_the_recording_opens_on_vehicle_time_with_control_and_traffic_views(
    tmp_path: Path,
) -> None:
    path = tmp_path / "bp.rrd"
    rec = Recorder("rrd", str(path))
    for k in range(50):
        rec.tick(k * 1.0, -0.3, -0.29, 0.001, 1 if k < 25 else 3, 0.05, 0.5)
        rec.frame(k * 1.0, "PITCH_STATE", {"pitch_rad": -0.3, "seq": float(k)})
    rec.counters(10.0, {"can/bad_crc": 2})
    rec.close()
    timeline, views = _blueprint(path)
    assert timeline == "sim_time"  # the loop's time, not the wall clock
    for key in (
        ("TimeSeries", "/pitch"),
        ("TimeSeries", "/command"),
        ("TimeSeries", "/estimate/freq_hz"),  # frequency and amplitude apart
        ("TimeSeries", "/estimate/amp_deg"),
        ("StateTimeline", "/mode"),  # named modes, not a number 0-3
        ("2D", "/design"),
        ("TextLog", "/events"),
        ("Dataframe", "/can"),  # the traffic: CAN frames with their signals
        ("TextLog", "/mavlink/in"),
        ("TextLog", "/mavlink/out"),
        ("TimeSeries", "/traffic/rate_hz"),
        ("TimeSeries", "/traffic/drops"),
    ):
        assert key in views, (key, sorted(views))
    _, rows = _read(path)
    assert rows["/mode"] == 1 + 2  # its styling, then one row per change (PID, ADAPTIVE_RS)
    assert rows["/can/PITCH_STATE"] == 50  # one row a frame, every signal a column
    assert rows["/traffic/rate_hz/PITCH_STATE"] >= 40  # once a second of loop time
    assert rows["/traffic/drops/can/bad_crc"] == 1


def test_a_file_is_flushed_on_loop_time_whatever_the_wall_clock(tmp_path: Path) -> None:
    """Ticks logged far faster than real time (a lockstep soak) reach the file every
    FLUSH_LOOP_S of loop time: Rerun's batcher, which flushes on wall time, would otherwise
    hold them all in native memory until its next 10 s of wall time."""
    from hil.record import FLUSH_LOOP_S

    path = tmp_path / "fast.rrd"
    rec = Recorder("rrd", str(path))
    n = int(6 * FLUSH_LOOP_S / 0.1)  # a minute of loop time, logged in well under a second
    for k in range(n):
        rec.tick(k * 0.1, -0.3, -0.3, 0.001, 3, 0.05, 0.5)
    rec.wait_for(lambda: rec.stats.logged >= n, 5.0)  # the consumer thread drains the queue
    assert rec.stats.logged == n
    # read while the recording is still open: the loop-time flushes put the ticks there
    # (all but the last FLUSH_LOOP_S), long before the batcher's 10 s of wall time
    rows = sum(
        c.num_rows
        for c in rerun.chunk.RrdReader(path).stream()
        if c.entity_path == "/pitch/measured"
    )
    rec.close()
    assert rows >= n - FLUSH_LOOP_S / 0.1 - 10, (rows, n)


def test_on_simulated_time_a_full_queue_waits_and_loses_nothing(tmp_path: Path) -> None:
    """A lockstep run outruns the writer: with ``block_s`` a put waits for room, so every
    tick is in the file; in real time (``block_s`` 0) the same flood is dropped and counted."""
    n = 3000
    counts = {}
    for block_s in (0.0, 1.0):
        path = tmp_path / f"b{block_s}.rrd"
        rec = Recorder("rrd", str(path), maxsize=64, block_s=block_s)
        for k in range(n):
            rec.tick(k * 0.1, -0.3, -0.3, 0.001, 3, 0.05, 0.5)
        rec.close()
        _, rows = _read(path)
        counts[block_s] = (rec.stats.dropped, rows["/pitch/measured"] - 1)
    assert counts[1.0] == (0, n)
    dropped, logged = counts[0.0]
    assert dropped > 0 and dropped + logged == n


@pytest.mark.wallclock
def test_a_stuck_writer_costs_the_loop_one_bounded_wait(tmp_path: Path) -> None:
    """When the writer is stuck (a disk that blocks), the first put that finds the queue
    full waits ``block_s`` and gives up; later puts drop at once until the writer has logged
    a batch again, then waiting resumes."""
    import threading

    gate = threading.Event()
    rec = Recorder("rrd", str(tmp_path / "stuck.rrd"), maxsize=16, block_s=0.2)
    real = rec._log_batch

    def stuck(batch: list) -> None:  # type: ignore[type-arg]
        gate.wait(10.0)
        real(batch)

    rec._log_batch = stuck  # type: ignore[method-assign]
    t0 = time.monotonic()
    for k in range(200):
        rec.tick(k * 0.1, -0.3, -0.3, 0.001, 3, 0.05, 0.5)
    waited = time.monotonic() - t0
    assert rec.stats.stalls == 1
    assert rec.stats.dropped >= 200 - 2 * 16 - 2
    assert waited < 0.2 * 5  # one wait, not one per put (200 x 0.2 s)
    gate.set()  # the writer comes back: the queue drains, and puts wait again
    rec.wait_for(lambda: rec.q.qsize() == 0, 5.0)
    dropped = rec.stats.dropped
    for k in range(200, 400):
        rec.tick(k * 0.1, -0.3, -0.3, 0.001, 3, 0.05, 0.5)
    rec.close()
    assert rec.stats.dropped == dropped  # nothing more lost once it drained


def test_block_s_is_checked() -> None:
    for bad in (-1.0, float("nan"), float("inf"), 61.0):
        with pytest.raises(ValueError, match="block_s"):
            Recorder("rrd", "/nonexistent/never.rrd", block_s=bad)


def test_the_writer_takes_a_few_records_at_a_time_so_room_comes_back_while_it_logs(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The writer took up to 256 records from the queue before logging them (0.3-0.5 ms
    each): a full queue stayed full for 0.1 s and more, longer than the soak's put waits,
    and the soak dropped a third of its events. It takes WRITER_BATCH at a time."""
    import threading

    from hil import record

    sizes: list[int] = []
    held = threading.Event()
    first = threading.Event()
    log_batch = Recorder._log_batch

    def counting(self: Recorder, batch: list[record.Record]) -> None:
        sizes.append(len(batch))
        if len(sizes) == 1:
            first.set()
            held.wait(timeout=30.0)  # hold the writer while the queue fills behind it
        log_batch(self, batch)

    monkeypatch.setattr(Recorder, "_log_batch", counting)
    rec = Recorder("rrd", str(tmp_path / "batches.rrd"), maxsize=4096)
    rec.tick(0.0, -0.3, -0.3, 0.001, 3, 0.05, 0.5)
    assert first.wait(timeout=30.0)
    for k in range(1, 301):
        rec.tick(k * 0.1, -0.3, -0.3, 0.001, 3, 0.05, 0.5)
    held.set()
    rec.close()
    assert sum(sizes) == 301 and rec.stats.dropped == 0
    assert max(sizes) <= record.WRITER_BATCH < 64, sizes
