"""The design caches: exact keys, a bounded least-recently-used memo safe across threads
that hands out copies, the tunings and the shaping computed once per input, the switch."""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest
import scipy.optimize

from controller import impid, memo, pid
from controller.design import Plant
from controller.impid import design_impid
from controller.pid import PIDGains, tune_pid
from controller.shaping import ShapingSpec


@pytest.fixture(autouse=True)
def _fresh(monkeypatch: pytest.MonkeyPatch) -> Iterator[None]:
    monkeypatch.delenv(memo.SWITCH, raising=False)
    memo.clear_all()
    yield
    memo.clear_all()


def test_the_key_holds_every_bit_and_type_of_the_arguments() -> None:
    k = memo.key_of
    a = np.array([1.0, 2.0])
    assert k("f", a) == k("f", np.array([1.0, 2.0]))
    assert k("f", a) != k("f", np.array([1.0, np.nextafter(2.0, 3.0)]))  # the last bit
    assert k("f", a) != k("f", a.astype(np.float32))  # the dtype
    assert k("f", a) != k("f", a.reshape(2, 1))  # the shape
    assert len({k("f", 1), k("f", 1.0), k("f", True), k("f", "1")}) == 4
    assert k("f", 0.0) != k("f", -0.0)
    assert k("f", np.float64(0.1)) == k("f", 0.1) != k("f", np.float32(0.1))
    assert k("f", (1, 2)) != k("f", [1, 2]) != k("f", (1, (2,)))
    assert k("f", 1) != k("g", 1)
    assert k("f", ShapingSpec()) == k("f", ShapingSpec())
    assert k("f", ShapingSpec()) != k("f", ShapingSpec(ms=1.8000000000000003))
    with pytest.raises(memo.Unkeyable):
        k("f", lambda w: w)
    with pytest.raises(memo.Unkeyable):
        k("f", np.array([object()]))


def test_the_memo_is_bounded_least_recently_used_and_hands_out_copies() -> None:
    m = memo.Memo(2)
    m.put("a", [1])
    m.put("b", [2])
    assert m.get("a") == (True, [1])  # a is now the most recent
    m.put("c", [3])
    assert m.get("b") == (False, None) and len(m) == 2
    _, got = m.get("a")
    got.append(99)  # a caller changes its copy ...
    assert m.get("a") == (True, [1])  # ... never the kept one
    with pytest.raises(ValueError, match="maxsize"):
        memo.Memo(0)


def test_the_memo_stays_whole_under_many_threads() -> None:
    m = memo.Memo(50)

    def work(i: int) -> int:
        bad = 0
        for j in range(400):
            key = str((i * 7 + j) % 120)
            m.put(key, [key])
            found, v = m.get(key)
            bad += found and v != [key]
        return bad

    with ThreadPoolExecutor(8) as pool:
        assert sum(pool.map(work, range(8))) == 0
    assert len(m) == 50


def _count_minimize(monkeypatch: pytest.MonkeyPatch) -> list[int]:
    calls = [0]
    real = scipy.optimize.minimize

    def counted(*a: object, **kw: object) -> object:
        calls[0] += 1
        return real(*a, **kw)  # type: ignore[call-overload]

    monkeypatch.setattr(pid.scipy.optimize, "minimize", counted)
    return calls


def test_a_pid_tuning_is_computed_once_per_input(
    plant: Plant, monkeypatch: pytest.MonkeyPatch
) -> None:
    calls = _count_minimize(monkeypatch)
    first = tune_pid(plant)
    assert tune_pid(plant) == first and tune_pid(plant, min_modulus_margin=0.5) == first
    assert calls[0] == 1  # the default given or not: the same input
    other = tune_pid(plant, min_modulus_margin=0.6)
    assert calls[0] == 2 and other != first
    shifted = dataclasses.replace(plant, b=plant.b * (1.0 + 2**-50))  # one bit of the hull
    tune_pid(shifted)
    assert calls[0] == 3


def test_the_switch_turns_the_caches_off_with_the_same_results(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    from tests.helpers.control import setup_at

    p = setup_at(1.0).plant()
    calls = _count_minimize(monkeypatch)
    cached = tune_pid(p)
    monkeypatch.setenv(memo.SWITCH, "off")
    assert not memo.enabled()
    assert tune_pid(p) == cached and tune_pid(p) == cached
    assert calls[0] == 3  # each afresh


def test_an_impid_design_is_kept_and_its_callers_cannot_change_it(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    from tests.helpers.control import setup_at

    p = setup_at(1.0).plant()
    ws = (0.3,)
    calls = [0]
    real = impid.tune_impid

    def counted(*a: object, **kw: object) -> impid.IMPIDTuning:
        calls[0] += 1
        return real(*a, **kw)  # type: ignore[arg-type]

    monkeypatch.setattr(impid, "tune_impid", counted)
    gains, tuning = design_impid(p, ws)
    n = calls[0]
    tuning.refused.append("a caller's own note")
    tuning.terms = ()
    gains2, tuning2 = design_impid(p, ws)
    assert calls[0] == n  # from the memo
    assert gains2 == gains and isinstance(gains2, PIDGains)
    assert "a caller's own note" not in tuning2.refused and tuning2.terms
