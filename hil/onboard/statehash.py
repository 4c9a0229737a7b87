"""The state hash of the tick record: a digest of everything in the supervisor that decides
a command.

The supervisor is serialised as an object graph through Python's own state protocol
(the pickle protocol's ``__reduce_ex__`` and ``__getstate__``: the instance's attributes
and slots, a slotted dataclass's field values, at C speed), so nothing is left out by a
hand-kept list: the mode
and its pending and automatic successors, the last command, pitch and sample time, the
reference and its step allowance, the health monitor's window and counters, the bus
state's memory, the sensor check's filters and counters, and in every controller the RST
law's memories, the PID's integrator and derivative, the tone tracker's stages and the
estimator's covariance, the RLS states, the schedule's trim, hold and cache, the staged
changes, and the background jobs under way (their name, start and due tick: what the
replay installs where).

Left out, as they decide nothing or differ between a run and its replay by nature:
where jobs run (:class:`~controller.adaptive.jobs.Background`, executors, futures: a
job's result lands at its logged tick either way), callbacks, locks, and the names a
class lists in ``NOT_STATE`` (the supervisor's operator messages).

Frozen dataclasses (the central loop, the plant, configurations, tones: snapshots never
changed in place) are digested once and remembered by identity while they live in a
bounded table, which keeps a tick's hash to a fraction of a millisecond. A ``set`` in
the state would iterate in an order that depends on the process's hash seed (strings):
none is in it, and a golden run replayed in another process would show one.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import io
import pickle
import threading
from concurrent.futures import Executor, Future
from typing import Any

import numpy as np

from controller.adaptive.jobs import Background

__all__ = ["StateDigest", "state_hash"]

_SKIP_TYPES: tuple[type, ...] = (Background, Executor, Future, type(threading.Lock()))
#: frozen snapshots remembered at most (a redesign makes a few; a run makes thousands)
MEMO_MAX = 4096
_PROTOCOL = 5
# how each type is written: the pickle protocol's own way (a container, an enum, a
# deque), its instance state alone (a plain object: no class name, one marker), left out,
# a frozen snapshot (its digest), an array (dtype, shape, bytes), with the class's
# NOT_STATE dropped, a class by its name
_DEFAULT, _PLAIN, _SKIP, _FROZEN, _ARRAY, _FILTERED, _CLASS = range(7)


def _kind(t: type) -> int:
    if issubclass(t, type):
        return _CLASS
    if issubclass(t, _SKIP_TYPES) or any("__call__" in vars(c) for c in t.__mro__):
        return _SKIP  # where jobs run, a lock; a function, a bound method, a partial
    if issubclass(t, np.ndarray):
        return _ARRAY
    params = getattr(t, "__dataclass_params__", None)
    if params is not None and params.frozen:
        return _FROZEN
    if _skipped(t):
        return _FILTERED
    if t.__reduce_ex__ is object.__reduce_ex__ and t.__reduce__ is object.__reduce__:
        return _PLAIN
    return _DEFAULT


def _o(*_: object) -> None:
    """Stands in the hash for an object's class, or for what it leaves out (never called)."""


def _array(dtype: str, shape: tuple[int, ...], data: bytes) -> None:
    """Stands for an array in the hash (never called)."""


_MARKERS = (_o, _array)


class _Pickler(pickle.Pickler):
    def __init__(self, file: io.BytesIO, digest: StateDigest) -> None:
        super().__init__(file, protocol=_PROTOCOL)
        # no memo: pickle's memo writes a second reference to one object as a back
        # reference, so two equal strings hashed differently when one run shared them
        # (a design from the cache) and the other did not (one from the worker process)
        self.fast = True
        self.digest = digest

    def reducer_override(self, obj: Any) -> Any:
        t = type(obj)
        kind = _KINDS.get(t)
        if kind is None:
            kind = _KINDS[t] = _kind(t)
        if kind == _PLAIN:
            return (_o, (), obj.__getstate__())
        if kind == _DEFAULT:
            return NotImplemented
        if kind == _FILTERED:
            return (_o, (), _filtered(obj))
        if kind == _ARRAY:
            return (_array, (obj.dtype.str, obj.shape, np.ascontiguousarray(obj).tobytes()))
        if kind == _FROZEN:
            return (_o, (self.digest.frozen(obj),))
        if kind == _CLASS:  # by its name, cheaper than pickle's look-up of a global
            return NotImplemented if obj in _MARKERS else (_o, (obj.__qualname__,))
        if obj in _MARKERS:
            return NotImplemented
        return (_o, ())


_KINDS: dict[type, int] = {}


def _skipped(t: type) -> frozenset[str]:
    """The names a class's digest leaves out: its ``NOT_STATE`` and its cached properties
    (computed from the rest when first asked for: in the state or not by when)."""
    got = _SKIPS.get(t)
    if got is None:
        cached = {
            name
            for c in t.__mro__
            for name, v in vars(c).items()
            if isinstance(v, functools.cached_property)
        }
        got = _SKIPS[t] = frozenset(getattr(t, "NOT_STATE", ())) | cached
    return got


_SKIPS: dict[type, frozenset[str]] = {}


def _filtered(obj: Any) -> dict[str, Any]:
    """``obj``'s state without the names :func:`_skipped` gives for its class."""
    skip = _skipped(type(obj))
    state = obj.__getstate__()
    if isinstance(state, list):  # a slotted dataclass: its fields' values
        names = [f.name for f in dataclasses.fields(obj)]
        state = dict(zip(names, state, strict=True))
    elif isinstance(state, tuple):  # (dict, slots)
        state = {**(state[0] or {}), **(state[1] or {})}
    return {k: v for k, v in state.items() if k not in skip}


class StateDigest:
    """Digests object graphs (see the module's docstring); one per tick record, as its
    table of frozen snapshots is what makes it cheap."""

    __slots__ = ("_memo", "memo_max")

    def __init__(self, *, memo_max: int = MEMO_MAX) -> None:
        # id -> (the object, kept alive so its id is not reused, and its digest)
        self._memo: dict[int, tuple[Any, bytes]] = {}
        self.memo_max = memo_max  #: snapshots remembered at most (the oldest forgotten)

    def _dump(self, obj: Any) -> bytes:
        buf = io.BytesIO()
        _Pickler(buf, self).dump(obj)
        return buf.getvalue()

    def hexdigest(self, obj: Any) -> str:
        """16 hex digits (BLAKE2b-64) of ``obj``'s state."""
        return hashlib.blake2b(self._dump(obj), digest_size=8).hexdigest()

    def frozen(self, obj: Any) -> bytes:
        """The digest of a frozen snapshot, made once while it lives: a pure function of
        its fields but those its class lists in ``NOT_STATE`` (a snapshot's caches, which
        fill as it is asked), so it is the same whenever it is made (when the table
        forgets it, or in a run that made the snapshot afresh rather than from a cache)."""
        got = self._memo.get(id(obj))
        if got is None or got[0] is not obj:
            state = (type(obj).__qualname__, _filtered(obj))  # its fields, not itself again
            got = (obj, hashlib.blake2b(self._dump(state), digest_size=16).digest())
            if len(self._memo) >= self.memo_max:
                self._memo.pop(next(iter(self._memo)))
            self._memo[id(obj)] = got
        return got[1]


def state_hash(sup: Any, digest: StateDigest | None = None) -> str:
    """16 hex digits of everything in ``sup`` that decides the next commands (see the
    module's docstring). Taken after each tick's learning; ``digest``: the record's own
    (its table of snapshots makes the hash cheap), else a fresh one."""
    return (digest or StateDigest()).hexdigest(sup)
