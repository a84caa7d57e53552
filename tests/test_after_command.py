"""What a step leaves for after its command (FlightStack.after_command): the model gate's
verdict, the flight-log row. It runs once per step, where the daemon runs it, and still
runs when a caller forgets it; a failure in it never stops the stack."""

from __future__ import annotations

import numpy as np
import pytest

from dfav_fc.core.modes import CommanderConfig
from dfav_fc.core.params import VehicleParams
from dfav_fc.stack import FlightStack, StackConfig
from sim_bridge import harness
from sim_bridge.scenario import plant_config
from sim_bridge.sensors import SensorConfig

HOLD = (0.0, 0.0, -2.5)


@pytest.fixture
def stack_and_vehicle():
    params = VehicleParams()
    stack = FlightStack(StackConfig(controller="cfc", ground_hold=False,
                                    commander=CommanderConfig(params=params)))
    stack.build_controller()
    x0 = np.zeros(12)
    x0[2] = HOLD[2]
    vehicle = harness.study_vehicle(plant_config(1, seed=0, fault_time_s=1e3), x0,
                                    SensorConfig(seed=0))
    return stack, vehicle


def _start(st, t_s):
    assert st.commander.arm(t_s).accepted
    assert st.commander.goto(t_s, HOLD).accepted


def test_each_step_gets_its_verdict_and_row_after_its_command(stack_and_vehicle):
    stack, vehicle = stack_and_vehicle
    seen = []
    monitor = stack.gate.monitor

    def spy(t_s, err):
        # The verdict comes after the step's command: the stack has already counted it.
        seen.append((t_s, stack.counters["control_steps"], len(stack.flight_log)))
        return monitor(t_s, err)

    stack.gate.monitor = spy
    try:
        res = harness.fly(stack, vehicle, 1.0, before_first_step=_start)
    finally:
        stack.gate.monitor = monitor
    n = res.steps
    assert n == 20 and len(seen) == n and len(stack.flight_log) == n
    for i, (t_s, steps, rows) in enumerate(seen):
        assert steps == i + 1 and rows == i      # after step i's command, before its row
        assert t_s == pytest.approx(res.t_s[i])
    assert stack._after is None and stack._row is None
    assert stack.stats()["after_command_ms_median"] > 0.0


def test_a_caller_that_skips_after_command_loses_no_verdict_or_row(stack_and_vehicle):
    stack, vehicle = stack_and_vehicle
    harness.fly(stack, vehicle, 0.5, before_first_step=_start)
    t0 = stack._t_last + 0.05
    rows0, n_after0 = len(stack.flight_log), stack._n_after
    for k in range(3):
        t_s = t0 + 0.05 * k
        stack.step(t_s, int(round(t_s * 1e6)))
    # Steps 1 and 2 ran the pending work of the step before them; the last is pending.
    assert len(stack.flight_log) == rows0 + 2 and stack._n_after == n_after0 + 2
    assert stack._after is not None
    stack.after_command()
    assert len(stack.flight_log) == rows0 + 3 and stack._after is None


def test_a_failing_verdict_is_counted_and_the_stack_flies_on(stack_and_vehicle):
    stack, vehicle = stack_and_vehicle

    def broken(t_s, err):
        raise RuntimeError("gate bug")

    monitor = stack.gate.monitor
    stack.gate.monitor = broken
    rows, errors = len(stack.flight_log), stack.counters["after_command_errors"]
    try:
        res = harness.fly(stack, vehicle, 0.5, before_first_step=_start)
    finally:
        stack.gate.monitor = monitor
    assert stack.counters["after_command_errors"] - errors == res.steps == 10
    assert len(stack.flight_log) - rows == res.steps    # the rows are kept all the same
    assert stack.commander.armed
    assert np.linalg.norm(res.x_true[-1][0:3] - HOLD) < 0.5
