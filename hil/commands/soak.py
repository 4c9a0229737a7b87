"""``hil soak``: simulated hours of the onboard process, with faults, operators and bad input.

The board simulator and the onboard loop run in lockstep on a ``virtual`` bus at
Ts = 0.1 s (the vehicle's rate), the ground link on loopback. A seeded schedule
injects the simulator's faults (each for a while, then cleared), mode requests,
parameter writes (valid and not), random CAN frames and random MAVLink
datagrams. Printed and written as JSON: the cycles, the faults, the exceptions
that escaped anything (must be 0), missed ticks, the process's memory at start
and end and its growth per simulated hour (over the whole run, and over its second
half, when the statistics' rings have filled; and the RSS once a simulated hour), and
Es over clean stretches per mode.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import math
import os
import random
import socket
import threading
import time
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import can
import numpy as np
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

from hil.bus import unique_virtual_channel
from hil.commands.common import (
    check_output_file,
    console,
    jsonable,
    make_output_dir,
    write_json,
)
from hil.config import load
from hil.onboard.build import build_loop
from hil.onboard.supervisor import Mode
from hil.record import Recorder
from plant_sim.board import BoardConfig, BoardCore, BoardNode
from protocols.codec import FAULT_EFFECTS, FAULTS, SILENT_SENSOR_FAULTS

TS_S = 0.1
#: A clean stretch: one mode, no fault, for at least this long (s of loop time).
CLEAN_MIN_S = 120.0
#: ...and settled: a row is clean only this long after any event (a fault set or
#: cleared, an accepted mode request or PARAM_SET such as a reference change, the
#: reference's ramp until it arrives).
SETTLE_S = 60.0
#: The soak fails when any mode but FAILSAFE has a clean stretch above this (deg).
ES_BOUND_DEG = 3.0
#: Faults the soak injects, each for a while: every simulator fault but ``bus_off``
#: runs open-ended until cleared; bus_off is given a duration (the kernel's restart-ms).
SOAK_FAULTS = tuple(FAULTS)
#: Faults under which the board sends no usable sample (or hears nothing): each period
#: then costs the lockstep's full wait, so while one is on the soak waits less (a silent
#: board is known sooner) and looks at the schedule more often. Wall time only: the
#: loop's and the board's periods are unchanged.
SILENT_FAULTS = frozenset({"pitch_off", "pitch_garbage", "pitch_intermittent", "bus_off"})
#: (loop's wait for a sample, board's wait for a setpoint), wall s: normally, and while
#: the board is silent.
WAITS_S = {False: (0.05, 0.2), True: (0.01, 0.01)}
#: How long a recording put waits for the writer's room on the soak's simulated time (s):
#: below the board's lockstep timeout (WAITS_S), above a writer's batch (hil.record)
RECORD_BLOCK_S = 0.15
#: The stated time (s, at Ts = 0.1 s) from a silent sensor fault's start to FAILSAFE
#: (docs/operations.md, "Silent sensor faults"); for a frozen value the soak, as an
#: operator would, asks for a manoeuvre (the reference 3 deg on) when it begins, since a
#: frozen value is seen once the vehicle turns.
SILENT_BOUNDS_S = {"silent_frozen": 5.0, "silent_bias": 1.0, "silent_drift": 20.0}
#: A sensor-check trip this long after every fault has cleared is a false trip (s): the
#: clearing itself (a bias removed, a drift reset) is a real jump of the reading.
FAULT_QUIET_S = 30.0


def rss_mb() -> float:
    """The process's resident memory (MB), from /proc."""
    try:
        pages = int(Path("/proc/self/statm").read_text().split()[1])
    except (OSError, ValueError, IndexError):
        return math.nan
    return pages * os.sysconf("SC_PAGE_SIZE") / 1e6


@dataclasses.dataclass
class Schedule:
    """What happens when, drawn from one seed."""

    rng: random.Random
    fault_every_s: float = 600.0
    mode_every_s: float = 120.0
    param_every_s: float = 120.0
    junk_every_s: float = 5.0

    def next_after(self, t_s: float, mean_s: float) -> float:
        return t_s + self.rng.expovariate(1.0 / mean_s)


class Soak:
    """One soak run; :meth:`run` returns the JSON document."""

    def __init__(
        self,
        *,
        hours: float,
        seed: int,
        record: str | None,
        tamper: Any = None,
        schedule: dict[str, float] | None = None,
        out: Path | None = None,
    ) -> None:
        self.hours = hours
        #: the run folder (config, parameters, state at start, tick record, summary), or None
        self.out = out
        self.seed = seed
        self.rng = random.Random(seed)
        self.sched = Schedule(self.rng, **(schedule or {}))
        #: a test's hook, called with the loop after the warm-up (e.g. to set a
        #: destabilising gain on the controller object, past the parameter checks)
        self.tamper = tamper
        self._last_event_s = -math.inf
        self.exceptions: list[str] = []
        self.faults: dict[str, int] = {}
        self.requests = {"mode": 0, "mode_accepted": 0, "param": 0, "param_accepted": 0}
        self.junk = {"can_frames": 0, "mavlink_datagrams": 0}
        self.record = record
        self._recorder: Recorder | None = None
        self._rows: list[tuple[float, int, bool, float]] = []  # t, mode, clean, |e| (sampled)
        self._rss: list[tuple[float, float]] = []  # (loop s, MB): one a simulated hour
        #: silent faults injected while a controller mode was in force, not yet judged:
        #: (name, start s); and the judged ones' detection times and the late ones
        self._silent_open: list[tuple[str, float]] = []
        self.silent: dict[str, Any] = {"judged": 0, "detect_s": {}, "late": []}
        #: FAILSAFEs the sensor check entered from a controller mode with no fault on, nor
        #: for FAULT_QUIET_S before: false trips (its re-trips in FAILSAFE change nothing)
        self.sensor_false_trips = 0
        self._trip_seen_s = -math.inf  # the time of the last sensor FAILSAFE event counted
        self._fault_last_s = -math.inf

    def run(self, progress: Any = None) -> dict[str, Any]:
        cfg = load(None)
        cfg = dataclasses.replace(
            cfg,
            loop=dataclasses.replace(cfg.loop, period_s=TS_S, clock="lockstep"),
        )
        channel = unique_virtual_channel("soak")
        tone = math.radians(1.0)
        with contextlib.ExitStack() as stack:
            board_bus = can.Bus(interface="virtual", channel=channel)
            stack.callback(board_bus.shutdown)
            ctrl_bus = can.Bus(interface="virtual", channel=channel)
            stack.callback(ctrl_bus.shutdown)
            junk_bus = can.Bus(interface="virtual", channel=channel)
            stack.callback(junk_bus.shutdown)
            core = BoardCore(
                cfg.glider,
                BoardConfig(period_s=TS_S, watchdog_s=0.5, noise_deg=0.005, seed=self.seed),
                disturbance=lambda t: tone * math.cos(2 * math.pi * 0.05 * t),
            )
            # both sides in this process: a silent side is known within tens of ms
            node = BoardNode(board_bus, core, clock="lockstep", lockstep_timeout_s=0.2)
            recorder = None
            if self.record:
                # lockstep: a put may wait for the writer (inside the board's 0.2 s, so
                # the board never takes the wait for a silent controller), so the file
                # holds the whole run; a writer stuck past it costs drops, counted
                recorder = Recorder("rrd", self.record, block_s=RECORD_BLOCK_S)
                stack.callback(recorder.close)
            self._recorder = recorder
            loop = build_loop(
                cfg, ctrl_bus, recorder=recorder, mav_url="udpout:127.0.0.1:9", run_dir=self.out
            )
            if loop.ground is not None:
                stack.callback(loop.ground.link.close)
            stack.callback(loop.shutdown)
            loop.sup.auto_mode = Mode.ADAPTIVE_RS
            loop.lockstep_wait_s, node.lockstep_timeout_s = WAITS_S[False]
            done = threading.Event()

            def board() -> None:
                while not done.is_set():
                    try:
                        node.step_lockstep()
                    except Exception as exc:  # counted: the soak must show none
                        self.exceptions.append(f"board: {type(exc).__name__}: {exc}")

            thread = threading.Thread(target=board, daemon=True, name="board")
            thread.start()

            def stop_board() -> None:
                done.set()
                node.stop_requested = True
                thread.join(timeout=15.0)

            stack.callback(stop_board)
            junk_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            stack.callback(junk_sock.close)
            return self._drive(loop, node, junk_bus, junk_sock, progress)
        raise AssertionError("unreachable")  # pragma: no cover

    def _drive(
        self, loop: Any, node: BoardNode, junk_bus: can.BusABC, sock: socket.socket, progress: Any
    ) -> dict[str, Any]:
        core = node.core
        end_s = self.hours * 3600.0
        s = self.sched
        next_fault = s.next_after(0.0, s.fault_every_s)
        next_mode = s.next_after(0.0, s.mode_every_s)
        next_param = s.next_after(0.0, s.param_every_s)
        next_junk = s.next_after(0.0, s.junk_every_s)
        fault_until: dict[str, float] = {}
        port = loop.ground.link.local_port if loop.ground is not None else 0
        loop.run(ticks=200)  # warm up before the first memory reading
        if self.tamper is not None:
            self.tamper(loop)
        rss0 = rss_mb()
        self._rss.append((loop.t_s, rss0))
        half: tuple[float, float] | None = None  # (loop s, MB) at half the run
        t_wall = time.perf_counter()
        while loop.t_s < end_s - 1e-9:
            silent = bool(SILENT_FAULTS.intersection(core.faults))
            loop.lockstep_wait_s, node.lockstep_timeout_s = WAITS_S[silent]
            # ticks between schedule checks: a minute of loop time; 5 s while the board
            # is silent, so the short waits end soon after the fault does
            chunk = 50 if silent else 600
            if self._silent_open:  # a silent sensor fault is being judged: look often
                chunk = 5
            try:
                loop.run(ticks=chunk)
            except Exception as exc:
                self.exceptions.append(f"loop: {type(exc).__name__}: {exc}")
            while junk_bus.recv(timeout=0.0) is not None:  # it hears the whole bus: drain
                pass
            t = loop.t_s
            if t - self._rss[-1][0] >= 3600.0 - 1e-6:
                self._rss.append((t, rss_mb()))
            if half is None and t >= 0.5 * end_s:
                half = (t, rss_mb())
            self._judge_silent(loop, t)
            self._count_false_trips(loop, t - chunk * TS_S, bool(core.faults))
            # an operator's step is an event until its ramp (PITCH_REF_RATE) arrives
            self._last_event_s = max(self._last_event_s, loop.sup.reference_moved_t_s)
            clean = not core.faults and t - self._last_event_s >= SETTLE_S - 1e-6
            tm = loop.snapshot()
            self._rows.append((t, tm.mode, clean, abs(core.true_pitch() - loop.sup.reference_rad)))
            for name, until in list(fault_until.items()):
                if t >= until:
                    core.set_fault(name, False)
                    del fault_until[name]
                    self._fault_last_s = t
                    self._last_event_s = t
            if t >= next_fault:
                name = self.rng.choice(SOAK_FAULTS)
                default = FAULT_EFFECTS[name][1]
                span = self.rng.uniform(10.0, 120.0)
                param = span if name == "bus_off" else default
                if name in SILENT_SENSOR_FAULTS:
                    span = max(span, 2 * SILENT_BOUNDS_S[name])  # long enough to be judged
                    if tm.mode != int(Mode.FAILSAFE):
                        self._silent_open.append((name, t))
                        if name == "silent_frozen":
                            ref = loop.sup.reference_rad + math.radians(3.0)
                            with contextlib.suppress(ValueError):  # a refusal: no manoeuvre
                                loop.sup.set_operator_reference(
                                    ref if ref < math.radians(40.0) else ref - math.radians(6.0)
                                )
                core.set_fault(name, True, param)
                if name != "bus_off":
                    fault_until[name] = t + span
                self.faults[name] = self.faults.get(name, 0) + 1
                self._last_event_s = t
                next_fault = s.next_after(t, s.fault_every_s)
            if t >= next_mode:
                # an operator: mostly back to a controller after a failsafe; sometimes
                # FAILSAFE, sometimes a mode that does not exist
                mode = self.rng.choice([1, 2, 3, 3, 3, 1, 0, 7])
                ok, _ = loop.request_mode(mode)
                self.requests["mode"] += 1
                self.requests["mode_accepted"] += int(ok)
                if ok:
                    self._last_event_s = t
                next_mode = s.next_after(t, s.mode_every_s)
            if t >= next_param:
                if self._param(loop):
                    self._last_event_s = t
                next_param = s.next_after(t, s.param_every_s)
            while t >= next_junk:
                self._junk(junk_bus, sock, port)
                next_junk = s.next_after(next_junk, s.junk_every_s)
            if progress is not None:
                progress(min(t, end_s), end_s)
        return self._report(loop, rss0, half, time.perf_counter() - t_wall)

    def _count_false_trips(self, loop: Any, chunk_start_s: float, faulty: bool) -> None:
        """FAILSAFEs entered by the sensor check in a stretch with no fault on, nor for
        FAULT_QUIET_S before it, are false trips (the soak shows 0). A re-trip while the
        vehicle is already in FAILSAFE is not one: it sends nothing and moves nothing (the
        check re-arms so that a fault that persists trips again once a mode is resumed)."""
        times = sensor_failsafes(loop.sup.events, self._trip_seen_s)
        new = len(times)
        self._trip_seen_s = max(times, default=self._trip_seen_s)
        if faulty:
            self._fault_last_s = loop.t_s
        elif new and chunk_start_s > self._fault_last_s + FAULT_QUIET_S:
            self.sensor_false_trips += new

    def _judge_silent(self, loop: Any, t: float) -> None:
        """A silent sensor fault started in a controller mode must end in FAILSAFE within
        its stated time: the first FAILSAFE event after its start, or late."""
        still: list[tuple[str, float]] = []
        for name, t0 in self._silent_open:
            bound = SILENT_BOUNDS_S[name]
            hit = next(
                (e.t_s for e in loop.sup.events if e.t_s >= t0 - 1e-9 and "FAILSAFE" in e.text),
                None,
            )
            if hit is None and t - t0 <= bound + 1e-6:
                still.append((name, t0))
                continue
            self.silent["judged"] += 1
            took = None if hit is None else round(hit - t0, 3)
            worst = self.silent["detect_s"].get(name)
            if took is not None and (worst is None or took > worst):
                self.silent["detect_s"][name] = took
            if took is None or took > bound + 1e-6:
                self.silent["late"].append({"fault": name, "t_s": round(t0, 1), "took_s": took})
        self._silent_open = still

    def _param(self, loop: Any) -> bool:
        """One PARAM_SET, valid or not; whether it was accepted."""
        p = self.rng.choice(loop.params.params)
        if p.name == "SIM_FAULT":
            return False
        span = p.hi - p.lo
        value = self.rng.choice(
            [p.value, p.lo + self.rng.random() * span, p.hi + span, math.nan, math.inf, -1e9]
        )
        ok, _ = loop.params.set(p.name, value)
        self.requests["param"] += 1
        self.requests["param_accepted"] += int(ok)
        return bool(ok)

    def _junk(self, bus: can.BusABC, sock: socket.socket, port: int) -> None:
        rng = self.rng
        arb = rng.choice([0x100, 0x110, 0x080, 0x701, rng.randrange(0x800)])
        data = bytes(rng.randrange(256) for _ in range(rng.randrange(9)))
        with contextlib.suppress(can.CanError):
            bus.send(can.Message(arbitration_id=arb, data=data, is_extended_id=False))
        self.junk["can_frames"] += 1
        if port:
            junk = bytes(rng.randrange(256) for _ in range(rng.randrange(1, 280)))
            with contextlib.suppress(OSError):
                sock.sendto(b"\xfd" + junk, ("127.0.0.1", port))
            self.junk["mavlink_datagrams"] += 1

    def _es_by_mode(self) -> dict[str, dict[str, float | int]]:
        """Es over clean stretches (one mode, no fault, SETTLE_S after any event,
        >= CLEAN_MIN_S): the max |e| over
        each stretch's second half; per mode, the stretches' median and max."""
        out: dict[str, list[float]] = {}
        rows = self._rows
        i = 0
        while i < len(rows):
            if not rows[i][2]:  # a stretch starts at a clean row (not at the event before it)
                i += 1
                continue
            j = i
            while j + 1 < len(rows) and rows[j + 1][1] == rows[i][1] and rows[j + 1][2]:
                j += 1
            if rows[j][0] - rows[i][0] >= CLEAN_MIN_S:
                half = rows[i][0] + 0.5 * (rows[j][0] - rows[i][0])
                errs = [r[3] for r in rows[i : j + 1] if r[0] >= half]
                out.setdefault(Mode(rows[i][1]).name, []).append(math.degrees(max(errs)))
            i = j + 1
        return {
            m: {"stretches": len(v), "median": float(np.median(v)), "max": float(np.max(v))}
            for m, v in out.items()
        }

    def _report(
        self, loop: Any, rss0: float, half: tuple[float, float] | None, wall_s: float
    ) -> dict[str, Any]:
        rss1 = rss_mb()
        late = None  # growth over the second half: the rings have filled by then
        if half is not None and loop.t_s - half[0] > 60.0:
            late = (rss1 - half[1]) / ((loop.t_s - half[0]) / 3600.0)
        hours = loop.t_s / 3600.0
        ground = loop.ground
        escaped = list(self.exceptions)
        if loop.stats.tick_errors:
            escaped.append(f"loop ticks: {loop.stats.tick_errors} raised")
        if ground is not None and ground.counts["handler_error"]:
            escaped.append(f"MAVLink handlers: {ground.counts['handler_error']} raised")
        if loop.ground_errors:
            escaped.append(f"MAVLink thread: {loop.ground_errors} errors")
        return {
            "hours": hours,
            "seed": self.seed,
            "cycles": loop.stats.ticks,
            "samples": loop.stats.samples,
            "faults": dict(sorted(self.faults.items())),
            "faults_total": sum(self.faults.values()),
            "requests": self.requests,
            "junk": self.junk,
            "exceptions": len(escaped),
            "exception_messages": escaped[:20],
            "missed_ticks": loop.stats.missed_ticks,
            "health_trips": loop.sup.health_trips,
            "sensor_trips": loop.sup.sensor_trips,
            "sensor_false_trips": self.sensor_false_trips,
            "silent_faults": {
                "judged": self.silent["judged"],
                "bounds_s": SILENT_BOUNDS_S,
                "detect_s_max": self.silent["detect_s"],
                "late": self.silent["late"][:20],
                "late_count": len(self.silent["late"]),
            },
            "can_drops": dict(loop.link.decoder.drops),
            "mavlink_drops": dict(ground.link.drops) if ground is not None else {},
            "rss_start_mb": rss0,
            "rss_end_mb": rss1,
            "rss_growth_mb_per_h": (rss1 - rss0) / hours if hours > 0 else None,
            "rss_growth_mb_per_h_second_half": late,
            "rss_mb_by_hour": [round(mb, 2) for _, mb in self._rss] + [round(rss1, 2)],
            "recording": self.record,
            "recording_stats": (
                dataclasses.asdict(self._recorder.stats) if self._recorder is not None else None
            ),
            "es_deg_by_mode": (es := self._es_by_mode()),
            "es_bound_deg": ES_BOUND_DEG,
            "es_over_bound": sorted(
                m for m, v in es.items() if m != "FAILSAFE" and v["max"] > ES_BOUND_DEG
            ),
            "wall_s": wall_s,
        }


def main(args: argparse.Namespace) -> int:
    check_output_file(args.json, "--json")
    check_output_file(args.record, "--record")
    out = None if args.out is None else make_output_dir(args.out, "--out")
    soak = Soak(hours=args.hours, seed=args.seed, record=args.record, out=out)
    with Progress(
        TextColumn("soak (simulated h)"), BarColumn(), TimeElapsedColumn(),
        console=console, transient=True,
    ) as prog:  # fmt: skip
        task = prog.add_task("soak", total=args.hours * 3600.0)
        doc = soak.run(progress=lambda t, total: prog.update(task, completed=t))
    doc = jsonable(doc)
    c = console
    c.print(
        f"hil soak: {doc['hours']:.2f} simulated h, {doc['cycles']} cycles,"
        f" {doc['faults_total']} faults, {doc['requests']['mode']} mode requests,"
        f" {doc['requests']['param']} PARAM_SETs, {doc['junk']['can_frames']} junk CAN frames,"
        f" {doc['junk']['mavlink_datagrams']} junk MAVLink datagrams"
    )
    c.print(
        f"exceptions {doc['exceptions']}; missed ticks {doc['missed_ticks']};"
        f" RSS {doc['rss_start_mb']:.1f} -> {doc['rss_end_mb']:.1f} MB"
        f" ({doc['rss_growth_mb_per_h']:.2f} MB per simulated h"
        + (
            f"; {doc['rss_growth_mb_per_h_second_half']:.2f} over the second half"
            if doc["rss_growth_mb_per_h_second_half"] is not None
            else ""
        )
        + f"; recorder {'on' if doc['recording'] else 'off'}); wall {doc['wall_s']:.0f} s"
    )
    sf = doc["silent_faults"]
    c.print(
        f"silent sensor faults judged {sf['judged']}, late {sf['late_count']};"
        f" slowest detection (s) {sf['detect_s_max']}; sensor check trips {doc['sensor_trips']}"
        f" ({doc['sensor_false_trips']} with no fault on)"
    )
    for mode, es in doc["es_deg_by_mode"].items():
        verdict = "OVER" if mode in doc["es_over_bound"] else "ok"
        c.print(
            f"  Es {mode}: median {es['median']:.3f}, max {es['max']:.3f} deg"
            f" over {es['stretches']} clean stretches ({verdict}: bound"
            f" {doc['es_bound_deg']:g} deg{'' if mode != 'FAILSAFE' else ', not judged'})"
        )
    if args.json:
        write_json(args.json, doc)
    if out is not None:
        write_json(str(out / "summary.json"), doc)
        c.print(f"run folder {out} (hil replay {out})")
    return verdict_code(doc)


def sensor_failsafes(events: Iterable[Any], after_s: float) -> list[float]:
    """The times of the FAILSAFEs the sensor check entered after ``after_s`` (one event
    each: a re-trip in FAILSAFE emits none)."""
    return [e.t_s for e in events if e.t_s > after_s and e.text.startswith("FAILSAFE: sensor:")]


def verdict_code(doc: dict[str, Any]) -> int:
    """1 when anything escaped, a mode other than FAILSAFE tracked worse than
    ES_BOUND_DEG over a clean stretch, or a silent sensor fault was not in FAILSAFE
    within its stated time: the soak judges what the vehicle did."""
    late = doc.get("silent_faults", {}).get("late_count", 0)
    bad = late or doc.get("sensor_false_trips", 0)
    return 0 if doc["exceptions"] == 0 and not doc["es_over_bound"] and not bad else 1
