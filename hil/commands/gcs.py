"""``hil gcs``: the operator's command line (status, mode, param get/set, watch)."""

from __future__ import annotations

import argparse
import json
import math
import sys
import time

from hil.commands.common import RunError
from hil.config import ConfigError
from hil.ground.gcs import GcsError, GroundStation
from hil.ground.mav import MavError, check_key_private
from protocols.modes import parse_mode

USAGE = "hil gcs status | mode NAME | param get NAME | param set NAME VALUE | watch | can-monitor"


def _check_usage(args: argparse.Namespace) -> None:
    """Refuse malformed actions before any socket is opened."""
    a = args.args
    if args.action in ("status", "watch", "can-monitor") and a:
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
    end = time.monotonic() + args.seconds
    while time.monotonic() < end:
        for msg in gs.link.wait(min(0.5, end - time.monotonic())):
            gs.absorb(msg)
            print(msg)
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
