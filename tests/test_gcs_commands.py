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
