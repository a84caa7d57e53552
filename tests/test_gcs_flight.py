"""dfav-gcs against a real daemon and vehicle on loopback: arm, take off, goto, land."""

import json
import subprocess
import sys
import time

from ground_tools.launcher import free_udp_ports


def gcs(*args: str) -> dict:
    out = subprocess.run([sys.executable, "-m", "ground_tools.cli", *args, "--json"],
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout)


def test_ground_scripts_fly_the_vehicle(tmp_path):
    sim_p, fc_p, gnd_p = free_udp_ports(3)   # distinct (held until all are bound)
    py = sys.executable
    procs = [
        subprocess.Popen([py, "-m", "sim_bridge.cli", "run", "--clock", "lockstep", "--start",
                          "ground", "--bind", f"127.0.0.1:{sim_p}", "--peer",
                          f"127.0.0.1:{fc_p}"], stdout=subprocess.DEVNULL,
                         stderr=subprocess.DEVNULL),
        subprocess.Popen([py, "-m", "dfav_fc.cli", "run", "--vehicle-bind", f"127.0.0.1:{fc_p}",
                          "--vehicle", f"127.0.0.1:{sim_p}", "--ground-bind",
                          f"127.0.0.1:{gnd_p}", "--no-bus", "--offboard-timeout", "3"],
                         stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)]
    conn = ["--connect", f"udpout:127.0.0.1:{gnd_p}", "--timeout", "20"]
    try:
        assert gcs("arm", *conn)["armed"] is True
        up = gcs("takeoff", "--alt", "3", "--wait", "120", *conn)
        assert abs(up["reached_alt_m"] - 3.0) <= 0.3
        there = gcs("goto", "2", "1", "-4", "--wait", "120", *conn)
        assert there["distance_m"] <= 0.2
        st = gcs("status", *conn)
        assert st["armed"] and abs(st["pos_ned_m"][2] + 4.0) < 0.5
        assert gcs("land", "--wait", "120", *conn)["landed"] is True
    finally:
        for p in procs:
            p.terminate()
        for p in procs:
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()
        time.sleep(0.1)


def test_free_ports_are_distinct_ports_a_process_can_bind():
    """Released one at a time, bind-to-0 ports repeat (a vehicle bind and a ground bind once
    got the same one); 500 drawn so are distinct (the naive way repeats one with ~99 %
    probability at this many), and each is free to bind once they are returned."""
    import socket

    ports = free_udp_ports(500)
    assert len(set(ports)) == 500
    for p in ports[:20]:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.bind(("127.0.0.1", p))
