"""The tunings on disk: read back to the bit, written atomically, and any entry that is
not to be trusted (corrupt, truncated, foreign, another version, a bad value) ignored and
computed afresh."""

from __future__ import annotations

import json
import math
from collections.abc import Iterator
from pathlib import Path

import pytest

from controller import memo
from controller.design import Plant
from controller.impid import IMPIDTuning, Resonance
from controller.pid import PIDGains
from hil import tunecache
from tests.helpers.control import setup_at


@pytest.fixture
def folder(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[Path]:
    d = tmp_path / "tunings"
    monkeypatch.setenv(tunecache.FOLDER_ENV, str(d))
    monkeypatch.delenv(memo.SWITCH, raising=False)
    memo.clear_all()
    tunecache.forget()
    yield d
    memo.clear_all()
    tunecache.forget()


def _counting(monkeypatch: pytest.MonkeyPatch, name: str, *, fake: bool = False) -> list[int]:
    """Count the calls of the design ``name``; ``fake``: a quick stand-in with a result of
    awkward floats (the cache is under test here, not the design)."""
    calls = [0]
    real = getattr(tunecache, name)

    def stand_in(plant: Plant, *ws: object) -> object:
        g = PIDGains(-0.1 / 3 * plant.ts_s, -2e-3 / 7, -0.3 - 2**-45, 1.0 + 2**-52)
        if name == "tune_pid":
            return g
        t = IMPIDTuning((Resonance(0.3, 1e-3 / 3, -2.9),), ["none"], 0.5 + 2**-50, math.inf)
        return g, t

    def counted(*a: object, **kw: object) -> object:
        calls[0] += 1
        return stand_in(*a) if fake else real(*a, **kw)  # type: ignore[arg-type]

    monkeypatch.setattr(tunecache, name, counted)
    return calls


def _afresh() -> None:
    """A new worker: nothing in memory, only the folder."""
    memo.clear_all()
    tunecache.forget()


def test_a_pid_tuning_is_read_back_to_the_bit_by_another_process(
    folder: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    plant = setup_at(1.0).plant()
    calls = _counting(monkeypatch, "tune_pid")
    first = tunecache.tuned_pid(plant)
    files = list(folder.iterdir())
    assert calls[0] == 1 and len(files) == 1 and files[0].name.startswith("pid-")
    _afresh()
    again = tunecache.tuned_pid(plant)
    assert calls[0] == 1 and again == first  # PIDGains compares every float exactly
    assert not [f for f in folder.iterdir() if f.name.startswith(".tmp-")]
    tunecache.tuned_pid(setup_at(0.5).plant())  # another rate: another entry
    assert calls[0] == 2 and len(list(folder.iterdir())) == 2


def test_an_impid_design_is_read_back_whole(folder: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    plant = setup_at(1.0).plant()
    ws = (0.3, 1.2)
    gains, tuning = tunecache.designed_impid(plant, ws)
    assert tuning.terms
    calls = _counting(monkeypatch, "design_impid")
    _afresh()
    g2, t2 = tunecache.designed_impid(plant, ws)
    assert calls[0] == 0
    assert g2 == gains and t2.terms == tuning.terms and t2.refused == tuning.refused
    assert t2.modulus_margin == tuning.modulus_margin
    assert t2.delay_margin_samples == tuning.delay_margin_samples
    t2.refused.append("changed by a caller")
    assert "changed by a caller" not in tunecache.designed_impid(plant, ws)[1].refused


def _entry(folder: Path) -> tuple[Path, dict[str, object]]:
    (path,) = folder.iterdir()
    return path, json.loads(path.read_text())


def _bad_entries(doc: dict[str, object]) -> list[str]:
    v = dict(doc["value"])  # type: ignore[call-overload]
    out = ["", "{", "not json at all", "null", "[]", json.dumps(doc)[:-7]]
    for change in (
        {"version": tunecache.VERSION + 1},
        {"version": "1"},
        {"key": "0" * 64},
        {"kind": "impid"},
        {"value": {**v, "kp": float.hex(float("nan"))}},
        {"value": {**v, "ki": float.hex(float("inf"))}},
        {"value": {**v, "kd": 0.5}},  # a number, not its exact form
        {"value": {**v, "tf_s": float.hex(-1.0)}},
        {"value": {**v, "extra": "0x1p0"}},
        {"value": {k: x for k, x in v.items() if k != "kp"}},
        {"extra": 1},
    ):
        out.append(json.dumps({**doc, **change}))
    return out


def test_an_untrusted_pid_entry_is_ignored_recomputed_and_rewritten(
    folder: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    plant = setup_at(1.0).plant()
    calls = _counting(monkeypatch, "tune_pid", fake=True)
    good = tunecache.tuned_pid(plant)
    path, doc = _entry(folder)
    calls[0] = 0
    for i, text in enumerate(_bad_entries(doc)):
        path.write_text(text)
        _afresh()
        assert tunecache.tuned_pid(plant) == good, text
        assert calls[0] == i + 1, text  # computed afresh, never trusted
        assert json.loads(path.read_text()) == doc  # and written over
    path.write_bytes(b"\xff\xfe" * 10)  # not UTF-8
    _afresh()
    assert tunecache.tuned_pid(plant) == good


def test_an_impid_entry_with_a_bad_term_is_ignored(
    folder: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    plant = setup_at(1.0).plant()
    calls = _counting(monkeypatch, "design_impid", fake=True)
    good = tunecache.designed_impid(plant, (0.3,))
    path, doc = _entry(folder)
    calls[0] = 0
    value = doc["value"]
    assert isinstance(value, dict)
    for terms in ([["0x1p3", "0x1p0", "0x0p0"]], [["0x1p-2", "nan", "0x0p0"]], "x", [[1, 2, 3]]):
        bad = {**value, "tuning": {**value["tuning"], "terms": terms}}
        path.write_text(json.dumps({**doc, "value": bad}))
        _afresh()
        g, t = tunecache.designed_impid(plant, (0.3,))
        assert (g, t.terms) == (good[0], good[1].terms), terms
    assert calls[0] == 4


def test_nothing_is_written_without_a_folder_or_with_the_caches_off(
    folder: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    plant = setup_at(1.0).plant()
    _counting(monkeypatch, "tune_pid", fake=True)
    monkeypatch.setenv(memo.SWITCH, "off")
    tunecache.tuned_pid(plant)
    assert not folder.exists()
    monkeypatch.delenv(memo.SWITCH)
    monkeypatch.delenv(tunecache.FOLDER_ENV)
    assert tunecache.folder() is None
    tunecache.tuned_pid(plant)
    assert not folder.exists()


def test_a_folder_that_cannot_be_written_is_no_error(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    blocker = tmp_path / "a file"
    blocker.write_text("")
    monkeypatch.setenv(tunecache.FOLDER_ENV, str(blocker / "sub"))
    _counting(monkeypatch, "tune_pid", fake=True)
    _afresh()
    assert isinstance(tunecache.tuned_pid(setup_at(1.0).plant()), PIDGains)


def test_the_stored_form_is_exact_for_every_float() -> None:
    t = IMPIDTuning(
        terms=(Resonance(0.1 + 2**-40, 3e-7, -3.0),),
        refused=["x"],
        modulus_margin=0.5000000000000001,
        delay_margin_samples=float("inf"),
    )
    back = tunecache.tuning_from_json(tunecache.tuning_to_json(t))
    assert back.terms == t.terms and back.refused == t.refused
    assert (
        back.modulus_margin == t.modulus_margin
        and back.delay_margin_samples == t.delay_margin_samples
    )
