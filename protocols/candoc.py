"""Render docs/can.md from the DBC, so the frame table and the DBC cannot drift.

``python -m protocols.candoc > docs/can.md`` regenerates it; a test fails when
the committed file differs from what this renders.
"""

from __future__ import annotations

from protocols.codec import DROP_CATEGORIES, FAULT_EFFECTS, cycle_time_ms, data_id, database


def _rate(ms: int, name: str) -> str:
    if ms:
        return f"{1000.0 / ms:g} Hz"
    if name == "PITCH_STATE":
        return "once per control period"
    if name == "SLIDER_SETPOINT":
        return "once per PITCH_STATE (its answer)"
    return "on event"


def render() -> str:
    db = database()
    out = [
        "# The Petrel CAN frames",
        "",
        "Generated from `protocols/petrel.dbc` by `python -m protocols.candoc`; a test fails",
        "if this file and the DBC disagree. Classic CAN, 11-bit identifiers, 8 data bytes,",
        "little-endian (Intel) signals. The DBC is the only source of ids, scaling, units",
        "and ranges; `protocols/codec.py` is the one codec both sides use.",
        "",
        "## Protection",
        "",
        "Every frame is AUTOSAR E2E profile 2 protected: byte 0 is a CRC-8H2F (polynomial",
        "0x2F, initial value and final XOR 0xFF) over bytes 1-7 followed by the frame's data",
        "id; the low nibble of byte 1 is a rolling counter 0-15. A receiver drops and counts",
        "a frame whose CRC fails or whose counter repeats or jumps.",
        "",
        "## Frames",
        "",
        "| id | name | from | to | rate | data id |",
        "|---|---|---|---|---|---|",
    ]
    for m in sorted(db.messages, key=lambda m: m.frame_id):
        receivers = sorted({r for s in m.signals for r in s.receivers})
        out.append(
            f"| 0x{m.frame_id:03X} | {m.name} | {', '.join(m.senders)} | {', '.join(receivers)} |"
            f" {_rate(cycle_time_ms(m), m.name)} | {data_id(m)} |"
        )
    for m in sorted(db.messages, key=lambda m: m.frame_id):
        out += ["", f"### 0x{m.frame_id:03X} {m.name}", ""]
        if m.comment:
            out += [m.comment, ""]
        out += [
            "| signal | start bit | bits | signed | scale | range | unit | meaning |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for s in m.signals:
            rng = f"{s.minimum:g} .. {s.maximum:g}" if s.minimum is not None else ""
            meaning = s.comment or ""
            if s.choices:
                meaning = (meaning + " " if meaning else "") + ", ".join(
                    f"{k} {v}" for k, v in sorted(s.choices.items())
                )
            if s.name == "Crc":
                meaning = "E2E CRC-8H2F"
            if s.name == "Counter":
                meaning = "E2E rolling counter"
            out.append(
                f"| {s.name} | {s.start} | {s.length} | {'yes' if s.is_signed else 'no'} |"
                f" {s.scale:g} | {rng} | {s.unit or ''} | {meaning} |"
            )
    out += [
        "",
        "## Drop categories",
        "",
        "A malformed frame never raises into the receiving loop; it is dropped and counted",
        "under one of these names (`protocols.codec.DROP_CATEGORIES`):",
        "",
        ", ".join(f"`{c}`" for c in DROP_CATEGORIES) + ".",
        "",
        "## Simulator faults",
        "",
        "`hil plant --fault NAME[=PARAM]` at start-up, or a FAULT_INJECT frame (code = position",
        "in this table, starting at 1) while running:",
        "",
        "| code | name | effect | default param |",
        "|---|---|---|---|",
    ]
    for i, (name, (effect, param)) in enumerate(FAULT_EFFECTS.items(), start=1):
        out.append(f"| {i} | `{name}` | {effect} | {'-' if param is None else f'{param:g}'} |")
    return "\n".join(out) + "\n"


if __name__ == "__main__":
    print(render(), end="")
