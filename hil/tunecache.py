"""The PID and internal-model PID tunings kept on disk, so that a sweep's workers tune
each (hull, rate, tones) once between them.

The folder is named by ``HIL_TUNE_CACHE`` (``hil sweep --tune-cache DIR`` sets it for its
workers); unset, or with the design caches off (``HIL_DESIGN_CACHE=off``,
:mod:`controller.memo`), nothing is read or written. One entry is one JSON file, named by
its key: a SHA-256 of the design's exact arguments (:func:`controller.memo.key_of`) and of
what else its result depends on (the source of the design modules, the numpy, scipy and
Python versions), so an entry made by other code is never found. Floats are stored as
their exact hexadecimal form, so a result read back is the result computed, to the bit.

An entry is written to a temporary file in the folder and renamed into place (atomic:
two workers writing the same entry leave one whole file). An entry is trusted only if it
parses, has this :data:`VERSION`, repeats its own key and kind, and every value has its
type and range; anything else (truncated, corrupt, foreign, from an older version) is
ignored, computed afresh and written over.
"""

from __future__ import annotations

import functools
import hashlib
import inspect
import json
import math
import os
import platform
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import scipy

from controller import design, impid, memo, pid, poly
from controller.design import Plant
from controller.impid import IMPIDTuning, Resonance, design_impid
from controller.pid import PIDGains, tune_pid

#: the environment variable naming the folder
FOLDER_ENV = "HIL_TUNE_CACHE"
#: the entries' format; an entry of any other version is ignored
VERSION = 1
#: an entry larger than this is not read
MAX_BYTES = 64_000
#: at most this many refusal lines, each at most this long, in an IMPID entry
MAX_REFUSED, MAX_LINE = 64, 500

#: the tunings read or computed in this process (the disk is read once per key)
_MEM = memo.Memo(128)


def forget() -> None:
    """Forget the tunings this process has read or computed (the disk stays)."""
    _MEM.clear()


def folder() -> Path | None:
    """The cache folder in force, or None (no disk cache)."""
    raw = os.environ.get(FOLDER_ENV, "").strip()
    if not raw or not memo.enabled():
        return None
    return Path(raw)


@functools.cache
def code_stamp() -> str:
    """What a tuning depends on besides its arguments: the design modules' source and the
    numeric libraries' versions ("" when the source cannot be read: no disk cache then)."""
    h = hashlib.sha256()
    try:
        for mod in (pid, impid, design, poly, memo):
            h.update(inspect.getsource(mod).encode())
    except (OSError, TypeError):
        return ""
    h.update(f"{np.__version__} {scipy.__version__} {platform.python_version()}".encode())
    return h.hexdigest()


def _hex(v: float) -> str:
    return float(v).hex()


def _float(
    v: Any, *, lo: float = -math.inf, hi: float = math.inf, nan: bool = False, inf: bool = False
) -> float:
    """A stored float, checked: its type, NaN and infinity (unless allowed), its range."""
    if not isinstance(v, str) or len(v) > 40:
        raise ValueError("a float is stored as its hex string")
    x = float.fromhex(v)
    if math.isnan(x):
        if nan:
            return x
        raise ValueError("NaN where a number is needed")
    if math.isinf(x) and not inf:
        raise ValueError("infinite where a finite number is needed")
    if not lo <= x <= hi:
        raise ValueError("out of range")
    return x


def _gains_json(g: PIDGains) -> dict[str, str]:
    return {"kp": _hex(g.kp), "ki": _hex(g.ki), "kd": _hex(g.kd), "tf_s": _hex(g.tf_s)}


def _gains(v: Any) -> PIDGains:
    if not isinstance(v, dict) or set(v) != {"kp", "ki", "kd", "tf_s"}:
        raise ValueError("PID gains need kp, ki, kd, tf_s")
    f = {k: _float(v[k]) for k in ("kp", "ki", "kd", "tf_s")}
    return PIDGains(**f)  # its own checks: finite, tf_s > 0


def tuning_to_json(t: IMPIDTuning) -> dict[str, Any]:
    """The stored form of an IMPID tuning (every float exact)."""
    return {
        "terms": [[_hex(r.w_rad), _hex(r.k), _hex(r.phi)] for r in t.terms],
        "refused": list(t.refused),
        "modulus_margin": _hex(t.modulus_margin),
        "delay_margin_samples": _hex(t.delay_margin_samples),
    }


def tuning_from_json(v: Any) -> IMPIDTuning:
    """An IMPID tuning from its stored form, every value checked (ValueError if not)."""
    if not isinstance(v, dict) or set(v) != {
        "terms", "refused", "modulus_margin", "delay_margin_samples"
    }:  # fmt: skip
        raise ValueError("an IMPID tuning needs terms, refused and its margins")
    terms, refused = v["terms"], v["refused"]
    if not isinstance(terms, list) or len(terms) > 8:
        raise ValueError("terms")
    if not isinstance(refused, list) or len(refused) > MAX_REFUSED:
        raise ValueError("refused")
    if not all(isinstance(s, str) and len(s) <= MAX_LINE for s in refused):
        raise ValueError("refused")
    res = []
    for t in terms:
        if not isinstance(t, list) or len(t) != 3:
            raise ValueError("a term is [w, k, phi]")
        w = _float(t[0], lo=0.0, hi=math.pi)
        res.append(Resonance(w, _float(t[1]), _float(t[2], lo=-4 * math.pi, hi=4 * math.pi)))
    return IMPIDTuning(
        terms=tuple(res),
        refused=list(refused),
        modulus_margin=_float(v["modulus_margin"], lo=0.0, nan=True, inf=True),
        delay_margin_samples=_float(v["delay_margin_samples"], lo=0.0, nan=True, inf=True),
    )


def _read(path: Path, key: str, kind: str) -> Any:
    """The entry's value, or None if it is missing or not to be trusted."""
    try:
        if path.stat().st_size > MAX_BYTES:
            return None
        doc = json.loads(path.read_text(encoding="utf-8"))
        if not isinstance(doc, dict) or set(doc) != {"version", "key", "kind", "value"}:
            return None
        if doc["version"] != VERSION or doc["key"] != key or doc["kind"] != kind:
            return None
        v = doc["value"]
        if kind == "pid":
            return _gains(v)
        if not isinstance(v, dict) or set(v) != {"gains", "tuning"}:
            return None
        return (_gains(v["gains"]), tuning_from_json(v["tuning"]))
    except (OSError, ValueError, TypeError, UnicodeDecodeError, OverflowError):
        return None


def _write(path: Path, key: str, kind: str, value: Any) -> None:
    """Write the entry atomically; a folder that cannot be written is no error."""
    if kind == "pid":
        body: Any = _gains_json(value)
    else:
        body = {"gains": _gains_json(value[0]), "tuning": tuning_to_json(value[1])}
    text = json.dumps({"version": VERSION, "key": key, "kind": kind, "value": body})
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".tmp-", suffix=".json")
        try:
            with os.fdopen(fd, "w", encoding="utf-8") as f:
                f.write(text)
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, path)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
    except OSError:
        return


def _cached(kind: str, args: tuple[Any, ...], compute: Any) -> Any:
    if not memo.enabled():
        return compute()
    key = memo.key_of(f"hil.tunecache.{kind}", code_stamp(), VERSION, *args)
    found, value = _MEM.get(key)
    if found:
        return value
    where = folder() if code_stamp() else None
    path = where / f"{kind}-{key}.json" if where is not None else None
    value = _read(path, key, kind) if path is not None else None
    if value is None:
        value = compute()
        if path is not None:
            _write(path, key, kind, value)
    _MEM.put(key, value)
    return value


def tuned_pid(plant: Plant) -> PIDGains:
    """:func:`controller.pid.tune_pid` of ``plant`` (its defaults), kept on disk."""
    got: PIDGains = _cached("pid", (plant,), lambda: tune_pid(plant))
    return got


def designed_impid(plant: Plant, ws: tuple[float, ...]) -> tuple[PIDGains, IMPIDTuning]:
    """:func:`controller.impid.design_impid` of ``plant`` for the tones ``ws`` (rad/sample,
    its defaults), kept on disk; the caller gets its own copy."""
    got: tuple[PIDGains, IMPIDTuning] = _cached(
        "impid", (plant, tuple(float(w) for w in ws)), lambda: design_impid(plant, ws)
    )
    return got
