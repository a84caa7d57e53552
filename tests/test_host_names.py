"""Host names in address options (issue 15, item 8): ``--vehicle localhost:PORT`` flies, and
the vehicle-link source check compares resolved addresses, not the name."""

from __future__ import annotations

import os

import pytest

os.environ["MAVLINK20"] = "1"

from dfav_fc.adapters.mavlink_link import ResolvedAddress, parse_address  # noqa: E402
from ground_tools.client import GroundClient, arm_and_take_off  # noqa: E402
from ground_tools.launcher import Stack  # noqa: E402

pytestmark = pytest.mark.filterwarnings("ignore::ResourceWarning")


def test_resolved_address_matches_the_ip_a_datagram_reports():
    addr = ResolvedAddress(parse_address("localhost:14999"))
    assert addr.configured == ("localhost", 14999)
    assert addr.resolved == ("127.0.0.1", 14999) and addr.error == ""
    assert addr.matches(("127.0.0.1", 14999), 0.0)
    assert not addr.matches(("127.0.0.2", 14999), 0.0)
    assert not addr.matches(("127.0.0.1", 15000), 0.0)
    literal = ResolvedAddress(("127.0.0.5", 1))
    assert literal.resolved == ("127.0.0.5", 1)


def test_a_name_that_does_not_resolve_is_retried_not_fatal():
    # An invalid name fails in the resolver itself (no DNS query leaves the machine).
    addr = ResolvedAddress(("bad..name", 14560), retry_s=1.0, now_s=0.0)
    assert addr.resolved is None and "cannot resolve bad..name" in addr.error
    tries = addr.resolutions
    assert addr.get(0.5) is None                       # within retry_s: no new try
    assert not addr.matches(("127.0.0.1", 14560), 0.6)
    addr.configured = ("localhost", 14560)             # the name now resolves (a host up)
    assert addr.get(0.7) is None                       # still rate-limited
    assert addr.get(5.0) == ("127.0.0.1", 14560) and addr.resolutions == tries + 1


def test_daemon_flies_with_vehicle_given_as_localhost():
    stack = Stack(daemon_args=("--log-level", "info"))
    i = stack.daemon_cmd.index("--vehicle")
    host, port = parse_address(stack.daemon_cmd[i + 1])
    assert host == "127.0.0.1"
    stack.daemon_cmd[i + 1] = f"localhost:{port}"
    stack.start()
    assert f"<-> localhost:{port}" in stack.ready_line
    gcs = GroundClient(stack.ground_addr)
    try:
        gcs.heartbeat()
        arm_and_take_off(gcs, 2.0)
        ok, last = gcs.wait_position((0.0, 0.0, -2.0), 0.2, 30, settle_s=0.3)
        assert ok, (last, gcs.statustexts, stack.logs())
    finally:
        gcs.close()
        daemon, vehicle = stack.stop()
    assert daemon["counters"].get("vehicle_foreign_source", 0) == 0, daemon["counters"]
    assert daemon["actuator_messages_armed"] > 0 and daemon["actuator_bounds_violations"] == 0
    assert vehicle["actuators_rejected"] == 0 and stack.daemon_returncode == 0
