"""Issue 21's targets judged on a synthetic sweep document: each verdict and the counts."""

from __future__ import annotations

from typing import Any

import pytest

from hil.study import targets


def _sc(name: str, pid: Any, adaptive: Any, *, moving: str = "") -> dict[str, Any]:
    spec: dict[str, Any] = {"tones": [{"hz": 0.05, "deg": 1.0, "t0_s": 0.0}]}
    if moving == "chirp":
        spec = {"tones": [], "chirp": {"from_hz": 0.05, "to_hz": 0.1, "deg": 1.0}}
    elif moving == "wander":
        spec["tones"][0]["wander"] = {"fraction": 0.2, "period_s": 600.0, "shape": "sine"}
    results = {}
    for kind, r in (("pid", pid), ("adaptive", adaptive)):
        if isinstance(r, float):
            results[kind] = {"es_deg": r, "stable": True, "unstable_because": ""}
        elif r is not None:
            results[kind] = r
    return {"name": name, "group": "g", "spec": spec, "results": results}


UNSTABLE = {"es_deg": 80.0, "stable": False, "unstable_because": "diverged (not finite)"}
FAILED = {"failed": "RuntimeError: no design"}

DOC = [
    _sc("better", 1.0, 0.01),
    _sc("at the bound", 1.0, 1.05),
    _sc("just above", 1.0, 1.0501),
    _sc("rounding", 1e-14, 7e-7),
    _sc("unstable", 1.0, UNSTABLE),
    _sc("failed", 1.0, FAILED),
    _sc("no pid", None, 0.5),
    _sc("wander at half", 1.0, 0.5, moving="wander"),
    _sc("wander above half", 1.0, 0.6, moving="wander"),
    _sc("chirp worse", 1.0, 1.2, moving="chirp"),
]


@pytest.mark.parametrize(
    ("name", "missed", "ratio"),
    [
        ("better", [], 0.01),
        ("at the bound", [], 1.05),
        ("just above", ["es_vs_pid"], 1.0501),
        ("rounding", [], None),  # Es 7e-7 against 1e-14: equal within 1e-4 deg
        ("unstable", ["stable", "es_vs_pid"], 80.0),
        ("failed", ["stable", "es_vs_pid"], None),
        ("no pid", [], None),  # nothing to judge the ratios on
        ("wander at half", [], 0.5),
        ("wander above half", ["moving_tone"], 0.6),
        ("chirp worse", ["es_vs_pid", "moving_tone"], 1.2),
    ],
)
def test_each_scenario_gets_its_verdict(name: str, missed: list[str], ratio: float | None) -> None:
    sc = next(s for s in DOC if s["name"] == name)
    v = targets.judge(sc)
    assert v["missed"] == missed and v["met"] == (not missed)
    if ratio is None:
        assert v["ratio"] is None or name == "rounding"
    else:
        assert v["ratio"] == pytest.approx(ratio)
    assert v["moving"] == name.startswith(("wander", "chirp"))
    assert (v["moving_tone"] is None) == (not v["moving"])
    if name == "no pid":
        assert v["es_vs_pid"]["met"] is None and v["stable"]["met"] is True


def test_the_summary_counts_every_target_and_lists_every_miss_with_its_numbers() -> None:
    counts, misses = targets.summarise(DOC)
    assert counts["scenarios"] == 10 and counts["moving"] == 3
    assert counts["missed"] == 5 and counts["met"] == 5
    assert counts["missed_by_target"] == {"stable": 2, "es_vs_pid": 4, "moving_tone": 2}
    assert counts["judged_by_target"] == {"stable": 10, "es_vs_pid": 9, "moving_tone": 3}
    assert counts["limits"] == {"es_vs_pid": 1.05, "moving_tone": 0.5}
    assert [m["name"] for m in misses] == [
        "just above",
        "unstable",
        "failed",
        "wander above half",
        "chirp worse",
    ]
    chirp = misses[-1]
    assert chirp["pid_es_deg"] == 1.0 and chirp["adaptive_es_deg"] == 1.2
    assert targets.describe(chirp) == "Es 1.2 x PID > 1.05; moving tone: Es 1.2 x PID > 0.5"
    assert "diverged (not finite)" in targets.describe(misses[1])
    assert "no design" in targets.describe(misses[2])


def test_a_stored_verdict_is_used_as_it_is() -> None:
    """The summary reads each scenario's own ``targets`` entry (a JSON as written)."""
    stored = {**DOC[0], "targets": {**targets.judge(DOC[2]), "moving": False}}
    counts, misses = targets.summarise([stored])
    assert counts["missed"] == 1 and misses[0]["missed"] == ["es_vs_pid"]
