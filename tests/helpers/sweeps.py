"""Sweep scenarios run for a test, and their results read back."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from hil.study import sweep


def scenario_results(path: Path) -> list[dict[str, Any]]:
    """The scenarios of a sweep's JSON file."""
    return json.loads(path.read_text())["scenarios"]


def run_with_controller(  # type: ignore[no-untyped-def]
    spec: dict, kind: str = "adaptive", **guards: object
):
    """One scenario (``guards`` replaced in the adaptive controller's): its indices, and
    the adaptive controller as the run left it."""
    got = {}
    orig = sweep._controller

    def grab(k, s, setup):  # type: ignore[no-untyped-def]
        c = orig(k, s, setup)
        if k == "adaptive":
            if guards:
                import dataclasses

                c.ctrl.guards = dataclasses.replace(c.ctrl.guards, **guards)
            got["ctrl"] = c.ctrl
        return c

    sweep._controller = grab
    try:
        raw = {"name": "t", "controllers": ["pid", "adaptive"], **spec}
        (s,) = sweep.parse({"scenario": [raw]})
        out = sweep.run_one(s, kind)
    finally:
        sweep._controller = orig
    return out, got.get("ctrl")
