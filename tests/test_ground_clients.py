"""Real ground stations against the real daemon (lockstep vehicle behind it):

* MAVSDK-Python 4.x (``mavsdk``: a ctypes binding of the C++ library, no mavsdk_server), once
  listening (``udpin://``, the daemon pushes to it with ``--ground-out``) and once connecting
  (``udpout://`` to the daemon's ground port);
* MAVProxy headless, driven through its stdin.
"""

from __future__ import annotations

import asyncio
import json
import math
import subprocess
import sys
from pathlib import Path

from helpers import MavproxySession, require_mavproxy, require_module

from ground_tools.launcher import Stack, free_udp_port


# ---------------------------------------------------------------------- MAVSDK
async def _first(agen, pred=lambda v: True, timeout_s: float = 20.0):
    async def inner():
        async for v in agen:
            if pred(v):
                return v
    return await asyncio.wait_for(inner(), timeout_s)


async def _mavsdk_flight(udpin_port: int, ground_port: int) -> dict:
    from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
    from mavsdk.asyncio.plugins.action import ActionAsync
    from mavsdk.asyncio.plugins.offboard import OffboardAsync, PositionNedYaw
    from mavsdk.asyncio.plugins.telemetry import FlightMode, TelemetryAsync

    out: dict = {}
    cfg = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    async with Mavsdk(cfg) as sdk:
        await sdk.add_any_connection(f"udpin://127.0.0.1:{udpin_port}")
        system = await sdk.first_autopilot(timeout_s=20)
        assert system is not None, "MAVSDK saw no autopilot on udpin"
        tel, act, off = TelemetryAsync(system), ActionAsync(system), OffboardAsync(system)
        pv = await _first(tel.subscribe_position_velocity_ned())
        out["start_down_m"] = pv.position.down_m
        out["mode0"] = await _first(tel.subscribe_flight_mode())
        await act.arm()
        out["armed"] = await _first(tel.subscribe_armed(), lambda a: a)
        await off.set_position_ned(PositionNedYaw(1.0, -1.0, -3.0, 0.0))
        await off.start()
        out["offboard"] = await _first(tel.subscribe_flight_mode(),
                                       lambda m: m == FlightMode.OFFBOARD)
        target = (1.0, -1.0, -3.0)
        pv = await _first(tel.subscribe_position_velocity_ned(),
                          lambda p: math.dist((p.position.north_m, p.position.east_m,
                                               p.position.down_m), target) < 0.2, 60)
        out["reached"] = (pv.position.north_m, pv.position.east_m, pv.position.down_m)
        await off.stop()
        out["after_stop"] = await _first(tel.subscribe_flight_mode(),
                                         lambda m: m == FlightMode.HOLD)
        await act.land()
        out["disarmed_after_landing"] = await _first(tel.subscribe_armed(), lambda a: not a, 60)
        await act.disarm()          # already disarmed: idempotent, ACCEPTED
        out["in_air"] = await _first(tel.subscribe_in_air())

    # a second client connecting to the daemon's port (udpout) sees the same autopilot
    async with Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION)
                      ) as sdk:
        await sdk.add_any_connection(f"udpout://127.0.0.1:{ground_port}")
        system = await sdk.first_autopilot(timeout_s=20)
        assert system is not None, "MAVSDK saw no autopilot on udpout"
        pv = await _first(TelemetryAsync(system).subscribe_position_velocity_ned())
        out["udpout_position"] = (pv.position.north_m, pv.position.east_m, pv.position.down_m)
    return out


def test_mavsdk_connects_arms_flies_offboard_and_disarms():
    require_module("mavsdk", minversion="4.0")
    from mavsdk.asyncio.plugins.telemetry import FlightMode

    udpin = free_udp_port()
    # The daemon's default timers, as the README promises: on the ground vehicle time is
    # held (the idle disarm counts wall time), and MAVSDK keeps re-sending the offboard
    # setpoint often enough for the 1 s offboard timeout at the lockstep speed.
    stack = Stack(daemon_args=("--ground-out", f"127.0.0.1:{udpin}")).start()
    try:
        # MAVSDK's native library and event loop run in a process of their own: state left
        # in this test process by other tests (Zenoh sessions) made the flight fail.
        root = str(Path(__file__).parents[1])
        code = (f"import asyncio, json, sys; sys.path[:0] = [{root!r}, {root + '/tests'!r}]; "
                "from tests.test_ground_clients import _mavsdk_flight; "
                f"r = asyncio.run(asyncio.wait_for(_mavsdk_flight({udpin}, "
                f"{stack.ground_port}), 150)); "
                "print(json.dumps({k: (v.name if hasattr(v, 'name') else v) "
                "for k, v in r.items()}))")
        out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                             timeout=240)
        assert out.returncode == 0, out.stderr[-3000:]
        res = json.loads(out.stdout.strip().splitlines()[-1])
    finally:
        daemon, vehicle = stack.stop()
    assert res["mode0"] == FlightMode.HOLD.name and res["armed"] is True
    assert res["offboard"] == FlightMode.OFFBOARD.name
    assert res["after_stop"] == FlightMode.HOLD.name
    assert math.dist(res["reached"], (1.0, -1.0, -3.0)) < 0.2
    assert res["disarmed_after_landing"] is False and res["in_air"] is False
    assert abs(res["udpout_position"][2]) < 0.3
    assert daemon["ground"]["counters"]["setpoints_accepted"] > 0
    assert daemon["actuator_bounds_violations"] == 0 and vehicle["actuators_rejected"] == 0
    assert stack.tap is not None and stack.tap.actuator_violations == []


# ---------------------------------------------------------------------- MAVProxy
def test_mavproxy_headless_sees_heartbeat_params_and_arms_disarms(tmp_path):
    require_mavproxy()
    stack = Stack().start()
    mp = MavproxySession(f"udpout:127.0.0.1:{stack.ground_port}", tmp_path)
    try:
        assert mp.wait("online system 1", 60), mp.tail()
        assert mp.wait("Received 26 parameters", 30), mp.tail()
        mp.say("param set COM_DISARM_PRFLT 60")      # so only our disarm ends the ground idle
        value = None
        for _ in range(20):    # a condition: MAVProxy's cache shows it once PARAM_VALUE is back
            mp.say("param show COM_DISARM_PRFLT")
            line = mp.wait("COM_DISARM_PRFLT", 10)
            words = [] if line is None else line.split()
            if "COM_DISARM_PRFLT" in words[:-1]:
                value = float(words[words.index("COM_DISARM_PRFLT") + 1])
            if value == 60.0:
                break
            mp.collect(0.5)
        assert value == 60.0, mp.tail()
        assert mp.wait_for_vehicle_state(60), mp.tail()
        mp.say("arm throttle")
        assert mp.wait("COMPONENT_ARM_DISARM: ACCEPTED", 20), mp.tail()
        assert mp.wait(r"(^|\s)ARMED$", 20, regex=True), mp.tail()
        mp.say("disarm")
        assert mp.wait("COMPONENT_ARM_DISARM: ACCEPTED", 20), mp.tail()
        assert mp.wait("DISARMED", 20), mp.tail()
    finally:
        mp.close()
        daemon, vehicle = stack.stop()
    g = daemon["ground"]
    assert g["counters"]["param_set_accepted"] == 1
    assert g["command_results"].get("accepted", 0) >= 2
    assert daemon["ground_link"]["rx_by_type"]["PARAM_REQUEST_LIST"] >= 1
    assert "state_loss_failsafes" not in daemon["commander"]
    assert vehicle["actuators_rejected"] == 0 and daemon["actuator_bounds_violations"] == 0
