"""The sweep's targets (issue 21), judged per scenario from its results: a verdict as data.

Three targets, on the adaptive controller against PID on the same scenario:

* ``stable``: the adaptive run is stable (docs/metrics.md) and did not fail;
* ``es_vs_pid``: adaptive Es <= :data:`ES_RATIO_MAX` x PID Es (Es closer than
  :data:`ES_EQUAL_DEG` counts as equal, as the sweep's marking does);
* ``moving_tone``: on a moving tone (a chirp, or a tone with a ``wander``), adaptive
  Es <= :data:`MOVING_RATIO_MAX` x PID Es. Not judged on other scenarios.

A target that cannot be judged (no PID run, or PID failed) is neither met nor missed.
Everything here reads the JSON document of a sweep, so an old file can be judged again.
"""

from __future__ import annotations

from typing import Any

#: adaptive Es over PID Es allowed everywhere
ES_RATIO_MAX = 1.05
#: adaptive Es over PID Es allowed on a moving tone (wander, chirp)
MOVING_RATIO_MAX = 0.5
#: Es closer than this (deg) counts as equal when the sweep marks "adaptive worse than
#: PID": with no disturbance and no noise both are rounding (1e-14 against 7e-7 deg)
ES_EQUAL_DEG = 1e-4
#: the targets' names, as the JSON and the tables use them
NAMES = ("stable", "es_vs_pid", "moving_tone")


def is_moving(spec: dict[str, Any]) -> bool:
    """Whether a scenario's spec (its JSON) has a moving tone: a chirp or a wander."""
    return "chirp" in spec or any("wander" in t for t in spec.get("tones", ()))


def judge(scenario: dict[str, Any]) -> dict[str, Any]:
    """The targets of one scenario (a sweep JSON entry: ``spec`` and ``results``).

    Returns ``{"moving": bool, "pid_es_deg", "adaptive_es_deg", "ratio", "stable": {...},
    "es_vs_pid": {...}, "moving_tone": {...} | None, "missed": [names], "met": bool}``;
    each target's entry has ``met`` (True, False, or None when it cannot be judged) and,
    for the two ratios, ``limit``; ``ratio`` is None when PID's Es is 0 or missing.
    """
    res = scenario.get("results", {})
    a, p = res.get("adaptive"), res.get("pid")
    moving = is_moving(scenario.get("spec", {}))
    a_ok = a is not None and "failed" not in a
    p_ok = p is not None and "failed" not in p
    a_es = float(a["es_deg"]) if a_ok else None
    p_es = float(p["es_deg"]) if p_ok else None
    ratio = a_es / p_es if a_es is not None and p_es is not None and p_es > 0 else None
    stable: bool | None = None if a is None else bool(a_ok and a["stable"])
    es_met: bool | None = None
    moving_met: bool | None = None
    if a_es is not None and p_es is not None:
        es_met = a_es <= ES_RATIO_MAX * p_es or a_es - p_es <= ES_EQUAL_DEG
        moving_met = a_es <= MOVING_RATIO_MAX * p_es if moving else None
    elif a is not None and not a_ok and p_ok:  # adaptive failed: every ratio missed
        es_met, moving_met = False, (False if moving else None)
    out: dict[str, Any] = {
        "moving": moving,
        "pid_es_deg": p_es,
        "adaptive_es_deg": a_es,
        "ratio": ratio,
        "stable": {"met": stable},
        "es_vs_pid": {"met": es_met, "limit": ES_RATIO_MAX},
        "moving_tone": {"met": moving_met, "limit": MOVING_RATIO_MAX} if moving else None,
    }
    missed = [n for n in NAMES if out[n] is not None and out[n]["met"] is False]
    out["missed"] = missed
    out["met"] = not missed
    return out


def summarise(scenarios: list[dict[str, Any]]) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """(the counts, every scenario that misses a target with its numbers), for the
    summary's ``targets`` and ``target_misses``. Uses each scenario's ``targets`` entry,
    judging it afresh where a document has none."""
    counts: dict[str, Any] = {
        "scenarios": len(scenarios),
        "met": 0,
        "missed": 0,
        "moving": 0,
        "limits": {"es_vs_pid": ES_RATIO_MAX, "moving_tone": MOVING_RATIO_MAX},
        "missed_by_target": dict.fromkeys(NAMES, 0),
        "judged_by_target": dict.fromkeys(NAMES, 0),
    }
    misses: list[dict[str, Any]] = []
    for sc in scenarios:
        v = sc.get("targets") or judge(sc)
        counts["moving"] += int(v["moving"])
        for n in NAMES:
            if v[n] is not None and v[n]["met"] is not None:
                counts["judged_by_target"][n] += 1
        for n in v["missed"]:
            counts["missed_by_target"][n] += 1
        if v["missed"]:
            counts["missed"] += 1
            misses.append(
                {
                    "name": sc["name"],
                    "group": sc["group"],
                    "missed": list(v["missed"]),
                    "pid_es_deg": v["pid_es_deg"],
                    "adaptive_es_deg": v["adaptive_es_deg"],
                    "ratio": v["ratio"],
                    "stable": v["stable"]["met"],
                    "unstable_because": _why(sc),
                }
            )
        else:
            counts["met"] += 1
    return counts, misses


def _why(sc: dict[str, Any]) -> str:
    a = sc.get("results", {}).get("adaptive") or {}
    return str(a.get("failed") or a.get("unstable_because") or "")


def describe(row: dict[str, Any]) -> str:
    """One line for a miss: which targets, with the numbers they are judged on."""
    parts = []
    r = row["ratio"]
    ratio = "-" if r is None else f"{r:.3g}"
    for n in row["missed"]:
        if n == "stable":
            parts.append(f"unstable ({row['unstable_because'] or 'failed'})")
        elif n == "es_vs_pid":
            parts.append(f"Es {ratio} x PID > {ES_RATIO_MAX:g}")
        else:
            parts.append(f"moving tone: Es {ratio} x PID > {MOVING_RATIO_MAX:g}")
    return "; ".join(parts)
