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
