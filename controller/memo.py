"""Designs computed once per input: an exact key of a design function's arguments and a
bounded, lock-guarded in-memory cache (the tunings, the shaping, the H-infinity LMI).

A design here is a pure function of its arguments (numpy arrays, numbers, strings, tuples,
frozen dataclasses), so the same arguments give the same result to the bit and the result
can be kept. The key is a SHA-256 of a canonical byte string of the arguments: every
array's dtype, shape and bytes, every float's exact bits, every dataclass's class and
fields; an argument of any other type is not keyed and the design is computed afresh.
What a cache hands out is a deep copy, so a caller can never change what later callers get.

The lock guards the dictionary only: a design that two threads ask for at once may be
computed twice (the same result), never half-stored. No thread is started here.

``HIL_DESIGN_CACHE=off`` (also ``0``, ``no``, ``false``) turns every design cache off,
in memory and on disk: the designs are then computed afresh on every call, the oracle the
cached results are tested against.
"""

from __future__ import annotations

import copy
import dataclasses
import functools
import hashlib
import inspect
import os
import struct
from collections import OrderedDict
from collections.abc import Callable
from threading import Lock
from typing import Any, ParamSpec, TypeVar

import numpy as np

#: the environment variable that turns the design caches off
SWITCH = "HIL_DESIGN_CACHE"
_OFF = frozenset({"off", "0", "no", "false"})

P = ParamSpec("P")
R = TypeVar("R")


class Unkeyable(TypeError):
    """An argument whose exact value the key cannot hold (a function, an open file)."""


def enabled() -> bool:
    """The design caches are on (``HIL_DESIGN_CACHE`` is not ``off``)."""
    return os.environ.get(SWITCH, "on").strip().lower() not in _OFF


def _encode(v: Any, out: list[bytes]) -> None:
    # each value is tagged with its type, so 1, 1.0, True and "1" give different keys
    if isinstance(v, np.generic) and not isinstance(v, np.bool_ | np.float64):
        v = np.asarray(v)  # a numpy scalar keeps its dtype (float32 is not float64)
    if v is None:
        out.append(b"N")
    elif isinstance(v, bool | np.bool_):
        out.append(b"B1" if v else b"B0")
    elif isinstance(v, int):
        s = str(int(v)).encode()
        out.append(b"I%d:" % len(s) + s)
    elif isinstance(v, float):  # np.float64 too: the same bits
        out.append(b"F" + struct.pack("<d", float(v)))
    elif isinstance(v, complex):
        out.append(b"C" + struct.pack("<dd", v.real, v.imag))
    elif isinstance(v, str):
        s = v.encode()
        out.append(b"S%d:" % len(s) + s)
    elif isinstance(v, bytes):
        out.append(b"Y%d:" % len(v) + v)
    elif isinstance(v, np.ndarray):
        if v.dtype.hasobject:
            raise Unkeyable("an object array")
        a = np.ascontiguousarray(v)
        head = f"{a.dtype.str}{a.shape}".encode()
        out.append(b"A%d:" % len(head) + head + b"%d:" % a.nbytes + a.tobytes())
    elif isinstance(v, tuple | list):
        out.append(b"T%d(" % len(v) if isinstance(v, tuple) else b"L%d(" % len(v))
        for item in v:
            _encode(item, out)
        out.append(b")")
    elif isinstance(v, dict):
        out.append(b"D%d(" % len(v))
        for k in sorted(v, key=repr):
            _encode(k, out)
            _encode(v[k], out)
        out.append(b")")
    elif dataclasses.is_dataclass(v) and not isinstance(v, type):
        name = f"{type(v).__module__}.{type(v).__qualname__}".encode()
        out.append(b"O%d:" % len(name) + name + b"(")
        for f in dataclasses.fields(v):
            _encode(f.name, out)
            _encode(getattr(v, f.name), out)
        out.append(b")")
    else:
        raise Unkeyable(f"cannot key a {type(v).__name__}")


def key_of(name: str, /, *args: Any, **kwargs: Any) -> str:
    """The exact key of a call of ``name`` with these arguments (hex SHA-256); raises
    :class:`Unkeyable` for an argument it cannot hold exactly."""
    out: list[bytes] = []
    _encode((name, args, kwargs), out)
    return hashlib.sha256(b"".join(out)).hexdigest()


class Memo:
    """A bounded least-recently-used map from keys to results, safe across threads (one
    lock around the dictionary), handing out deep copies."""

    def __init__(self, maxsize: int) -> None:
        if maxsize < 1:
            raise ValueError("a memo needs maxsize >= 1")
        self.maxsize = maxsize
        self._d: OrderedDict[str, Any] = OrderedDict()
        self._lock = Lock()
        self.hits = 0  #: lookups answered from the memo
        self.misses = 0  #: lookups that were not

    def __len__(self) -> int:
        with self._lock:
            return len(self._d)

    def get(self, key: str) -> tuple[bool, Any]:
        """(found, a copy of the result)."""
        with self._lock:
            if key not in self._d:
                self.misses += 1
                return False, None
            self._d.move_to_end(key)
            self.hits += 1
            value = self._d[key]
        return True, copy.deepcopy(value)

    def put(self, key: str, value: Any) -> None:
        """Keep a copy of ``value`` (the least recently used goes past ``maxsize``)."""
        kept = copy.deepcopy(value)
        with self._lock:
            self._d[key] = kept
            self._d.move_to_end(key)
            while len(self._d) > self.maxsize:
                self._d.popitem(last=False)

    def clear(self) -> None:
        with self._lock:
            self._d.clear()
            self.hits = self.misses = 0


#: every memo made by :func:`memoised`, by the qualified name of its function
MEMOS: dict[str, Memo] = {}


def memoised(maxsize: int) -> Callable[[Callable[P, R]], Callable[P, R]]:
    """Decorate a pure design function: its results kept in a :class:`Memo` of
    ``maxsize`` entries, keyed exactly by its arguments (computed afresh, and not kept,
    when an argument cannot be keyed or the caches are off)."""

    def wrap(fn: Callable[P, R]) -> Callable[P, R]:
        name = f"{fn.__module__}.{fn.__qualname__}"
        memo = MEMOS.setdefault(name, Memo(maxsize))
        sig = inspect.signature(fn)

        @functools.wraps(fn)
        def cached(*args: P.args, **kwargs: P.kwargs) -> R:
            if not enabled():
                return fn(*args, **kwargs)
            try:
                # the arguments as bound, defaults filled: f(x) and f(x, k=default) agree
                bound = sig.bind(*args, **kwargs)
                bound.apply_defaults()
                key = key_of(name, **bound.arguments)
            except TypeError:  # unkeyable, or a bad call: the function says what is wrong
                return fn(*args, **kwargs)
            found, value = memo.get(key)
            if found:
                return value
            value = fn(*args, **kwargs)
            memo.put(key, value)
            return copy.deepcopy(value)

        cached.memo = memo  # type: ignore[attr-defined]
        return cached

    return wrap


def uncached(fn: Callable[P, R]) -> Callable[P, R]:
    """The design function under a :func:`memoised` decorator (benchmarks time it)."""
    inner: Callable[P, R] = getattr(fn, "__wrapped__", fn)
    return inner


def clear_all() -> None:
    """Empty every memo (tests; a process that wants the designs afresh)."""
    for memo in MEMOS.values():
        memo.clear()
