"""What the vehicle says of itself (hil.onboard.vehicleinfo): the HEARTBEAT's state,
SYS_STATUS's bits, CURRENT_MODE's intended mode, AUTOPILOT_VERSION and the CAN
CONTROLLER_HEARTBEAT's State, judged from the supervisor on simulated time, and answered
to a ground station as MAVSDK asks (NaN in REQUEST_MESSAGE's unused parameters)."""

from __future__ import annotations

import argparse
import json
import math
import threading
from typing import Any

import can
import pytest
from pymavlink.dialects.v20 import common as mavlink

from hil.cli import can_id
from hil.commands.gcs import params_lines
from hil.ground.gcs import GcsError
from hil.onboard import vehicleinfo
from hil.onboard.groundlink import Telemetry
from hil.onboard.supervisor import Mode
from protocols.codec import ControllerHeartbeat, Decoder, frame_id
from tests.helpers.loop import Rig as LoopRig
from tests.helpers.mav import drain, gather, inject, pair
from tests.hil.onboard.test_supervisor import Rig

GCS = (255, 190)  # the ground station's system and component
SENSOR, BOARD, CTRL = vehicleinfo.SENSOR_BITS, vehicleinfo.BOARD_BITS, vehicleinfo.CONTROLLER_BITS


def _judge(rig: Rig) -> vehicleinfo.Health:
    return vehicleinfo.judge(rig.sup, rig.t - 1.0)  # the last tick's time


def test_boot_standby_active_and_a_fault_are_what_the_vehicle_reports() -> None:
    """BOOT before the first sample; STANDBY parked at start-up; ACTIVE in the operator's
    mode with every bit healthy; CRITICAL when a stale sensor forces FAILSAFE, the sensor
    bits unhealthy and the operator's mode still the intended one."""
    rig = Rig()
    h = vehicleinfo.judge(rig.sup, 0.0)
    assert (h.state, h.can_state) == (mavlink.MAV_STATE_BOOT, vehicleinfo.CAN_BOOT)
    rig.run(3)
    h = _judge(rig)
    assert (h.state, h.can_state) == (mavlink.MAV_STATE_STANDBY, vehicleinfo.CAN_FAILSAFE)
    assert h.healthy & SENSOR == SENSOR and h.healthy & BOARD == BOARD
    assert h.enabled & CTRL == 0  # no controller acting in FAILSAFE
    assert rig.sup.request_mode(int(Mode.ADAPTIVE_RS), rig.t)[0]
    rig.run(5)
    h = _judge(rig)
    assert rig.sup.mode == Mode.ADAPTIVE_RS
    assert (h.state, h.can_state) == (mavlink.MAV_STATE_ACTIVE, vehicleinfo.CAN_RUNNING)
    assert h.healthy == h.present == h.enabled
    rig.link_down = True
    rig.run(10)
    h = _judge(rig)
    assert rig.sup.mode == Mode.FAILSAFE and "stale" in rig.sup.failsafe_reason
    assert h.state == mavlink.MAV_STATE_CRITICAL and h.can_state == vehicleinfo.CAN_FAILSAFE
    assert h.healthy & SENSOR == 0
    assert rig.sup.intended == Mode.ADAPTIVE_RS  # kept through the failsafe
    rig.link_down = False
    rig.run(3)
    assert rig.sup.request_mode(int(Mode.FAILSAFE), rig.t)[0]  # the operator parks it
    rig.run(2)
    h = _judge(rig)
    assert rig.sup.intended == Mode.FAILSAFE
    assert h.state == mavlink.MAV_STATE_STANDBY


def test_a_board_fault_makes_its_bits_unhealthy_and_the_state_critical() -> None:
    rig = Rig()
    rig.run(3)
    assert rig.sup.request_mode(int(Mode.PID), rig.t)[0]
    rig.run(3)
    rig.core.set_fault("slider_stuck", True)  # the board reports a slider fault
    rig.run(3)
    h = _judge(rig)
    assert rig.sup.mode == Mode.FAILSAFE
    assert h.state == mavlink.MAV_STATE_CRITICAL
    assert h.healthy & BOARD == 0 and h.healthy & vehicleinfo.PREARM_BITS == 0


def _command(cmd: int, *params: float) -> Any:
    p = list(params) + [math.nan] * (7 - len(params))  # MAVSDK's NaN in the unused ones
    return mavlink.MAVLink_command_long_message(1, 1, cmd, 0, *p)


def test_autopilot_version_answers_request_message_with_nan_and_the_capabilities_command() -> None:
    veh, gcs = pair()
    try:
        inject(veh, _command(mavlink.MAV_CMD_REQUEST_MESSAGE, 148), GCS)
        got = drain(veh, gcs)
        acks = [m for m in got if m.get_type() == "COMMAND_ACK"]
        vers = [m for m in got if m.get_type() == "AUTOPILOT_VERSION"]
        assert [a.result for a in acks] == [mavlink.MAV_RESULT_ACCEPTED]
        assert len(vers) == 1
        v = vers[0]
        assert v.capabilities & mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
        assert v.capabilities & mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
        major, minor = v.flight_sw_version >> 24, (v.flight_sw_version >> 16) & 0xFF
        assert f"{major}.{minor}" == ".".join(vehicleinfo.package_version().split(".")[:2])
        assert not [m for m in got if m.get_type() == "STATUSTEXT"]
        inject(veh, _command(mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, 1), GCS)
        got = drain(veh, gcs)
        assert [m.get_type() for m in got].count("AUTOPILOT_VERSION") == 1
        # a message the vehicle does not have (MAVSDK's HOME_POSITION, 2.5 a second):
        # UNSUPPORTED at once, no STATUSTEXT each time
        for _ in range(5):
            inject(veh, _command(mavlink.MAV_CMD_REQUEST_MESSAGE, 242), GCS)
        got = drain(veh, gcs)
        acks = [m.result for m in got if m.get_type() == "COMMAND_ACK"]
        assert acks == [mavlink.MAV_RESULT_UNSUPPORTED] * 5
        assert not [m for m in got if m.get_type() == "STATUSTEXT"]
        # the standard-mode messages with NaN in param2: all the modes
        inject(veh, _command(mavlink.MAV_CMD_REQUEST_MESSAGE, 435), GCS)
        got = drain(veh, gcs)
        assert len([m for m in got if m.get_type() == "AVAILABLE_MODES"]) == len(Mode)
        # a NaN message id is still refused
        inject(veh, _command(mavlink.MAV_CMD_REQUEST_MESSAGE, math.nan), GCS)
        got = drain(veh, gcs)
        assert [m.result for m in got if m.get_type() == "COMMAND_ACK"] == [
            mavlink.MAV_RESULT_DENIED
        ]
    finally:
        veh.link.close()
        gcs.close()


def test_sys_status_and_the_heartbeat_carry_the_judgement() -> None:
    veh, gcs = pair()
    try:
        tm = Telemetry(
            system_state=mavlink.MAV_STATE_STANDBY,
            sensors_present=vehicleinfo.PRESENT,
            sensors_enabled=vehicleinfo.PRESENT & ~CTRL,
            sensors_health=vehicleinfo.PRESENT & ~SENSOR,
            load_permille=37,
            can_errors=5,
        )
        veh.gl.telemetry = lambda: tm
        veh.gl._next_hb = veh.gl._next_nv = 0.0
        got = drain(veh, gcs)
        hb = [m for m in got if m.get_type() == "HEARTBEAT"]
        ss = [m for m in got if m.get_type() == "SYS_STATUS"]
        assert hb and hb[-1].system_status == mavlink.MAV_STATE_STANDBY
        assert ss, [m.get_type() for m in got]
        s = ss[-1]
        assert s.onboard_control_sensors_present == vehicleinfo.PRESENT
        assert s.onboard_control_sensors_enabled == vehicleinfo.PRESENT & ~CTRL
        assert s.onboard_control_sensors_health == vehicleinfo.PRESENT & ~SENSOR
        assert (s.load, s.errors_comm, s.battery_remaining) == (37, 5, -1)
    finally:
        veh.link.close()
        gcs.close()


def test_an_unknown_parameter_is_answered_with_param_error() -> None:
    """PARAM_SET and PARAM_REQUEST_READ of a name the vehicle has not: PARAM_ERROR
    DOES_NOT_EXIST at once (a client stops retrying); an out-of-range value: the value in
    force and PARAM_ERROR VALUE_OUT_OF_RANGE."""
    veh, gcs = pair()
    try:
        inject(veh, mavlink.MAVLink_param_set_message(1, 1, b"NO_SUCH", 1.0, 9), GCS)
        got = drain(veh, gcs)
        errs = [m for m in got if m.get_type() == "PARAM_ERROR"]
        assert [(e.param_id, e.error) for e in errs] == [
            ("NO_SUCH", mavlink.MAV_PARAM_ERROR_DOES_NOT_EXIST)
        ]
        assert (errs[0].target_system, errs[0].target_component) == (255, 190)
        assert not [m for m in got if m.get_type() == "PARAM_VALUE"]
        inject(veh, mavlink.MAVLink_param_request_read_message(1, 1, b"NO_SUCH", -1), GCS)
        got = drain(veh, gcs)
        assert [m.error for m in got if m.get_type() == "PARAM_ERROR"] == [
            mavlink.MAV_PARAM_ERROR_DOES_NOT_EXIST
        ]
        inject(veh, mavlink.MAVLink_param_set_message(1, 1, b"PITCH_REF_DEG", 99.0, 9), GCS)
        got = drain(veh, gcs)
        assert [m.error for m in got if m.get_type() == "PARAM_ERROR"] == [
            mavlink.MAV_PARAM_ERROR_VALUE_OUT_OF_RANGE
        ]
        assert [m.param_value for m in got if m.get_type() == "PARAM_VALUE"] == [-17.0]
    finally:
        veh.link.close()
        gcs.close()


def test_the_loop_reports_running_on_can_and_keeps_the_intended_mode_through_a_failsafe() -> None:
    """Through the whole loop in lockstep: CONTROLLER_HEARTBEAT's State decodes RUNNING (1)
    in ADAPTIVE_RS (it carried the mode number, 3, which the DBC calls FAULT), and
    CURRENT_MODE says ADAPTIVE_RS intended after a failsafe took the vehicle out of it."""
    rig = LoopRig(period_s=0.5)
    spy = can.Bus(interface="virtual", channel=rig.channel)  # hears every frame
    states: list[int] = []
    dec = Decoder()
    hb_id = frame_id(ControllerHeartbeat)
    try:
        loop = rig.loop
        loop.run(ticks=4)
        ok, why = loop.request_mode(int(Mode.ADAPTIVE_RS))
        assert ok, why
        loop.run(ticks=8)
        for msg in iter(lambda: spy.recv(0), None):
            if msg.arbitration_id == hb_id:
                got = dec.decode(msg.arbitration_id, msg.data)
                if isinstance(got, ControllerHeartbeat):
                    states.append(got.state)
        assert states and states[-1] == vehicleinfo.CAN_RUNNING, states
        assert loop.telemetry.system_state == mavlink.MAV_STATE_ACTIVE
        rig.core.set_fault("slider_stuck", True)  # the board's fault: a failsafe
        loop.run(ticks=4)
        tm = loop.snapshot()
        assert tm.mode == int(Mode.FAILSAFE)
        assert tm.intended_mode == int(Mode.ADAPTIVE_RS)
        assert tm.system_state == mavlink.MAV_STATE_CRITICAL
    finally:
        spy.shutdown()
        rig.close()


def test_gather_helper_sees_the_sys_status_of_a_fresh_link() -> None:
    veh, gcs = pair()
    try:
        veh.gl._next_nv = 0.0
        assert gather(gcs, veh, "SYS_STATUS")
    finally:
        veh.link.close()
        gcs.close()


def test_the_operators_client_reads_the_state_in_strict_json_and_unknown_names_at_once() -> None:
    """``hil gcs status``'s dictionary: STANDBY parked at start-up, the estimate's NaN as
    null (strict JSON), nothing unhealthy; ``param get/set NO_SUCH`` end at the vehicle's
    PARAM_ERROR with its reason (they waited for the timeout and said "no PARAM_VALUE")."""
    rig = LoopRig()
    result: dict[str, object] = {}

    def operator() -> None:
        result["status"] = rig.gcs.status(timeout_s=10.0)
        for how, call in (
            ("get", lambda: rig.gcs.param_get("NO_SUCH", 30.0)),
            ("set", lambda: rig.gcs.param_set("NO_SUCH", 1.0, 30.0)),
        ):
            try:
                result[how] = call()
            except GcsError as exc:
                result[how] = str(exc)

    try:
        rig.loop.run(ticks=20)
        op = threading.Thread(target=operator)
        op.start()
        while op.is_alive():
            rig.loop.run(ticks=5)
            op.join(timeout=0.002)  # the loop yields to the operator (test_loop's PACE_S)
        st = result["status"]
        assert isinstance(st, dict)
        text = json.dumps(st, allow_nan=False)  # raises on NaN
        assert json.loads(text)["values"]["dist_f_hz"] is None
        assert (st["state"], st["failsafe"], st["intended_mode"]) == ("STANDBY", True, "FAILSAFE")
        assert st["unhealthy"] == []
        assert result["get"] == "NO_SUCH: the vehicle has no such parameter"
        assert result["set"] == "NO_SUCH: the vehicle has no such parameter"
    finally:
        rig.close()


def test_can_ids_are_taken_in_hex_or_decimal_and_checked() -> None:
    assert [can_id(t) for t in ("0x702", "1794", "0X1FFFFFFF")] == [0x702, 1794, 0x1FFFFFFF]
    for bad in ("0x20000000", "-1", "seven", "0x"):
        with pytest.raises(argparse.ArgumentTypeError):
            can_id(bad)


def test_hil_gcs_params_lists_every_parameter_and_says_what_is_not_saved() -> None:
    """``hil gcs params`` (issue 22: a failed save is shown there): the whole list in the
    vehicle's order with the values in force, and PARAM_UNSAVED > 0 said in words."""
    rig = LoopRig()
    result: dict[str, object] = {}

    def operator() -> None:
        result["list"] = rig.gcs.param_list(30.0)

    try:
        rig.loop.run(ticks=20)
        op = threading.Thread(target=operator)
        op.start()
        while op.is_alive():
            rig.loop.run(ticks=5)
            op.join(timeout=0.002)
        got = result["list"]
        assert isinstance(got, list)
        want = [(p.name, p.value) for p in rig.loop.params.params]
        assert [n for n, _ in got] == [n for n, _ in want]
        assert all(
            math.isclose(a, b, rel_tol=1e-6, abs_tol=1e-9)
            for (_, a), (_, b) in zip(got, want, strict=True)
        )
    finally:
        rig.close()
    lines = params_lines([("PITCH_REF_DEG", -17.0), ("PARAM_UNSAVED", 0.0)])
    assert lines == ["PITCH_REF_DEG = -17", "PARAM_UNSAVED = 0"]
    lines = params_lines([("PITCH_REF_DEG", -12.0), ("PARAM_UNSAVED", 2.0)])
    assert lines[-1].startswith("warning: 2 settings applied but not yet saved")
