"""The vehicle's log server on simulated time: the listing in time order (none: one
empty LOG_ENTRY), every request field checked (a bad or foreign request counted and
dropped, nothing sent), one transfer at a time, the byte budget held, the end of a log
said as MAVProxy expects; and a lockstep loop's commands unchanged, to the bit, while
a log is downloaded beside it."""

from __future__ import annotations

import shutil
import threading
from pathlib import Path
from typing import Any

import pytest
from pymavlink.dialects.v20 import common as mavlink

from hil.ground.mav import MavLink
from hil.onboard import tickrecord
from hil.onboard.groundlink import GroundLink, ParamStore, Telemetry
from tests.helpers.mav import SimClock, packed
from tests.helpers.runs import make_run

GCS = (255, 190)


class Server:
    """A ground link on simulated time that nobody listens to, serving ``root``."""

    def __init__(self, root: Path | None, *, rate_bytes_s: float = 20_000.0) -> None:
        self.clock = SimClock()
        self.link = MavLink("udpin:127.0.0.1:0")
        self.out: list[Any] = []
        self.link.on_message = lambda way, m: self.out.append(m) if way == "out" else None
        logs = {"root": root, "required": tickrecord.RUN_FILES, "rate_bytes_s": rate_bytes_s}
        self.gl = GroundLink(
            self.link,
            request_mode=lambda m: (True, ""),
            params=ParamStore(),
            telemetry=Telemetry,
            clock=self.clock,
            logs=logs,
        )

    def send(self, msg: Any, src: tuple[int, int] = GCS) -> None:
        for m in self.link.receive_datagram(packed(msg, src=src)):
            self.gl.handle(m)

    def run(self, seconds: float, step_s: float = 0.02) -> list[Any]:
        """Service for ``seconds`` of simulated time; the LOG_* messages sent."""
        start = len(self.out)
        for _ in range(round(seconds / step_s)):
            self.clock.t_s += step_s
            self.gl.logs.service()
        return [m for m in self.out[start:] if m.get_type().startswith("LOG_")]

    def close(self) -> None:
        self.link.close()


@pytest.fixture
def runs(tmp_path: Path) -> Path:
    root = tmp_path / "runs"
    make_run(root, "second", t_s=1_800_000_500, ticks_bytes=20_000)
    make_run(root, "first", t_s=1_800_000_100, ticks_bytes=3_000)
    return root


def req_list(start: int = 0, end: int = 0xFFFF, target: tuple[int, int] = (1, 1)) -> Any:
    return mavlink.MAVLink_log_request_list_message(*target, start, end)


def req_data(log_id: int, ofs: int, count: int, target: tuple[int, int] = (1, 1)) -> Any:
    return mavlink.MAVLink_log_request_data_message(*target, log_id, ofs, count)


def test_the_listing_is_in_time_order_and_an_empty_one_says_so(runs: Path) -> None:
    srv = Server(runs)
    try:
        srv.send(req_list())
        entries = srv.run(1.0)
        assert [(e.id, e.num_logs, e.last_log_num) for e in entries] == [(1, 2, 2), (2, 2, 2)]
        assert [e.time_utc for e in entries] == [1_800_000_100, 1_800_000_500]
        assert entries[0].size < entries[1].size and all(e.size % 512 == 0 for e in entries)
        srv.send(req_list(2, 2))
        assert [e.id for e in srv.run(1.0)] == [2]
    finally:
        srv.close()
    empty = Server(None)
    try:
        empty.send(req_list())
        [e] = empty.run(1.0)
        assert (e.id, e.num_logs, e.size) == (0, 0, 0)
    finally:
        empty.close()


def _fetch(srv: Server, log_id: int, size: int, seconds: float = 20.0) -> bytes:
    srv.send(req_data(log_id, 0, 0xFFFFFFFF))
    data = bytearray(size)
    got = [m for m in srv.run(seconds) if m.get_type() == "LOG_DATA"]
    for m in got:
        data[m.ofs : m.ofs + m.count] = bytes(m.data[: m.count])
    assert sum(m.count for m in got) == size
    return bytes(data)


def test_a_whole_log_comes_in_90_byte_chunks_and_ends_as_mavproxy_expects(runs: Path) -> None:
    srv = Server(runs)
    try:
        srv.send(req_list())
        sizes = {e.id: e.size for e in srv.run(1.0)}
        srv.send(req_data(1, 0, 0xFFFFFFFF))
        chunks = [m for m in srv.run(10.0) if m.get_type() == "LOG_DATA"]
        assert [m.ofs for m in chunks] == list(range(0, sizes[1], 90))
        assert all(m.count == 90 for m in chunks[:-1]) and 0 < chunks[-1].count < 90
        # a range ending on a whole chunk at the log's end: one empty LOG_DATA after it
        end = sizes[1] - sizes[1] % 90
        srv.send(req_data(1, end - 180, 0xFFFFFFFF))
        tail = srv.run(1.0)
        assert [(m.ofs, m.count) for m in tail] == [
            (end - 180, 90), (end - 90, 90), (end, sizes[1] - end)
        ]  # fmt: skip
        srv.send(req_data(1, sizes[1] + 1000, 10))  # past the end: one empty LOG_DATA
        assert [(m.ofs, m.count) for m in srv.run(1.0)] == [(sizes[1], 0)]
    finally:
        srv.close()


@pytest.mark.parametrize(
    ("msg", "counter"),
    [
        (req_data(0, 0, 90), "log_request_refused"),  # ids are 1..N
        (req_data(3, 0, 90), "log_request_refused"),  # past the listing
        (req_data(1, 0, 0), "log_request_refused"),  # nothing asked
        (req_data(1, 0, 90, target=(7, 1)), "not_for_us"),  # another vehicle's
        (req_data(1, 0, 90, target=(1, 5)), "not_for_us"),  # another component's
        (req_list(5, 9), "log_request_refused"),  # no such ids
        (mavlink.MAVLink_log_erase_message(1, 1), "log_erase_refused"),
    ],
)
def test_a_bad_or_foreign_request_is_counted_and_dropped(
    runs: Path, msg: Any, counter: str
) -> None:
    srv = Server(runs)
    try:
        srv.send(msg)
        assert srv.run(1.0) == []
        assert srv.gl.counts[counter] == 1
        assert sorted(p.name for p in runs.iterdir()) == ["first", "second"]  # nothing erased
    finally:
        srv.close()


def test_fields_no_wire_can_carry_are_refused_too(runs: Path) -> None:
    srv = Server(runs)
    try:
        for bad in (
            req_data(1, -1, 90), req_data(1, 0, 2**32), req_data(1, 1.5, 90),  # type: ignore[arg-type]
            req_data(True, 0, 90), req_list(-1, 4), req_list(0, float("nan")),  # type: ignore[arg-type]
        ):  # fmt: skip
            srv.gl.logs.handle(bad)  # as a message built in-process would arrive
        assert srv.run(1.0) == []
        assert srv.gl.counts["log_request_refused"] == 6
    finally:
        srv.close()


def test_one_transfer_at_a_time_and_a_second_station_waits(runs: Path) -> None:
    srv = Server(runs)
    try:
        srv.send(req_data(2, 0, 0xFFFFFFFF))
        srv.run(0.1)
        srv.send(req_data(1, 0, 0xFFFFFFFF), src=(254, 190))  # another ground station
        assert srv.gl.counts["log_busy"] == 1
        got = srv.run(2.0)
        assert {m.id for m in got} == {2}
        srv.send(mavlink.MAVLink_log_request_end_message(1, 1))  # the first one is done
        srv.send(req_data(1, 0, 180), src=(254, 190))
        assert [(m.id, m.ofs) for m in srv.run(1.0)] == [(1, 0), (1, 90)]
    finally:
        srv.close()


@pytest.mark.parametrize("rate", [1_000.0, 20_000.0])
def test_the_byte_budget_holds_on_simulated_time(runs: Path, rate: float) -> None:
    srv = Server(runs, rate_bytes_s=rate)
    try:
        srv.send(req_data(2, 0, 0xFFFFFFFF))
        sent0 = srv.link.bytes_sent
        got = srv.run(4.0)
        sent = srv.link.bytes_sent - sent0
        burst = max(rate * srv.gl.logs.BURST_S, 280.0)
        assert got and sent <= rate * 4.0 + burst + 200  # one packet's slack
        assert sent >= rate * 4.0 * 0.9 or srv.gl.logs.ofs >= srv.gl.logs.end  # and uses it
    finally:
        srv.close()


def test_hashing_and_reading_are_bounded_steps(runs: Path) -> None:
    srv = Server(runs, rate_bytes_s=10_000_000.0)
    srv.gl.logs.HASH_STEP_BYTES = 4096  # the step a service may hash
    try:
        srv.send(req_data(2, 0, 0xFFFFFFFF))
        srv.run(0.02, step_s=0.02)  # one service: 4096 of some 20,000 bytes hashed
        assert not [m for m in srv.out if m.get_type() == "LOG_DATA"]
        srv.run(0.2, step_s=0.02)
        assert [m for m in srv.out if m.get_type() == "LOG_DATA"]
    finally:
        srv.close()


def _lockstep_run(root: Path, tmp: Path, *, download: bool, ticks: int) -> tuple[list[Any], Any]:
    """A lockstep loop writing its tick record under ``root``, fetching log 1 beside it
    (``download``) while it runs at least ``ticks`` ticks: (the records, what came)."""
    from hil.ground import logclient
    from tests.helpers.loop import Rig

    (root / "now").mkdir()
    rig = Rig(run_dir=root / "now", mavlink={"logs_dir": str(root)})
    got: dict[str, Any] = {}
    try:
        rig.loop.run(ticks=10)

        def operator() -> None:
            got["fetch"] = logclient.fetch(rig.gcs, 1, tmp / "got", timeout_s=30.0)

        op = threading.Thread(target=operator, daemon=True)
        if download:
            op.start()
        while op.is_alive() or rig.loop.stats.ticks < ticks:
            rig.loop.run(ticks=5)
            if download:  # the operator's thread gets the wall clock between bursts
                op.join(timeout=0.002)
        got["served"] = rig.loop.ground.logs.bytes_served if rig.loop.ground else 0
        got["stats"] = rig.loop.stats
    finally:
        rig.close()
    return tickrecord.read(root / "now" / "ticks").records, got


def test_a_download_beside_a_lockstep_loop_changes_no_command(tmp_path: Path) -> None:
    root = tmp_path / "runs"
    make_run(root, "old", ticks_bytes=600_000)  # some 30 s of the budget, 300 ticks
    with_dl, got = _lockstep_run(root, tmp_path, download=True, ticks=400)
    assert got["fetch"][0]["run"] == "old" and got["served"] >= 600_000
    assert (tmp_path / "got" / "ticks").read_bytes() == (root / "old" / "ticks").read_bytes()
    shutil.rmtree(root / "now")
    without, _ = _lockstep_run(root, tmp_path, download=False, ticks=len(with_dl))
    assert len(without) >= len(with_dl) >= 400
    assert got["stats"].missed_ticks == 0 and got["stats"].stale_samples == 0
    for a, b in zip(with_dl, without, strict=False):  # every tick's command and state
        assert (a["k"], a["u"], a["mode"], a["h"]) == (b["k"], b["u"], b["mode"], b["h"])
