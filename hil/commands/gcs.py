"""``hil gcs``: the operator's command line (status, mode, param get/set, watch,
can-monitor, logs list/get)."""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from datetime import UTC, datetime
from pathlib import Path

from hil.commands.common import RunError, check_output_dir
from hil.config import ConfigError
from hil.ground import logclient
from hil.ground.gcs import GcsError, GroundStation
from hil.ground.mav import MavError, check_key_private
from protocols.modes import parse_mode

USAGE = (
    "hil gcs status | mode NAME | params | param get NAME | param set NAME VALUE | watch"
    " | can-monitor | logs list | logs get ID --out DIR"
)


def _check_usage(args: argparse.Namespace) -> None:
    """Refuse malformed actions before any socket is opened."""
    a = args.args
    if args.action in ("status", "params", "watch", "can-monitor") and a:
        raise ConfigError(f"{args.action} takes no arguments ({USAGE})")
    if args.action == "mode":
        if len(a) != 1:
            raise ConfigError(f"mode takes one NAME ({USAGE})")
        try:
            parse_mode(a[0])
        except ValueError as exc:
            raise ConfigError(str(exc)) from exc
    if args.action == "param":
        if not a or a[0] not in ("get", "set"):
            raise ConfigError(f"param needs get or set ({USAGE})")
        if a[0] == "get" and len(a) != 2:
            raise ConfigError("usage: hil gcs param get NAME")
        if a[0] == "set":
            if len(a) != 3:
                raise ConfigError("usage: hil gcs param set NAME VALUE")
            _param_value(a[2])
        if len(a[1]) > 16:
            raise ConfigError(f"parameter name {a[1]!r} is longer than MAVLink's 16 characters")
    if args.action == "logs":
        _check_logs(args)


def _check_logs(args: argparse.Namespace) -> None:
    a = args.args
    if a == ["list"]:
        return
    if len(a) != 2 or a[0] != "get":
        raise ConfigError("usage: hil gcs logs list | hil gcs logs get ID --out DIR")
    _log_id(a[1])
    if not args.out:
        raise ConfigError("logs get needs --out DIR (a new folder)")
    out = Path(args.out)
    if out.exists():
        raise ConfigError(f"--out {out}: exists already (logs get unpacks into a new folder)")
    check_output_dir(out.parent, "--out")
    if not out.parent.is_dir():
        raise ConfigError(f"--out {out}: the folder {out.parent} does not exist")


def _log_id(text: str) -> int:
    try:
        n = int(text)
    except ValueError:
        raise ConfigError(f"logs get: ID {text!r} is not a whole number") from None
    if not 1 <= n <= 0xFFFF:
        raise ConfigError(f"logs get: ID {n} outside 1..65535")
    return n


def params_lines(values: list[tuple[str, float]]) -> list[str]:
    """``hil gcs params``: one ``NAME = value`` line each, in the vehicle's order, then
    what is not on the vehicle's disk (PARAM_UNSAVED > 0: a failed save, retried)."""
    width = max((len(n) for n, _ in values), default=0)
    lines = [f"{n:<{width}} = {v:g}" for n, v in values]
    unsaved = dict(values).get("PARAM_UNSAVED", 0.0)
    if unsaved > 0:
        lines.append(
            f"warning: {unsaved:g} settings applied but not yet saved on the vehicle (its disk"
            " refused the write; it retries, and a restart would lose them)"
        )
    return lines


def _param_value(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise ConfigError(f"param set: value {text!r} is not a number") from None
    if not math.isfinite(v):
        raise ConfigError(f"param set: value {text!r} is not a finite number")
    return v


def main(args: argparse.Namespace) -> int:
    _check_usage(args)
    try:
        gs = GroundStation.open(args.url, key_file=args.key_file)
    except MavError as exc:
        flag = "--key-file" if "signing key" in str(exc) else "--url"
        raise ConfigError(f"{flag}: {exc}") from exc
    if args.key_file:
        try:
            check_key_private(args.key_file)
        except MavError as exc:  # hil run refuses such a key; an operator's client warns
            print(f"hil gcs: warning: {exc}", file=sys.stderr)
    try:
        return _act(gs, args)
    except GcsError as exc:
        raise RunError(str(exc)) from exc
    finally:
        gs.close()


def _act(gs: GroundStation, args: argparse.Namespace) -> int:
    a = args.args
    if args.action == "status":
        print(json.dumps(gs.status(args.timeout_s), indent=2, allow_nan=False))  # strict JSON
        return 0
    if args.action == "params":
        for line in params_lines(gs.param_list(max(args.timeout_s, 10.0))):
            print(line)
        return 0
    if args.action == "mode":
        mode = parse_mode(a[0])
        ok, why = gs.set_mode(int(mode), args.timeout_s)
        print(f"{mode.name}: {why}")
        return 0 if ok else 1
    if args.action == "param" and a[0] == "get":
        print(f"{a[1]} = {gs.param_get(a[1], args.timeout_s):g}")
        return 0
    if args.action == "param":
        ok, got, why = gs.param_set(a[1], _param_value(a[2]), args.timeout_s)
        why = why or "refused by the vehicle"
        print(f"{a[1]} = {got:g}" + ("" if ok else f"  ({why})"))
        return 0 if ok else 1
    if args.action == "can-monitor":
        return _can_monitor(gs, args)
    if args.action == "logs":
        return _logs(gs, args)
    end = time.monotonic() + args.seconds
    while time.monotonic() < end:
        for msg in gs.link.wait(min(0.5, end - time.monotonic())):
            gs.absorb(msg)
            print(msg)
    return 0


def _logs(gs: GroundStation, args: argparse.Namespace) -> int:
    """``logs list``: one line a log; ``logs get ID --out DIR``: fetch, check, unpack."""
    if args.args == ["list"]:
        entries = logclient.list_logs(gs, timeout_s=args.timeout_s)
        if not entries:
            print("no logs")
        for e in entries:
            when = datetime.fromtimestamp(e.time_utc, UTC).strftime("%Y-%m-%d %H:%M:%S UTC")
            print(f"{e.id:5d}  {when}  {e.size:12d} bytes")
        return 0
    log_id = _log_id(args.args[1])
    manifest, st = logclient.fetch(gs, log_id, Path(args.out), timeout_s=args.timeout_s)
    files = manifest["files"]
    assert isinstance(files, list)
    size = sum(int(f["size"]) for f in files)
    print(
        f"log {log_id}: run {manifest['run']}, {len(files)} files, {size} bytes,"
        f" every SHA-256 checked, in {args.out}"
        f" ({st.chunks} chunks, {st.requests} requests" + (", resumed" if st.resumed else "") + ")"
    )
    return 0


def _can_monitor(gs: GroundStation, args: argparse.Namespace) -> int:
    """Print the vehicle's CAN frames as they come, decoded with the project's DBC."""
    from protocols.codec import database

    db = database()
    t0 = time.monotonic()

    def show(arb: int, data: bytes) -> None:
        try:
            msg = db.get_message_by_frame_id(arb)
            sig = msg.decode(data, decode_choices=False)
            assert isinstance(sig, dict)
            text = " ".join(f"{k}={v:g}" for k, v in sig.items() if isinstance(v, int | float))
            print(f"{time.monotonic() - t0:8.3f}  0x{arb:03X} {msg.name:<20} {text}", flush=True)
        except Exception:  # an id or payload the DBC does not know: shown raw
            print(f"{time.monotonic() - t0:8.3f}  0x{arb:03X} {'?':<20} {data.hex()}", flush=True)

    n = gs.can_monitor(args.seconds, show, ids=args.can_id or None)
    print(f"{n} frames in {args.seconds:g} s")
    return 0
