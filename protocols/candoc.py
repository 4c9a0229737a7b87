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
        "The receiver is an E2E state machine that a babbling node cannot steer: a frame is",
        "accepted only if its counter follows the last *accepted* frame of its id by 1 to",
        "`max_counter_delta` steps (3 on the controller: two lost frames are not an error)",
        "and, for PITCH_STATE, it is plausible after the last accepted one (`SeqNo` moves on",
        "by 1-4, `SampleTime` by up to two periods a step, the pitch no faster than 1.5 rad/s,",
        "over twice what a full slider swing gives, plus 0.02 rad). A",
        "dropped frame changes nothing, so a",
        "valid-CRC frame with a wrong counter costs the genuine stream no frame. The receiver",
        "re-synchronises only on two consecutive dropped frames consistent with each other",
        "(counter one step on, plausible), with no accepted frame between: a stream that",
        "really moved on comes back after two frames; babble does not form such a chain.",
        "",
        "What that guarantees, as numbers:",
        "",
        "| check | catches | a random 8-byte payload passes with |",
        "|---|---|---|",
        "| CRC-8H2F over bytes 1-7 and the data id | every 1-3 bit error (Hamming distance 4"
        " up to 119 data bits) | 2^-8 = 3.9e-3 |",
        "| counter window (3 of 16) | repeated, reordered and injected frames | 3/16 |",
        "| PITCH_STATE plausibility | a sample the sensor cannot have produced | 4.4e-5 at"
        " Ts = 0.1 s, 4.7e-4 at 0.5 s, 1.1e-3 at 1 s (SeqNo 1-4 steps on, SampleTime within"
        " two periods a step of 65.5 s, pitch within 1.5 rad/s; Monte Carlo, 2e6 draws) |",
        "| all, PITCH_STATE | | 3.2e-8 per random frame at Ts = 0.1 s, 3.4e-7 at 0.5 s,"
        " 8.1e-7 at 1 s |",
        "| all, other frames | | 7.3e-4 per random frame |",
        "",
        "A node babbling random valid-length frames under PITCH_STATE's id at ten times its",
        "rate (100 frames/s at 10 Hz) gets one through about every 87 hours, and that one is",
        "within 0.17 rad of the last true pitch. A CRC-16 (E2E profile 5's CRC-16-CCITT over",
        "the data and the data id, 2^-16 = 1.5e-5 alone) was considered: the 8 bytes are",
        "full (PITCH_STATE's signals use all 56 bits after the CRC), so it would cost the",
        "sample time or pitch resolution, and for PITCH_STATE the checks above already reach",
        "a residual below it. For the other frames the residual is 7.3e-4 per random frame;",
        "a forged SLIDER_STATUS fault flag can only put the vehicle in FAILSAFE (the safe",
        "side). None of this authenticates: a node that replays genuine frames is not",
        "detected (CAN has no sender authentication; CAN XL / SecOC would be the next step).",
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
