"""dfav-gcs params (list/get/set with units) and status --watch against a real daemon and
vehicle on loopback."""

import json
import subprocess
import sys

import pytest
from helpers import free_port

from ground_tools.launcher import Stack


def gcs(*args: str, ok: bool = True) -> subprocess.CompletedProcess:
    out = subprocess.run([sys.executable, "-m", "ground_tools.cli", *args],
                         capture_output=True, text=True, timeout=120)
    if ok:
        assert out.returncode == 0, out.stderr
    return out


@pytest.mark.slow
def test_params_list_get_set_with_units_and_watch_frames():
    zport = free_port()
    # 60 s idle disarm: lockstep runs several times faster than real time, and a separate
    # dfav-gcs process per step takes a wall second or more on a loaded machine
    stack = Stack(daemon_args=("--zenoh-port", str(zport), "--idle-disarm", "60")).start()
    conn = ["--connect", f"udpout:127.0.0.1:{stack.ground_port}", "--timeout", "10"]
    try:
        listed = json.loads(gcs("params", "list", *conn, "--json").stdout)
        assert listed["count"] == 26 and len(listed["params"]) == 26
        by_name = {r["name"]: r for r in listed["params"]}
        assert by_name["MIS_TAKEOFF_ALT"]["unit"] == "m"
        assert by_name["COM_OF_LOSS_T"]["unit"] == "s" and by_name["COM_OF_LOSS_T"]["value"] == 1
        assert "read-only" in by_name["DFAV_HORIZON"]["meaning"]
        text = gcs("params", "list", *conn).stdout
        assert any(ln.split()[:3] == ["MPC_TKO_SPEED", "1", "m/s"] for ln in text.splitlines())
        got = json.loads(gcs("params", "set", "MIS_TAKEOFF_ALT", "4", *conn, "--json").stdout)
        assert got["value"] == 4.0 and got["unit"] == "m"
        got = json.loads(gcs("params", "get", "MIS_TAKEOFF_ALT", *conn, "--json").stdout)
        assert got["value"] == 4.0
        refused = gcs("params", "set", "DFAV_HORIZON", "30", *conn, ok=False)
        assert refused.returncode == 4 and "read-only" in refused.stderr
        refused = gcs("params", "set", "MIS_TAKEOFF_ALT", "999", *conn, ok=False)
        assert refused.returncode == 4 and "out of range" in refused.stderr
        watch = ["status", "--watch", "--json", "--zenoh-port", str(zport), *conn]
        snaps = [json.loads(ln) for ln in gcs(*watch, "--count", "4").stdout.splitlines()]
        assert len(snaps) == 5 and snaps[-1]["frames"] == 4      # 4 frames + the result
        ground = snaps[-2]
        assert ground["mode"] == "HOLD" and ground["armed"] is False
        assert abs(ground["pos_ned_m"][2]) < 0.2 and ground["speed_m_s"] < 0.3
        assert ground["health"]["geofence"] == "ok" and ground["health"]["gyro"] == "ok"
        assert ground["controller_mode"] == "no control step yet"     # disarmed: no steps
        gcs("arm", *conn)
        gcs("takeoff", "--alt", "2", "--wait", "120", *conn)
        snaps = [json.loads(ln) for ln in gcs(*watch, "--count", "6").stdout.splitlines()]
        air = snaps[-2]
        assert air["mode"] == "HOLD" and air["armed"] is True and air["system_status"] == "ACTIVE"
        assert abs(air["pos_ned_m"][2] + 2.0) < 0.3
        assert air["controller_mode"] in ("lqr", "mpc"), air
        assert isinstance(air["model_version"], int)
        gcs("land", "--wait", "120", *conn)
    finally:
        daemon, _ = stack.stop()
    assert daemon["ground"]["counters"]["param_set_accepted"] == 1


def test_watch_view_renders_mode_health_and_bus_fields():
    from pymavlink.dialects.v20 import common as m2
    from rich.console import Console

    from dfav_fc.ground import PX4_AUTO_LAND, PX4_MAIN_AUTO, px4_custom_mode
    from ground_tools.gcs_watch import render, snapshot

    sensors = m2.MAV_SYS_STATUS_SENSOR_3D_GYRO | m2.MAV_SYS_STATUS_GEOFENCE
    last = {"HEARTBEAT": m2.MAVLink_heartbeat_message(
                0, 12, m2.MAV_MODE_FLAG_SAFETY_ARMED, px4_custom_mode(PX4_MAIN_AUTO, PX4_AUTO_LAND),
                m2.MAV_STATE_ACTIVE, 3),
            "LOCAL_POSITION_NED": m2.MAVLink_local_position_ned_message(0, 1, 2, -3, 3, 4, 0),
            "SYS_STATUS": m2.MAVLink_sys_status_message(sensors, sensors,
                                                        m2.MAV_SYS_STATUS_SENSOR_3D_GYRO,
                                                        0, 0, 0, 0, 0, 0, 0, 0, 0, 0)}

    class Diag:
        mode, model_version = "mpc", 7

    snap = snapshot(last, Diag(), "no bus")
    assert snap["mode"] == "LAND" and snap["armed"] and snap["speed_m_s"] == 5.0
    assert snap["health"] == {"gyro": "ok", "geofence": "FAIL"}
    con = Console(record=True, width=100)
    con.print(render(snap))
    out = con.export_text()
    for word in ("LAND", "ARMED", "geofence:FAIL", "mpc", "7", "3.00"):
        assert word in out, out
