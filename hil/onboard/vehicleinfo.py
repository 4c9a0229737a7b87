"""What the vehicle says of itself to a ground station and on its bus: the state in the
HEARTBEAT, SYS_STATUS's sensor bits, AUTOPILOT_VERSION, and CONTROLLER_HEARTBEAT's State.

One judgement, from the supervisor's own view at a tick (:func:`judge`), feeds all of
them, so the heartbeat, SYS_STATUS and the CAN heartbeat never disagree:

* **BOOT** until the board's first pitch sample arrives (DBC State 0);
* **STANDBY**: parked in FAILSAFE by choice (start-up, or an operator's request) with
  the sensor and the board healthy (DBC State 2, failsafe);
* **ACTIVE**: a control mode in force, the one the operator asked for (DBC 1, running);
* **CRITICAL**: FAILSAFE while the operator's mode is another (a stale sensor, a board
  fault, a lost bus or a controller fault took the vehicle out of it) or while the
  sensor or the board is unhealthy, or a fallback the health monitor chose in place of
  the operator's mode (DBC 2, or 3, fault, when the controller itself failed; 1 in the
  fallback, which is running).

SYS_STATUS's sensor bits (present / enabled / healthy), as docs/mavlink.md lists them:
the pitch sensor (an AHRS giving pitch and pitch rate) is ``3D_GYRO | 3D_ACCEL | AHRS``;
the actuator board (the slider) is ``MOTOR_OUTPUTS``; the controller is
``ATTITUDE_STABILIZATION | ANGULAR_RATE_CONTROL`` (enabled in a control mode);
``PREARM_CHECK`` is healthy when a control mode can be entered now. The CAN link has no
bit of its own: both the sensor and the board are reached over it (a bus-off makes both
unhealthy) and its error frames are SYS_STATUS's ``errors_comm``.
"""

from __future__ import annotations

import contextlib
import hashlib
import importlib.metadata
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pymavlink.dialects.v20 import all as mavlink

from hil.onboard.supervisor import Supervisor
from protocols.modes import Mode

SENSOR_BITS = (
    mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO
    | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | mavlink.MAV_SYS_STATUS_AHRS
)
BOARD_BITS = mavlink.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
CONTROLLER_BITS = (
    mavlink.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
    | mavlink.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
)
PREARM_BITS = mavlink.MAV_SYS_STATUS_PREARM_CHECK
PRESENT = SENSOR_BITS | BOARD_BITS | CONTROLLER_BITS | PREARM_BITS

#: CONTROLLER_HEARTBEAT's State as the DBC defines it
CAN_BOOT, CAN_RUNNING, CAN_FAILSAFE, CAN_FAULT = 0, 1, 2, 3

#: failsafe reasons that are the controller's own failure (DBC State 3)
CONTROLLER_FAULTS = ("controller:", "redesign failed")


@dataclass(frozen=True, slots=True)
class Health:
    """The vehicle's state at one tick, as every message reports it."""

    state: int  # MAV_STATE_*
    can_state: int  # CONTROLLER_HEARTBEAT State (CAN_*)
    present: int  # SYS_STATUS onboard_control_sensors_present
    enabled: int
    healthy: int


def judge(sup: Supervisor, t_s: float) -> Health:
    """The state, bits and CAN State from what the supervisor knows at ``t_s``."""
    booting = sup.last_sample_t_s == -math.inf
    bus_off = sup.bus_state == "bus_off"
    st = sup.last_status
    fresh = sup.sensor_fresh(t_s) and not bus_off
    controlling = sup.mode != Mode.FAILSAFE
    held = not controlling and sup.intended != Mode.FAILSAFE
    sensor_ok = fresh and not (st is not None and st.sensor_fault)
    if held and sup.failsafe_reason.startswith("sensor:"):
        sensor_ok = False  # the silent-fault check holds it there: the sensor is suspect
    board_ok = (
        st is not None
        and not bus_off
        and not (st.slider_fault or st.bus_fault or st.watchdog_fault)
    )
    # FAILSAFE is a fault while the operator's mode is another (a fault took it out of
    # it) or while what it needs is unhealthy; parked by choice with all well: standby
    fault = not controlling and (held or not (sensor_ok and board_ok))
    controller_failed = held and sup.failsafe_reason.startswith(CONTROLLER_FAULTS)
    fallback = controlling and sup.intended not in (sup.mode, Mode.FAILSAFE)
    controller_ok = not controller_failed and not fallback and not sup.design_errors
    healthy = (
        (SENSOR_BITS if sensor_ok else 0)
        | (BOARD_BITS if board_ok else 0)
        | (CONTROLLER_BITS if controller_ok else 0)
        | (PREARM_BITS if sensor_ok and board_ok else 0)
    )
    enabled = SENSOR_BITS | BOARD_BITS | PREARM_BITS | (CONTROLLER_BITS if controlling else 0)
    if booting:
        state, can = mavlink.MAV_STATE_BOOT, CAN_BOOT
    elif fault or fallback:
        state = mavlink.MAV_STATE_CRITICAL
        can = CAN_FAULT if controller_failed else CAN_FAILSAFE if not controlling else CAN_RUNNING
    elif controlling:
        state, can = mavlink.MAV_STATE_ACTIVE, CAN_RUNNING
    else:
        state, can = mavlink.MAV_STATE_STANDBY, CAN_FAILSAFE
    return Health(state, can, PRESENT, enabled, healthy)


def publish(tm: Any, judged: Health, latency_us: Sequence[float], ts_s: float) -> None:
    """The judgement into the loop's Telemetry (hil.onboard.groundlink.Telemetry), and
    the load: the last tick's sample-to-setpoint time as a share of the period (per
    mille, SYS_STATUS's unit)."""
    tm.system_state = judged.state
    tm.sensors_present, tm.sensors_enabled = judged.present, judged.enabled
    tm.sensors_health = judged.healthy
    if latency_us:
        tm.load_permille = int(min(1000.0, max(0.0, latency_us[-1] / (ts_s * 1e3))))


def _version_number(text: str) -> int:
    """``"0.1.0"`` -> major << 24 | minor << 16 | patch << 8 | FIRMWARE_VERSION_TYPE."""
    major, minor, patch = (
        min(int(p), 255) if p.isdigit() else 0 for p in [*text.split("."), "0", "0", "0"][:3]
    )
    return major << 24 | minor << 16 | patch << 8 | mavlink.FIRMWARE_VERSION_TYPE_OFFICIAL


def _uid() -> tuple[int, list[int]]:
    """A stable id of this computer (/etc/machine-id hashed; 0 where there is none)."""
    raw = b""
    with contextlib.suppress(OSError):
        raw = Path("/etc/machine-id").read_bytes().strip()
    if not raw:
        return 0, [0] * 18
    digest = hashlib.sha256(b"petrel-hil " + raw).digest()
    return int.from_bytes(digest[:8], "little"), list(digest[8:26])


def package_version() -> str:
    try:
        return importlib.metadata.version("petrel-hil")
    except importlib.metadata.PackageNotFoundError:
        return "0.0.0"


CAPABILITIES = (
    mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
    | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST
)


def autopilot_version() -> Any:
    """AUTOPILOT_VERSION: MAVLink 2, float parameters (every value is REAL32, so the
    byte-wise and C-cast encodings agree), the package's version, this computer's id
    (no git hash in the custom versions: ground stations read those as one)."""
    version = package_version()
    number = _version_number(version)
    uid, uid2 = _uid()
    return mavlink.MAVLink_autopilot_version_message(
        CAPABILITIES, number, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, uid, uid2
    )
