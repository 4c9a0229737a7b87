"""The vehicle's control modes as MAVLink ``custom_mode`` numbers, and their names.

One vocabulary for the vehicle (the supervisor), the operator's client and the
documentation: FAILSAFE 0, PID 1, RS 2 (the fixed internal model), ADAPTIVE_RS
3. :func:`parse_mode` takes what an operator types (a name in any case, or a
number) and refuses anything else with a reason.
"""

from __future__ import annotations

from enum import IntEnum


class Mode(IntEnum):
    FAILSAFE = 0
    PID = 1
    RS = 2
    ADAPTIVE_RS = 3


MODE_BY_NAME = {m.name: m for m in Mode}
MODE_NAMES = {int(m): m.name for m in Mode}


def parse_mode(text: str) -> Mode:
    """``"rs"``, ``"ADAPTIVE_RS"``, ``"3"`` -> a Mode; ValueError naming the choices."""
    word = text.strip()
    if word.isdigit() and int(word) in MODE_NAMES:
        return Mode(int(word))
    if word.upper() in MODE_BY_NAME:
        return MODE_BY_NAME[word.upper()]
    choices = ", ".join(f"{m.name} ({int(m)})" for m in Mode)
    raise ValueError(f"mode {text!r} is not one of {choices}")
