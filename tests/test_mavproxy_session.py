"""A whole MAVProxy session against the real daemon and vehicle, with MAVProxy's own commands
only, through its stdin, headless: what a new user types. It asserts the mode names MAVProxy
prints (the PX4 identity) and the position MAVProxy's `status LOCAL_POSITION_NED` shows."""

from __future__ import annotations

import math
import re

from helpers import MavproxySession, require_mavproxy

from ground_tools.launcher import Stack

MODULES = "param,arm,mode,cmdlong,fence,misc,wp,link"


def _local_position(mp: MavproxySession) -> tuple[float, float, float] | None:
    mp.say("status LOCAL_POSITION_NED")
    line = mp.wait("LOCAL_POSITION_NED {", 10)
    if line is None:
        return None
    vals = {k: float(v) for k, v in re.findall(r"(\w+) : (-?[\d.eE+-]+)", line)}
    return vals["x"], vals["y"], vals["z"]


def _param(line: str, name: str) -> float:
    words = line.split()
    return float(words[words.index(name) + 1])


def _wait_position(mp: MavproxySession, target, tol_m: float, timeout_s: float):
    import time
    t_end = time.monotonic() + timeout_s
    pos = None
    while time.monotonic() < t_end:
        pos = _local_position(mp)
        if pos is not None and math.dist(pos, target) < tol_m:
            return pos
        mp.collect(0.5)
    return pos


def test_mavproxy_session_modes_params_takeoff_position_land(tmp_path):
    require_mavproxy()
    # realtime, as a new user runs it: modes last long enough for MAVProxy to announce them
    # (it names the current mode at most every 2 s)
    stack = Stack(with_tap=False, clock="realtime").start()
    mp = MavproxySession(f"udpout:127.0.0.1:{stack.ground_port}", tmp_path, MODULES)
    try:
        assert mp.wait("online system 1", 60), mp.tail()
        assert mp.wait("Mode LOITER", 30), mp.lines               # HOLD = PX4 AUTO_LOITER
        assert mp.wait("parameters", 30), mp.lines                # "Received 26 parameters"
        mp.say("param show MIS_TAKEOFF_ALT")
        assert mp.wait("MIS_TAKEOFF_ALT", 10), mp.tail()
        mp.say("param set MIS_TAKEOFF_ALT 3")                      # `takeoff 3` is AMSL (PX4)
        mp.say("param set COM_DISARM_PRFLT 60")
        value = None
        for _ in range(20):          # MAVProxy's cache changes when the PARAM_VALUE is back
            mp.say("param show MIS_TAKEOFF_ALT")
            line = mp.wait("MIS_TAKEOFF_ALT", 10)
            value = None if line is None else _param(line, "MIS_TAKEOFF_ALT")
            if value == 3.0:
                break
            mp.collect(0.5)
        assert value == 3.0, mp.tail()
        assert mp.wait_for_vehicle_state(60), mp.tail()
        mp.say("arm throttle")
        assert mp.wait(r"(^|\s)ARMED$", 20, regex=True), mp.tail()
        mp.say("takeoff 3")
        assert mp.wait("Mode TAKEOFF", 20), mp.tail()
        assert mp.wait("Mode LOITER", 40), mp.lines                 # "takeoff complete"
        up = _wait_position(mp, (0.0, 0.0, -3.0), 0.3, 30)
        assert up is not None and math.dist(up, (0.0, 0.0, -3.0)) < 0.3, (up, mp.tail())
        mp.say("repeat add 0.2 position 2 1 -4")                    # a setpoint stream, 5 Hz
        mp.collect(1.0)
        # MAVProxy 1.8.75's `mode NAME` fails for every PX4 autopilot (it hands pymavlink's
        # px4_map tuple to set_mode: "required argument is not a float"); its `long` command
        # sends the same DO_SET_MODE: base CUSTOM_MODE_ENABLED, PX4 main 6 = OFFBOARD
        mp.say("long DO_SET_MODE 1 6 0")
        assert mp.wait("Mode OFFBOARD", 20), mp.tail()
        there = _wait_position(mp, (2.0, 1.0, -4.0), 0.3, 60)
        assert there is not None and math.dist(there, (2.0, 1.0, -4.0)) < 0.3, \
            (there, mp.tail())
        mp.say("long DO_SET_MODE 1 4 6")                            # AUTO / LAND
        mp.say("repeat clean")
        assert mp.wait("Mode LAND", 20), mp.tail()
        assert mp.wait("DISARMED", 60), mp.lines                    # landed -> auto-disarm
        mp.say("disarm")                                            # already: ACCEPTED
        assert mp.wait("COMPONENT_ARM_DISARM: ACCEPTED", 20), mp.tail()
        down = _local_position(mp)
        assert down is not None and abs(down[2]) < 0.2 and math.dist(down[:2], (2, 1)) < 0.5
    finally:
        mp.close()
        daemon, vehicle = stack.stop()
    text = mp.tail()
    assert "Mode(" not in text and "Unknown mode" not in text
    assert "fence breach" not in text
    g = daemon["ground"]
    assert g["counters"]["param_set_accepted"] == 2
    assert g["counters"]["setpoints_accepted"] > 10
    assert daemon["actuator_bounds_violations"] == 0 and vehicle["actuators_rejected"] == 0
