"""Replay: a run folder's tick record fed back through a rebuilt supervisor, tick by tick.

The supervisor and its controllers are rebuilt from the folder's ``config.toml`` (or
a changed configuration laid over it: a what-if), single-threaded: every background
design runs synchronously when it starts and is installed at the tick the record says
(:class:`~hil.onboard.tickrecord.ReplayBackground`). Each tick gets exactly what the
live one got, in the order it got it (docs/replay.md): the changes made between ticks
(mode requests, parameter sets, redesign requests) in their phase, the reference, the
board status, the bus state, the ground station's silence, the sample; then its
command, mode and state hash are compared with the logged ones. An open-loop what-if is
exact only up to the first command that differs: after it the logged samples answer
commands the changed controller did not send.
"""

from __future__ import annotations

import contextlib
import json
import math
import time
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import can

from hil.bus import unique_virtual_channel
from hil.config import Config, ConfigError, load, load_over
from hil.onboard import tickrecord
from hil.onboard.build import loop_setup
from hil.onboard.loop import ControlLoop
from hil.onboard.supervisor import Mode, Supervisor
from hil.onboard.whatif import (
    CLOSED_LOOP_NOTE,
    OPEN_LOOP_NOTE,
    ClosedLoop,
    Signals,
    rms_error_deg,
    write_recording,
)
from protocols.codec import PitchState, SliderStatus

#: said with every what-if (``--config``), in the output and the JSON
WHAT_IF_NOTE = OPEN_LOOP_NOTE


class ReplayRefused(ValueError):
    """A run folder that cannot be replayed (the message names what is missing)."""


@dataclass(slots=True)
class RunFolder:
    """A run folder as read: its configuration, start state and tick records."""

    path: Path
    cfg: Config
    initial: dict[str, Any]
    params: dict[str, float]
    records: list[dict[str, Any]]
    #: "" or where the record was torn (a kill mid-write: read up to it)
    torn: str = ""


def open_run(
    path: str | Path, *, config: str | Path | None = None, check_software: bool = True
) -> RunFolder:
    """Read a run folder; ``config`` is laid over its configuration (a what-if).
    ReplayRefused for an incomplete folder, another format or another software version
    (the digest of the code that decides a command, not the package's version string;
    ``check_software=False``: read it whatever code recorded it, as the golden run's
    test does, which judges the commands instead); ConfigError for a configuration that
    does not load."""
    folder = Path(path)
    if not folder.is_dir():
        raise ReplayRefused(f"{folder} is not a run folder (no such folder)")
    missing = [name for name in tickrecord.RUN_FILES if not (folder / name).is_file()]
    if missing:
        raise ReplayRefused(f"{folder} is incomplete: missing {', '.join(missing)}")
    try:
        initial = json.loads((folder / "initial.json").read_text())
        params = json.loads((folder / "params.json").read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ReplayRefused(f"{folder}: initial.json or params.json unreadable: {exc}") from exc
    if not isinstance(initial, dict) or initial.get("format") != tickrecord.FORMAT:
        raise ReplayRefused(
            f"{folder}/initial.json: format {_get(initial, 'format')!r}, this replay reads"
            f" {tickrecord.FORMAT!r}"
        )
    here = tickrecord.software()
    theirs = _get(initial, "software") or {}
    if check_software and (
        not isinstance(theirs, dict) or theirs.get("decision_sources") != here["decision_sources"]
    ):
        raise ReplayRefused(
            f"{folder} was recorded by another software version"
            f" ({_get(theirs, 'version')} sources {_get(theirs, 'decision_sources')});"
            f" this is {here['version']} sources {here['decision_sources']}"
        )
    _check_initial(folder, initial, params)
    base = folder / "config.toml"
    cfg = load(base) if config is None else load_over(base, config)
    try:
        got = tickrecord.read(folder / "ticks")
    except (OSError, ValueError) as exc:
        raise ReplayRefused(f"{folder}/ticks: {exc}") from exc
    if not got.records:
        raise ReplayRefused(f"{folder}/ticks holds no whole tick record")
    return RunFolder(folder, cfg, initial, params, got.records, got.torn)


def _get(obj: Any, key: str) -> Any:
    return obj.get(key) if isinstance(obj, dict) else None


def _check_initial(folder: Path, initial: dict[str, Any], params: Any) -> None:
    """The start state's fields, typed and in range (a file is not trusted)."""
    delay = initial.get("background_delay_ticks")
    if not (isinstance(delay, int) and not isinstance(delay, bool) and 1 <= delay <= 10**6):
        raise ReplayRefused(f"{folder}/initial.json: background_delay_ticks {delay!r}")
    for key in ("auto_mode", "pending"):
        value = initial.get(key)
        if value is not None and value not in [int(m) for m in Mode]:
            raise ReplayRefused(f"{folder}/initial.json: {key} {value!r} is not a mode")
    if not isinstance(params, dict) or not all(
        isinstance(v, int | float) and not isinstance(v, bool) for v in params.values()
    ):
        raise ReplayRefused(f"{folder}/params.json: not a table of numbers")


@dataclass(slots=True)
class Result:
    """What a replay found (``--json``)."""

    ticks_compared: int = 0
    max_abs_diff: float = 0.0
    first_difference: dict[str, Any] | None = None
    #: the first tick whose state hash differed (it may come before a command does)
    first_state_difference: dict[str, Any] | None = None
    initial_state_hash_equal: bool = True
    what_if: bool = False
    #: why the comparison ended before the last record ("": it reached it)
    stopped: str = ""
    torn: str = ""
    #: logged changes the rebuilt supervisor refused (a what-if may refuse some)
    refused: list[str] = field(default_factory=list)
    #: the last tick whose replayed command an open-loop replay gets exactly (``tick``,
    #: ``t_s``): the first whose command differs; None when none differs (all exact)
    open_loop_exact_until: dict[str, Any] | None = None
    #: the closed-loop what-if (``--closed-loop``): where it took over and how it went
    closed_loop: dict[str, Any] | None = None
    #: the Rerun recording written (``--record``), or None
    recording: str | None = None
    #: the state hash was compared every this many ticks, at every differing command and
    #: at the last tick; a difference found so is located exactly by a second replay
    state_hash_every: int = 1
    wall_s: float = 0.0

    @property
    def identical(self) -> bool:
        return self.first_difference is None and self.first_state_difference is None

    def as_json(self) -> dict[str, Any]:
        out = {f.name: getattr(self, f.name) for f in fields(self)}
        out["identical"] = self.identical
        if self.what_if:
            out["note"] = WHAT_IF_NOTE
        return out

    def notes(self) -> list[str]:
        """What a reader of the what-if must know, in words (the output, the recording)."""
        out = [OPEN_LOOP_NOTE] if self.what_if else []
        ex = self.open_loop_exact_until
        if ex is None:
            out.append("no command differs: the replay is exact over every tick compared")
        else:
            out.append(
                f"open loop exact up to tick {ex['tick']} (t {ex['t_s']:g} s), the first"
                " differing command; the replayed signals after it are not what the changed"
                " controller would have met"
            )
        cl = self.closed_loop
        if cl is not None:
            out.append(cl["note"])
        return out


class Replayer:
    """A supervisor rebuilt from a run folder, fed its record (single-threaded)."""

    def __init__(
        self,
        run: RunFolder,
        *,
        what_if: bool = False,
        closed_loop: bool = False,
        hash_every: int = 1,
        stop_after: int | None = None,
    ) -> None:
        self.run = run
        self.what_if = what_if
        self.closed_loop = closed_loop
        #: the state hash is compared every this many ticks (:attr:`Result.state_hash_every`)
        self.hash_every = max(1, int(hash_every))
        #: the last tick replayed (None: the whole record); the replay also ends at the
        #: first state difference then (it is locating one)
        self.stop_after = stop_after
        self._last: tuple[dict[str, Any], bool] | None = None  # the last tick, and if hashed
        self.signals = Signals()  #: logged and replayed, tick by tick
        self.plant: ClosedLoop | None = None  #: the re-simulated plant, once it took over
        self._last_u = (math.nan, math.nan)  # the last tick's logged and replayed commands
        self._last_sample: PitchState | None = None  # the last logged sample
        self._closed_from = 0  # the index in the signals where the closed loop began
        cfg = run.cfg
        self.bus = can.Bus(interface="virtual", channel=unique_virtual_channel("replay"))
        self.sup = Supervisor(loop_setup(cfg), cfg.supervisor)
        # the loop's parameter store and wiring, on a bus nobody answers; never run
        self.loop = ControlLoop(self.bus, self.sup, clock="lockstep")
        delay = int(run.initial["background_delay_ticks"])
        self.sup.use_background(
            tickrecord.ReplayBackground(
                tickrecord.landings(run.records, "design"), delay_ticks=delay, what_if=what_if
            ),
            redesign=tickrecord.ReplayBackground(
                tickrecord.landings(run.records, "redesign"), delay_ticks=delay, what_if=what_if
            ),
        )
        self.status: SliderStatus | None = None
        self.result = Result(what_if=what_if, torn=run.torn, state_hash_every=self.hash_every)
        self.digest = tickrecord.StateDigest()
        self.result.initial_state_hash_equal = tickrecord.state_hash(
            self.sup, self.digest
        ) == run.initial.get("state_hash")

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self.loop.shutdown()
        with contextlib.suppress(Exception):
            self.bus.shutdown()

    def replay(self) -> Result:
        t0 = time.perf_counter()
        res = self.result
        expected = self.run.records[0].get("k")
        for rec in self.run.records:
            why = _malformed(rec)
            if not why and rec.get("k") != expected:
                why = f"a hole in the record: tick {expected} missing (next is {rec.get('k')})"
            if why:
                res.stopped = why
                break
            if rec.get("broken"):
                res.stopped = f"tick {rec['k']} raised on the vehicle: not compared from there"
                break
            if self.stop_after is not None and (
                rec["k"] > self.stop_after or res.first_state_difference is not None
            ):
                break
            self._tick(rec)
            expected = rec["k"] + 1
        if self._last is not None and not self._last[1]:  # the state after the last tick
            self._state(self._last[0], tickrecord.state_hash(self.sup, self.digest))
        if self.hash_every > 1 and res.first_state_difference is not None:
            self._locate()
        fd = res.first_difference
        res.open_loop_exact_until = None if fd is None else {"tick": fd["tick"], "t_s": fd["t_s"]}
        if self.closed_loop:
            self._closed_summary()
        res.wall_s = time.perf_counter() - t0
        return res

    def _locate(self) -> None:
        """The first state difference exactly: a sampled hash found one at or before the
        tick it names; the same replay again, hashing every tick, up to it."""
        res = self.result
        assert res.first_state_difference is not None
        again = Replayer(
            self.run,
            what_if=self.what_if,
            closed_loop=self.closed_loop,
            stop_after=res.first_state_difference["tick"],
        )
        try:
            exact = again.replay().first_state_difference
        finally:
            again.close()
        if exact is not None:
            res.first_state_difference = exact
        fd = res.first_difference
        if fd is not None:
            fsd = res.first_state_difference
            fd["state_hash"] = fsd if fsd is not None and fsd["tick"] <= fd["tick"] else None

    def _closed_summary(self) -> None:
        res, cl = self.result, self.plant
        if cl is None:
            if res.closed_loop is None:
                res.closed_loop = {
                    "from_tick": None,
                    "note": "closed loop: no command differs, nothing to re-simulate",
                }
            return
        i = self._closed_from
        res.closed_loop = {
            "from_tick": res.first_difference["tick"] if res.first_difference else None,
            "from_t_s": cl.start_t_s,
            "ticks": cl.ticks,
            "model": "the configured hull ([glider]), RK4",
            "seed_state": dict(
                zip(("pitch_rad", "rate_rad_s", "slider_m", "slider_m_s"), cl.seed, strict=True)
            ),
            "rms_error_logged_deg": rms_error_deg(self.signals, replayed=False, from_index=i),
            "rms_error_replayed_deg": rms_error_deg(self.signals, replayed=True, from_index=i),
            "note": CLOSED_LOOP_NOTE,
        }

    def _tick(self, rec: dict[str, Any]) -> None:
        sup, t_s = self.sup, float(rec["t"])
        self._apply(rec["pre"])
        if rec["k"] == self.run.records[0]["k"]:
            init = self.run.initial
            sup.auto_mode = None if init["auto_mode"] is None else Mode(init["auto_mode"])
            sup.pending = None if init["pending"] is None else Mode(init["pending"])
        if not _same(float(rec["ref"]), sup.reference_rad):
            sup.set_reference(float(rec["ref"]))
        if rec.get("st") is not None:
            self.status = SliderStatus(*rec["st"][1:])
        ps = rec.get("ps")
        logged = None if ps is None else PitchState(float(ps[2]), float(ps[3]), ps[4], ps[5])
        sample, status = logged, self.status
        if self.plant is not None:  # the closed-loop what-if: the re-simulated plant's
            self.plant.advance(t_s, logged_m=self._last_u[0], whatif_m=self._last_u[1])
            sample = None if logged is None else self.plant.sample(logged)
            status = None if status is None else self.plant.status(status)
        if status is not None:
            sup.on_status(status)
        sup.on_bus_state(t_s, str(rec["bus"]))
        if rec.get("gs") is not None:
            sup.ground_station_lost(t_s, float(rec["gs"]))
        out = sup.tick(t_s, sample, learn_later=True)
        self._apply(rec.get("mid", []))
        sup.after_command(t_s)
        same = _same(float(rec["u"]), out.command_m) and int(out.mode) == rec["mode"]
        due = self.hash_every == 1 or rec["k"] % self.hash_every == 0 or not same
        digest = tickrecord.state_hash(sup, self.digest) if due else None
        self._last = (rec, due)
        self._compare(rec, out.command_m, int(out.mode), digest)
        self._keep(rec, logged, sample, out.command_m, int(out.mode))

    def _keep(
        self,
        rec: dict[str, Any],
        logged: PitchState | None,
        sample: PitchState | None,
        command_m: float,
        mode: int,
    ) -> None:
        """The tick's signals, and the closed loop started at the first differing command."""
        t_s, u_logged = float(rec["t"]), float(rec["u"])
        if logged is not None:
            self._last_sample = logged
        nan = math.nan
        self.signals.add(
            t_s=t_s,
            ref=float(rec["ref"]),
            pitch=(
                nan if logged is None else logged.pitch_rad,
                nan if sample is None else sample.pitch_rad,
            ),
            u=(u_logged, command_m),
            mode=(int(rec["mode"]), mode),
        )
        self._last_u = (u_logged, command_m)
        fd = self.result.first_difference
        if self.closed_loop and self.plant is None and fd is not None and fd["tick"] == rec["k"]:
            if self._last_sample is None:
                self.result.closed_loop = {
                    "from_tick": None,
                    "note": "closed loop: no logged"
                    " sample before the first difference to start from",
                }
                return
            try:
                self.plant = ClosedLoop(
                    self.run.cfg.glider,
                    t_s=t_s,
                    sample=self._last_sample,
                    status=self.status,
                    command_m=u_logged,
                )
            except ValueError as exc:
                self.result.closed_loop = {"from_tick": None, "note": f"closed loop: {exc}"}
                return
            self._closed_from = len(self.signals.t_s) - 1

    def _apply(self, events: list[Any]) -> None:
        for ev in tickrecord.iter_events(events):
            if ev[0] == "mode":
                self.sup.request_mode(int(ev[1]), float(ev[2]), announce=False)
                continue
            _, name, value, kind = ev
            if name in ControlLoop.NOT_PERSISTED:  # an action on the board, a status
                continue
            store = self.loop.params
            if kind == "request":
                p = store.get(name)
                if p is None or p.request is None:
                    self.result.refused.append(f"{name}: no such redesign")
                    continue
                try:
                    p.request(float(value))
                except ValueError as exc:
                    self.result.refused.append(f"{name} {value:g}: {exc}")
            else:
                ok, why = store.set(str(name), float(value))
                if not ok:
                    self.result.refused.append(f"{name} {value:g}: {why}")

    def _compare(
        self, rec: dict[str, Any], command_m: float, mode: int, digest: str | None
    ) -> None:
        res = self.result
        logged = float(rec["u"])
        diff = 0.0 if _same(logged, command_m) else abs(logged - command_m)
        if math.isnan(diff):
            diff = math.inf
        res.ticks_compared += 1
        res.max_abs_diff = max(res.max_abs_diff, diff)
        if digest is not None:
            self._state(rec, digest)
        if res.first_difference is None and (diff > 0 or mode != rec["mode"]):
            res.first_difference = {
                "tick": rec["k"],
                "t_s": rec["t"],
                "logged": logged,
                "replayed": command_m,
                "logged_mode": Mode(rec["mode"]).name,
                "replayed_mode": Mode(mode).name,
                "state_hash": res.first_state_difference,
            }

    def _state(self, rec: dict[str, Any], digest: str) -> None:
        res = self.result
        if res.first_state_difference is None and digest != rec.get("h"):
            res.first_state_difference = {
                "tick": rec["k"],
                "t_s": rec["t"],
                "logged": rec.get("h"),
                "replayed": digest,
            }


def _same(a: float, b: float) -> bool:
    return a == b or (math.isnan(a) and math.isnan(b))


def _num(x: Any) -> bool:
    return isinstance(x, int | float) and not isinstance(x, bool)


def _malformed(rec: dict[str, Any]) -> str:
    """Why a record cannot be replayed ("" if it can): every field typed and sized."""
    k = rec.get("k")
    where = f"record {k!r}"
    if not (isinstance(k, int) and not isinstance(k, bool) and k >= 0):
        return f"{where}: no tick number"
    if not (_num(rec.get("t")) and math.isfinite(rec["t"]) and _num(rec.get("ref"))):
        return f"{where}: no time or reference"
    if "u" not in rec:
        return f"{where}: no command (the tick did not end)"
    if not _num(rec["u"]) or rec.get("mode") not in [int(m) for m in Mode]:
        return f"{where}: command or mode not valid"
    if not isinstance(rec.get("pre"), list) or not isinstance(rec.get("mid", []), list):
        return f"{where}: changes not a list"
    if not isinstance(rec.get("bus"), str) or not (rec.get("gs") is None or _num(rec["gs"])):
        return f"{where}: bus state or ground silence not valid"
    ps = rec.get("ps")
    if ps is not None and not (
        isinstance(ps, list)
        and len(ps) == 6
        and ps[0] == tickrecord.PITCH_ID
        and all(_num(v) for v in ps[1:4])
        and all(isinstance(v, int) and not isinstance(v, bool) for v in ps[4:])
    ):
        return f"{where}: PITCH_STATE not valid"
    st = rec.get("st")
    if st is not None and not (
        isinstance(st, list)
        and len(st) == 1 + len(fields(SliderStatus))
        and st[0] == tickrecord.STATUS_ID
    ):
        return f"{where}: SLIDER_STATUS not valid"
    for ev in (*rec["pre"], *rec.get("mid", [])):
        if not _event_ok(ev):
            return f"{where}: a change not valid ({ev!r:.60})"
    return ""


def _event_ok(ev: Any) -> bool:
    if not isinstance(ev, list) or not ev:
        return False
    if ev[0] == "mode":
        return len(ev) == 3 and isinstance(ev[1], int) and _num(ev[2])
    if ev[0] == "param":
        return (
            len(ev) == 4 and isinstance(ev[1], str) and _num(ev[2]) and ev[3] in ("set", "request")
        )
    return False


def replay_folder(
    path: str | Path,
    *,
    config: str | Path | None = None,
    record: str | Path | None = None,
    closed_loop: bool = False,
    hash_every: int = 10,
) -> Result:
    """Open ``path`` and replay it (``config``: a what-if; ``closed_loop``: the plant
    re-simulated from the first differing command); ``record``: an .rrd of the logged and
    replayed signals side by side; ``hash_every``: the state hash compared every this many
    ticks (and at each differing command and the last tick), a difference then located
    exactly. See :class:`Replayer`."""
    run = open_run(path, config=config)
    rp = Replayer(run, what_if=config is not None, closed_loop=closed_loop, hash_every=hash_every)
    try:
        res = rp.replay()
    finally:
        rp.close()
    if record is not None:
        write_recording(record, rp.signals, res.notes())
        res.recording = str(record)
    return res


__all__ = [
    "WHAT_IF_NOTE",
    "ConfigError",
    "ReplayRefused",
    "Result",
    "RunFolder",
    "open_run",
    "replay_folder",
]
