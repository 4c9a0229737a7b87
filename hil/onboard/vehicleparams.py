"""The vehicle's parameters (PARAM_VALUE's list): names, ranges, and what each does.

Names and ranges are an interface operators' scripts depend on (docs/operations.md has
the table); a change here updates it.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable

from hil.config import REF_RATE_MAX_DPS
from hil.onboard.paramlink import Param, ParamStore
from hil.onboard.supervisor import Supervisor
from protocols.codec import FAULTS


def _setter(fn: Callable[[str, float], None], name: str) -> Callable[[float], None]:
    return lambda v: fn(name, v)


def _pole_setter(sup: Supervisor, field_name: str) -> Callable[[float], None]:
    return lambda v: sup.set_poles(**{field_name: v})


def _prepare_gain(sup: Supervisor, name: str) -> Callable[[float], Callable[[], None]]:
    return lambda v: sup.prepare_pid_gain(name, v)


def _redesign(sup: Supervisor, name: str) -> Callable[[float], str]:
    return lambda v: sup.request_redesign(name, v)


def vehicle_params(
    sup: Supervisor, lock: threading.Lock, inject_fault: Callable[[float], None]
) -> ParamStore:
    """Every parameter an operator may read or set, in PARAM_VALUE's order, each with its
    range, what applying it does, and its check (``prepare``: checked on the model, off
    the loop's lock) or its redesign (``request``: designed off the loop, installed at a
    tick). ``lock`` is the loop's: a value is applied under it."""
    store = ParamStore(lock=lock)
    store.add(
        Param(
            "PITCH_REF_DEG",
            math.degrees(sup.reference_rad),
            -45.0,
            45.0,
            lambda v: sup.set_operator_reference(math.radians(v)),
            "pitch reference (refused where no trim is or the PID fails a margin)",
            prepare=lambda v: sup.prepare_reference(math.radians(v)),
        )
    )
    store.add(
        Param(
            "PITCH_REF_RATE",
            sup.reference_rate_dps(),
            0.1,
            REF_RATE_MAX_DPS,
            lambda v: sup.set_reference_rate(v),
            "the reference's slew-rate limit, deg/s (refused where its ramp asks more"
            " than a quarter of the slider's speed limit on the model)",
            prepare=lambda v: sup.prepare_reference_rate(v),
        )
    )
    store.add(
        Param(
            "STALE_PERIODS",
            sup.cfg.stale_periods,
            1.0,
            100.0,
            lambda v: sup.set_stale_periods(v),
            "pitch older than this many periods is stale",
        )
    )
    store.add(
        Param(
            "RS_TONE_HZ",
            sup.cfg.rs_disturbance_hz,
            1e-4,
            100.0,
            sup.set_rs_tone,
            "mode RS's known tone (below Nyquist)",
            request=_redesign(sup, "RS_TONE_HZ"),
        )
    )
    store.add(Param("SIM_FAULT", 0.0, 0.0, float(len(FAULTS)), inject_fault, "simulator fault"))
    for name in ("PID_KP", "PID_KI", "PID_KD"):
        store.add(
            Param(
                name,
                sup.pid_gain(name),
                -1.0,
                0.0,
                _setter(sup.set_pid_gain, name),
                prepare=_prepare_gain(sup, name),
            )
        )
    poles = sup.setup.poles
    for name, field_name, value, lo, hi in (
        ("POLE_WN", "wn_rad_s", poles.wn_rad_s, 0.05, 5.0),
        ("POLE_ZETA", "zeta", poles.zeta, 0.1, 2.0),
        ("POLE_AUX_RATE", "aux_rate_rad_s", poles.aux_rate_rad_s, 0.1, 10.0),
    ):
        store.add(
            Param(
                name,
                value,
                lo,
                hi,
                _pole_setter(sup, field_name),
                "central poles",
                request=_redesign(sup, name),
            )
        )
    store.add(
        Param(
            "RLS_LAMBDA",
            sup.rls_lambda(),
            0.9,
            1.0,
            lambda v: sup.set_rls_lambda(v),
            "forgetting",
        )
    )
    store.add(
        Param(
            "PARAM_UNSAVED",
            0.0,
            0.0,
            0.0,
            doc="settings applied but not yet on disk (read-only; 0: all saved)",
            readonly=True,
        )
    )
    return store
