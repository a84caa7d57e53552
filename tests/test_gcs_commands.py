"""dfav-gcs commands against no vehicle: fast, clear failure, non-zero exit."""

import socket
import subprocess
import sys

import pytest

COMMANDS = [["status"], ["status", "--watch", "--no-bus"], ["params", "list"], ["arm"],
            ["disarm"], ["takeoff", "--alt", "3"], ["goto", "1", "2", "-3"], ["fly", "helix"],
            ["land"]]


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.parametrize("cmd", COMMANDS, ids=lambda c: c[0])
def test_each_command_fails_fast_without_a_vehicle(cmd):
    port = free_udp_port()
    out = subprocess.run([sys.executable, "-m", "ground_tools.cli", *cmd, "--timeout", "1",
                          "--connect", f"udpout:127.0.0.1:{port}"],
                         capture_output=True, text=True, timeout=60)  # a hang fails here
    assert out.returncode == 3, out.stderr
    assert f"no vehicle at udpout:127.0.0.1:{port}" in out.stderr
    assert out.stderr.startswith(f"dfav-gcs {cmd[0]}:")


def test_bad_arguments_are_refused_by_the_parser():
    out = subprocess.run([sys.executable, "-m", "ground_tools.cli", "fly", "loop-the-loop"],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 2 and "invalid choice" in out.stderr


def test_connection_strings_parse_and_resolve_as_mavutil_does():
    from ground_tools.client import parse_connection

    assert parse_connection("udpout:127.0.0.1:14580") == ("out", ("127.0.0.1", 14580))
    assert parse_connection("udpout:localhost:14580") == ("out", ("127.0.0.1", 14580))
    assert parse_connection("udpin:0.0.0.0:14550") == ("in", ("0.0.0.0", 14550))
    assert parse_connection("udp:127.0.0.1:14550")[0] == "in"          # mavutil: listen
    for bad in ("tcp:127.0.0.1:5760", "/dev/ttyUSB0", "udpout:127.0.0.1", "udpout::80",
                "udpout:no-such-host.invalid:14580", "udpout:127.0.0.1:70000"):
        with pytest.raises(ValueError):
            parse_connection(bad)


def test_a_bad_connection_string_is_a_clear_error():
    out = subprocess.run([sys.executable, "-m", "ground_tools.cli", "status", "--connect",
                          "tcp:127.0.0.1:5760"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 3 and "the daemon speaks UDP only" in out.stderr, out.stderr


def test_status_listening_for_a_daemon_that_pushes(tmp_path):
    """``--connect udpin:HOST:PORT``: the daemon sends to us (``--ground-out``) and the
    client answers it; the same command as udpout otherwise."""
    import json

    from ground_tools.launcher import Stack

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:   # bound by the client below
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    with Stack(daemon_args=("--ground-out", f"127.0.0.1:{port}")) as stack:
        out = subprocess.run([sys.executable, "-m", "ground_tools.cli", "status", "--json",
                              "--timeout", "20", "--connect", f"udpin:127.0.0.1:{port}"],
                             capture_output=True, text=True, timeout=120)
        assert out.returncode == 0, out.stderr + stack.logs()
    st = json.loads(out.stdout)
    assert st["armed"] is False and len(st["pos_ned_m"]) == 3


@pytest.mark.parametrize("lose", [False, True], ids=["arrives", "failsafe"])
def test_goto_keeps_its_setpoint_stream_alive_through_the_mode_switch(lose):
    """A real UDP peer standing in for the daemon's ground link holds the OFFBOARD switch's
    ACK back for 0.5 s of wall time. In lockstep that can be seconds of control time, the
    offboard timeout's clock, so the stream must not pause while goto waits: setpoints keep
    coming during the wait, and goto completes once the position is at the target. When
    the daemon says it left OFFBOARD (its failsafe), goto stops at once with its text."""
    import os
    import threading
    import time

    os.environ["MAVLINK20"] = "1"
    from pymavlink.dialects.v20 import common as mav

    vehicle = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    vehicle.bind(("127.0.0.1", 0))
    vehicle.settimeout(0.01)
    port = vehicle.getsockname()[1]
    m = mav.MAVLink(None, srcSystem=1, srcComponent=1)
    parser = mav.MAVLink(None)
    seen: dict = {"during_wait": 0, "acked_offboard": False, "modes": []}
    stop = threading.Event()

    def daemon() -> None:
        peer, pending, next_tx = None, None, 0.0
        while not stop.is_set():
            now = time.monotonic()
            if peer is not None and now >= next_tx:
                next_tx = now + 0.05
                vehicle.sendto(m.heartbeat_encode(2, 0, 129, 0, 4).pack(m), peer)
                vehicle.sendto(m.local_position_ned_encode(0, 1.0, 2.0 - 5 * lose, -3.0,
                                                           0, 0, 0).pack(m), peer)
            if pending is not None and now >= pending[0]:
                vehicle.sendto(m.command_ack_encode(pending[1], 0).pack(m), peer)
                seen["acked_offboard"] = seen["acked_offboard"] or pending[2] == 6
                if lose and pending[2] == 6:
                    vehicle.sendto(m.statustext_encode(
                        4, b"offboard setpoints lost for 1.02 s: holding").pack(m), peer)
                pending = None
            try:
                data, peer = vehicle.recvfrom(4096)
            except OSError:
                continue
            for msg in parser.parse_buffer(data) or []:
                kind = msg.get_type()
                if kind == "SET_POSITION_TARGET_LOCAL_NED" and pending is not None:
                    seen["during_wait"] += 1
                elif kind == "COMMAND_LONG" and msg.command == mav.MAV_CMD_DO_SET_MODE:
                    seen["modes"].append(int(msg.param2))
                    delay = 0.5 if int(msg.param2) == 6 else 0.0   # OFFBOARD: held back
                    pending = (time.monotonic() + delay, msg.command, int(msg.param2))

    t = threading.Thread(target=daemon, daemon=True)
    t.start()
    try:
        out = subprocess.run([sys.executable, "-m", "ground_tools.cli", "goto", "1", "2", "-3",
                              "--wait", "10", "--timeout", "5", "--connect",
                              f"udpout:127.0.0.1:{port}"], capture_output=True, text=True,
                             timeout=60)
    finally:
        stop.set()
        t.join(2)
        vehicle.close()
    assert seen["during_wait"] >= 1, seen   # the stream went on (the old loop sent none)
    if lose:
        assert out.returncode == 4 and "offboard setpoints lost" in out.stderr, out.stderr
        return
    assert out.returncode == 0, out.stderr
    assert seen["acked_offboard"] and seen["modes"][:1] == [6] and seen["modes"][-1] == 4
