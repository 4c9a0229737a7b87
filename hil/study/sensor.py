"""The silent-sensor-fault check over an offline run: would it have tripped?

The sweep runs :class:`controller.sensorcheck.PitchCheck` over each run's samples as the
vehicle would see them (the measured pitch, the rate as the CAN frame carries it, the
commands sent), so a threshold that trips on a healthy sensor shows in the sweep's JSON
(``sensor_trips``) and CI catches it.
"""

from __future__ import annotations

from typing import Any

from controller.sensorcheck import PitchCheck, check_config
from hil.controllers import LoopSetup
from hil.study.sim import SimResult
from protocols.codec import PitchState, signal_range, wire_rates


def pitch_check(setup: LoopSetup) -> PitchCheck:
    """The vehicle's check for the model ``setup`` designs on (its start trim)."""
    plant = setup.plant()
    wire_max = signal_range(PitchState, "rate_rad_s")[1]  # the frame's PitchRate range
    return PitchCheck(
        check_config(setup.ts_s, plant.a, plant.b, plant.d, rate_wire_max_rad_s=wire_max)
    )


def sensor_trips(res: SimResult, setup: LoopSetup) -> dict[str, Any]:
    """Trips of the check over a healthy run, the first one's time and reason, and the
    largest statistic / threshold of each check (JSON-ready)."""
    check = pitch_check(setup)
    rates = wire_rates(res.rate).tolist()
    y, u, t = res.y.tolist(), res.u.tolist(), res.t.tolist()
    first: dict[str, Any] | None = None
    u_prev = res.u_trim_m
    for k in range(len(y)):
        trip = check.step(y[k], rates[k], u_prev)
        u_prev = u[k]
        if trip is not None and first is None:
            first = {"t_s": t[k], "check": trip.check, "text": trip.text}
    return {
        "sensor_trips": check.trips,
        "sensor_first_trip": first,
        "sensor_peaks": {k: round(v, 4) for k, v in check.peaks.items()},
    }
