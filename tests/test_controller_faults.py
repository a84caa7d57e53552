"""A controller that returns NaN, then 1e9: the vehicle receives the last good command, and
the counters say so. The real daemon process (``--inject-controller-fault``, a hidden test
option: dfav_fc/fault_injection.py) and the real vehicle process, a tap between them that
records every actuator message; then the flight stack's send-path guard on its own.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from dfav_fc.fault_injection import parse_schedule, value_at
from ground_tools.client import GroundClient, arm_and_take_off
from ground_tools.launcher import Stack

pytestmark = pytest.mark.filterwarnings("ignore::ResourceWarning")

# Vehicle time, s: NaN for 2 steps, then 1e9 for 2 steps. Short on purpose: the last good
# command is held open loop, and this vehicle is unstable open loop. Measured: 0.2 s of
# fault moved it 7 cm; 0.5 s (10 steps) made it fall from 2.5 m to 4 cm above the ground
# and drift 2.5 m before the controller caught it (docs/reliability.md).
SCHEDULE = "nan@8,1e9@8.1,off@8.2"
TARGET = (0.0, 0.0, -2.5)


def _vehicle_time_s(gcs: GroundClient, timeout_s: float = 10.0) -> float:
    m = gcs.wait_for(lambda m: m.get_type() == "LOCAL_POSITION_NED", timeout_s)
    assert m is not None, "no LOCAL_POSITION_NED"
    return m.time_boot_ms * 1e-3


def test_daemon_holds_the_last_good_command_while_the_controller_returns_garbage():
    stack = Stack(daemon_args=("--log-level", "warning", "--controller", "nominal",
                               "--inject-controller-fault", SCHEDULE))
    assert stack.tap is not None
    stack.tap.controls = {}
    stack.start()
    assert "CONTROLLER FAULT INJECTION" in stack.ready_line
    gcs = GroundClient(stack.ground_addr)
    try:
        gcs.heartbeat()
        arm_and_take_off(gcs, -TARGET[2])
        t_hover = _vehicle_time_s(gcs)
        assert t_hover < 8.0, f"take-off ended at {t_hover:.2f} s, after the fault started"
        # a condition in vehicle time: 4 s past the fault's end (the wall bound: a hang)
        worst = [0.0]

        def hover_until_12_s(m) -> bool:
            if m.get_type() != "LOCAL_POSITION_NED":
                return False
            worst[0] = max(worst[0], math.dist((m.x, m.y, m.z), TARGET))
            return m.time_boot_ms >= 12_000

        assert gcs.wait_for(hover_until_12_s, 180) is not None, stack.logs()
        assert worst[0] < 0.2, worst[0]              # measured: 0.07 m
        ok, last = gcs.wait_position(TARGET, 0.05, 30)
        assert ok, (last, stack.logs())              # the healthy controller holds again
    finally:
        gcs.close()
        daemon, vehicle = stack.stop()
    assert stack.daemon_returncode == 0, stack.logs()
    schedule = parse_schedule(SCHEDULE)
    controls = stack.tap.controls
    steps = sorted(controls)
    faulty = {t: value_at(schedule, t * 1e-6) for t in steps}
    nan_steps = [t for t in steps if faulty[t] is not None and math.isnan(faulty[t])]
    big_steps = [t for t in steps if faulty[t] == 1e9]
    assert len(nan_steps) == 2 and len(big_steps) == 2       # 0.1 s each at 20 Hz
    # What the vehicle got during the fault: the last good command, every step.
    last_good = max(t for t in steps if t < nan_steps[0])
    held = controls[last_good]
    assert held[0] > 0.3 and all(math.isfinite(v) for v in held)   # a hover command
    assert all(controls[t] == held for t in nan_steps + big_steps)
    after = [t for t in steps if t > big_steps[-1]]
    assert after and controls[after[0]] != held              # the controller flies again
    # The counters say so: the stack refused every faulty output, by kind; nothing bad
    # got as far as the send path, the link or the vehicle.
    c = daemon["counters"]
    assert c["controller_faults_injected"] == 4
    assert c["control_non_finite"] == 2 and c["control_out_of_range"] == 2
    assert "hold_last" not in daemon["guidance_actions"]     # the state stayed valid
    assert c.get("control_errors", 0) == 0
    assert daemon["actuator_bounds_violations"] == 0
    assert stack.tap.actuator_violations == []
    assert vehicle["actuators_rejected"] == 0 and not vehicle["stalled"]  # (stalls: wall)


def test_send_path_refuses_nan_and_out_of_range_and_sends_the_last_good_command():
    """The guard behind the stack's check: a NaN or a 1e9 rad/s command that reaches the
    send path (a bug past the stack's check) is counted and replaced by the last good
    command, never clipped to full fan."""
    from dfav_fc.core.actuator_codec import encode_controls
    from dfav_fc.stack import FlightStack, StackCommand, StackConfig

    st = FlightStack(StackConfig(controller="nominal"))
    good = (700.0, np.array([0.01, -0.02, 0.0, 0.03]))
    st._last_cmd = good
    est = st.estimator.estimate(0)
    sent_good = encode_controls(*good, st.limits)
    for omega, delta in ((math.nan, np.zeros(4)), (1e9, np.zeros(4)),
                         (700.0, np.full(4, 1e9)), (-5.0, np.zeros(4))):
        n0 = st.counters["actuator_bounds_violations"]
        controls, armed = st.actuator_controls(StackCommand(omega, delta, True, False, None,
                                                            est))
        assert st.counters["actuator_bounds_violations"] == n0 + 1, (omega, delta)
        assert armed and controls == sent_good, (omega, delta, controls)
    # Without a last good command the vehicle is sent "off" (disarmed), never garbage.
    st._last_cmd = None
    controls, armed = st.actuator_controls(StackCommand(math.nan, np.zeros(4), True, False,
                                                        None, est))
    assert not armed and controls == [0.0] * 16
    # A command inside the limits passes unchanged.
    n0 = st.counters["actuator_bounds_violations"]
    controls, armed = st.actuator_controls(StackCommand(*good, True, False, None, est))
    assert armed and controls == sent_good and st.counters["actuator_bounds_violations"] == n0
