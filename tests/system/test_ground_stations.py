"""Conformance with real ground stations, as users install them (test extras): MAVSDK 4.x
(the native binding, its bundled C library) and MAVSDK 3.x (the gRPC wrapper with its
bundled mavsdk_server, installed as ``mavsdk-grpc`` and imported as ``mavsdk_grpc``),
against a real ``hil run`` and ``hil plant`` in a private network namespace (the
clients' servers bind there, never on the machine's own interfaces).

What each must see (issue 25): info (AUTOPILOT_VERSION: the package's version, a
hardware id), health (SYS_STATUS: the pitch sensor's gyro and accelerometer bits and
"armable"), every parameter, and a refused PARAM_SET answered at once with the reason
(PARAM_ERROR: VALUE_OUT_OF_RANGE, DOES_NOT_EXIST) instead of six retries and a timeout.
Flight mode stays UNKNOWN in both: MAVSDK names custom modes only for PX4 and ArduPilot
(docs/operations.md).
"""

from __future__ import annotations

import importlib.util
import json
import subprocess
from pathlib import Path

import pytest

from hil import netns
from hil.onboard.vehicleinfo import package_version
from tests.helpers.procs import GCS_PORT, plant_and_vehicle, vehicle_config

OK, WHY = netns.available()
pytestmark = [
    pytest.mark.skipif(not OK, reason=f"needs a private network namespace: {WHY}"),
    pytest.mark.wallclock,
]

#: the vehicle's parameter count (hil/onboard/vehicleparams.py): every one is a float
#: MAVSDK lists, none is dropped
PARAM_COUNT_MIN = 12

#: MAVSDK 4.x: blocking calls on the native library
NATIVE = """
import json, sys, time
from mavsdk import Mavsdk, Configuration, ComponentType
from mavsdk.plugins.info import Info
from mavsdk.plugins.param import Param
from mavsdk.plugins.telemetry import Telemetry
m = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
m.add_any_connection(f"udpin://127.0.0.1:{sys.argv[1]}")
s = m.first_autopilot(60.0)
assert s is not None, "no autopilot heard"
info, param, tel = Info(s), Param(s), Telemetry(s)
out = {}
end = time.monotonic() + 30
while time.monotonic() < end and not tel.health().is_armable:
    time.sleep(0.5)  # SYS_STATUS at 1 Hz once the board's samples arrive
h = tel.health()
v = info.get_version()
out["version"] = [v.flight_sw_major, v.flight_sw_minor, v.flight_sw_patch]
out["uid"] = info.get_identification().hardware_uid
out["health"] = [h.is_gyrometer_calibration_ok, h.is_accelerometer_calibration_ok, h.is_armable]
out["params"] = sorted(p.name for p in param.get_all_params().float_params)
for name, value in (("PITCH_REF_DEG", 99.0), ("NO_SUCH", 1.0), ("PITCH_REF_DEG", -20.0)):
    try:
        param.set_param_float(name, value)
        out[f"set {name} {value:g}"] = "SUCCESS"
    except Exception as exc:
        out[f"set {name} {value:g}"] = exc.result.name
out["get PITCH_REF_DEG"] = param.get_param_float("PITCH_REF_DEG")
m.destroy()
print(json.dumps(out))
"""

#: MAVSDK 3.x: asyncio against its mavsdk_server (a free gRPC port inside the namespace)
GRPC = """
import asyncio, json, os, sys
from mavsdk_grpc import System
from mavsdk_grpc.param import ParamError

async def first(stream, ok=lambda x: True, limit_s=30.0):
    async def run():
        async for x in stream:
            if ok(x):
                return x
    return await asyncio.wait_for(run(), limit_s)

async def main(port):
    drone = System(port=50061)
    say = lambda what: print(what, file=sys.stderr, flush=True)  # where a failure was
    await asyncio.wait_for(drone.connect(system_address=f"udpin://127.0.0.1:{port}"), 60)
    say("server up")
    await first(drone.core.connection_state(), lambda c: c.is_connected, 60)
    say("connected")
    h = await first(drone.telemetry.health(), lambda h: h.is_armable)
    say("health")
    v = await asyncio.wait_for(drone.info.get_version(), 20)
    out = {
        "version": [v.flight_sw_major, v.flight_sw_minor, v.flight_sw_patch],
        "uid": (await asyncio.wait_for(drone.info.get_identification(), 20)).hardware_uid,
        "health": [h.is_gyrometer_calibration_ok, h.is_accelerometer_calibration_ok,
                   h.is_armable],
    }
    say("info")
    params = await asyncio.wait_for(drone.param.get_all_params(), 60)
    say("params")
    out["params"] = sorted(p.name for p in params.float_params)
    for name, value in (("PITCH_REF_DEG", 99.0), ("NO_SUCH", 1.0), ("PITCH_REF_DEG", -20.0)):
        try:
            await asyncio.wait_for(drone.param.set_param_float(name, value), 30)
            out[f"set {name} {value:g}"] = "SUCCESS"
        except ParamError as exc:
            out[f"set {name} {value:g}"] = str(exc).split(":")[0]  # the result's name
    out["get PITCH_REF_DEG"] = await drone.param.get_param_float("PITCH_REF_DEG")
    print(json.dumps(out), flush=True)

asyncio.run(main(int(sys.argv[1])))
os._exit(0)  # the wrapper's server thread would keep the interpreter alive
"""


@pytest.mark.parametrize(
    ("client", "module"), [("MAVSDK 4.x", "mavsdk"), ("MAVSDK 3.x", "mavsdk_grpc")]
)
def test_mavsdk_sees_info_health_and_parameters_and_hears_a_refusal_at_once(
    tmp_path: Path, client: str, module: str
) -> None:
    if importlib.util.find_spec(module) is None:
        pytest.skip(f"{client} not installed (pip install -e '.[test]')")
    if module == "mavsdk":
        import mavsdk

        if int(mavsdk.__version__.split(".")[0]) < 4:
            pytest.skip(f"mavsdk {mavsdk.__version__} is the 3.x wrapper under its old name")
    cfg = vehicle_config(tmp_path)
    with plant_and_vehicle(
        tmp_path, prefix="petrel-mavsdk", vehicle=["run", "--config", str(cfg)]
    ) as pair:
        drv = pair.python(NATIVE if module == "mavsdk" else GRPC, str(GCS_PORT))
        try:
            out, err = drv.communicate(timeout=240)
        except subprocess.TimeoutExpired:
            drv.kill()
            out, err = drv.communicate()
            raise AssertionError(f"{client} hung: {err[-3000:]}") from None
        assert drv.returncode == 0, err[-3000:] + pair.vehicle_output()
    got = json.loads(out.strip().splitlines()[-1])
    major, minor, patch = (int(x) for x in package_version().split(".")[:3])
    assert got["version"] == [major, minor, patch], got
    assert got["uid"].strip("0"), got  # a hardware id, not empty
    assert got["health"] == [True, True, True], got
    assert len(got["params"]) >= PARAM_COUNT_MIN and "PITCH_REF_DEG" in got["params"], got
    assert got["set PITCH_REF_DEG 99"] == "VALUE_OUT_OF_RANGE", got
    assert got["set NO_SUCH 1"] == "DOES_NOT_EXIST", got
    assert got["set PITCH_REF_DEG -20"] == "SUCCESS", got
    assert got["get PITCH_REF_DEG"] == -20.0, got
