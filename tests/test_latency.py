"""Command latency: a command reaches the vehicle some time after the state it was computed
for (the realtime daemon's compute time). The shipped stack, in process, with the
vehicle flying the previous command for that long each period (``harness.fly(...,
latency_s=)``): deterministic, so this realtime weakness is tested at any machine speed."""

import math

import numpy as np
import pytest

from dfav_fc.core.modes import CommanderConfig
from dfav_fc.core.params import VehicleParams
from dfav_fc.stack import FlightStack, StackConfig
from sim_bridge import harness
from sim_bridge.scenario import plant_config
from sim_bridge.sensors import SensorConfig

P = VehicleParams()
TARGET = (2.0, 1.0, -4.0)


def _stack(controller: str, lockstep: bool = True) -> FlightStack:
    stack = FlightStack(StackConfig(controller=controller, ground_hold=False,
                                    lockstep=lockstep, commander=CommanderConfig(params=P)))
    stack.build_controller()
    return stack


def _go_to(stack: FlightStack, latency_s: float, duration_s: float = 7.0,
           clock_behind_s: float = 0.0) -> dict:
    """From a hover at (0, 0, -2) to TARGET (the MAVProxy session's leg)."""
    x0 = np.zeros(12)
    x0[2] = -2.0
    vehicle = harness.study_vehicle(plant_config(0, seed=0), x0, SensorConfig(seed=0))
    worst = {"err_m": 0.0, "tilt_deg": 0.0}

    def start(st, t_s):
        assert st.commander.arm(t_s).accepted
        assert st.commander.goto(t_s, TARGET).accepted

    def on_step(t_s, cmd, x):
        worst["tilt_deg"] = max(worst["tilt_deg"], math.degrees(np.max(np.abs(x[6:8]))))
        if cmd.out is not None:
            worst["err_m"] = max(worst["err_m"],
                                 float(np.linalg.norm(x[0:3] - cmd.out.x_ref[0:3])))
        if worst["err_m"] > 5.0:
            raise harness.StopFlight()

    res = harness.fly(stack, vehicle, duration_s, on_step=on_step, before_first_step=start,
                      latency_s=latency_s, clock_behind_s=clock_behind_s)
    ctrl = stack.loop.controller
    return {**worst, "end_m": float(np.linalg.norm(res.x_true[-1, 0:3] - TARGET)),
            "fallbacks": sum(v for k, v in ctrl.counters.items() if k.startswith("fallback"))}


def test_with_20_ms_of_latency_the_observer_controller_flies_as_without_it():
    """learned-dob (the daemon's default; its observer is what latency destabilises) with
    the latency the loaded CI machine showed. Unaware of it, the same flight diverged
    (measured: 4.0 m off, 39 degrees of tilt; nominal MPC, with no observer, was not
    affected); told it, within 3 cm of the reference, as with no latency."""
    stack = _stack("learned-dob")
    stack.loop.latency_aware = False
    unaware = _go_to(stack, 0.02)
    assert unaware["err_m"] > 1.0, unaware                 # the weakness is real
    aware = _go_to(_stack("learned-dob"), 0.02)
    assert aware["err_m"] < 0.05 and aware["tilt_deg"] < 10.0, aware
    assert aware["end_m"] < 0.02 and aware["fallbacks"] == 0, aware


def test_what_a_learner_sample_pairs_with_does_not_depend_on_when_the_daemon_started():
    """Realtime, the loop runs on the daemon's clock and the samples carry the vehicle's.
    Each sample must pair with the input the vehicle flew at its instant whatever the two
    clocks' difference: compared unconverted, a vehicle booted after the daemon paired every
    sample with the command before the one it flew (the realtime learner then fitted
    -9 1/s of rate damping into a plant that had none), one booted before it paired every
    sample with the newest command from the step's instant on."""
    paired = {}
    for behind_s in (0.0, 30.0, -30.0):
        stack = _stack("cfc", lockstep=False)
        got = []
        stack.sample_sinks.append(lambda m, got=got: got.append((m.t_us, m.u.copy())))
        _go_to(stack, 0.02, duration_s=3.0, clock_behind_s=behind_s)
        paired[behind_s] = got
    t0 = [t for t, _ in paired[0.0]]
    u0 = np.array([u for _, u in paired[0.0]])
    assert len(t0) > 200 and np.ptp(u0[:, 1:], axis=0).max() > 1e-3   # the vanes moved
    for behind_s in (30.0, -30.0):
        assert [t for t, _ in paired[behind_s]] == t0
        np.testing.assert_allclose(np.array([u for _, u in paired[behind_s]]), u0,
                                   rtol=0, atol=1e-6)


def test_reported_latency_is_clipped_and_without_it_the_loop_is_unchanged():
    loop = _stack("cfc").loop
    assert loop.expected_latency_s() == 0.0               # lockstep: never reported
    x = np.zeros(12)
    x[2] = -2.0
    u = loop.u_applied.copy()
    assert loop._input_over_last_period(0.05) is loop.u_applied
    for bad in (math.nan, math.inf, -1.0):
        loop.command_latency(bad)
        assert loop._latency_s == 0.0
    loop.command_latency(1.0)                             # a stalled step: one period
    assert loop._latency_s == loop.period_s
    for v in (0.01, 0.03, 0.02):
        loop.command_latency(v)
    # the median of the newest: 0, 0, 0, 0.05, 0.01, 0.03, 0.02
    assert loop.expected_latency_s() == pytest.approx(0.01)
    # the observer sees the previous command for the newest command's latency
    loop._u_before = u + 1.0
    loop.command_latency(0.025)
    np.testing.assert_allclose(loop._input_over_last_period(0.05), u + 0.5)
    loop.latency_aware = False
    assert loop.expected_latency_s() == 0.0
    assert loop._input_over_last_period(0.05) is loop.u_applied


def test_predict_ahead_is_the_mpc_models_prediction():
    ctrl = _stack("nominal").loop.controller
    x = np.zeros(12)
    x[2], x[3], x[6], x[10] = -2.0, 1.0, 0.1, 0.2
    u = ctrl.hover_input() + np.array([2.0, 0.01, 0.0, 0.0])
    np.testing.assert_array_equal(ctrl.predict_ahead(x, u, 0.0), x)
    # two RK4 steps of 25 ms against the MPC's one of 50 ms
    np.testing.assert_allclose(ctrl.predict_ahead(x, u, 0.05),
                               ctrl.problem.predict(x, u[None, :])[1], atol=1e-4)


def test_vehicle_time_is_taken_from_the_least_delayed_sample():
    """A sample handled late (it waited while a control step ran) must not make the
    vehicle's time now lag: the daemon's realtime query uses the minimum delay."""
    from dfav_fc.adapters.clock import VehicleTimeMap

    vt = VehicleTimeMap(window_s=2.0)
    assert vt.now_us(100.0) is None
    wall0 = 100.0
    for k, late_s in enumerate((0.0, 0.03, 0.012, 0.0, 0.045)):     # 100 Hz stamps
        vt.observe(k * 10_000, wall0 + k * 0.01 + late_s)
    # vehicle time = wall - wall0 (the on-time samples), whatever the late ones said
    assert vt.now_us(wall0 + 0.25) == 250_000
    # older than the window: the on-time samples are forgotten, the late one remains
    vt.observe(300_000, wall0 + 3.0 + 0.02)
    assert vt.now_us(wall0 + 3.02) == 300_000
    vt.observe(0, 200.0)                                          # the vehicle restarted
    assert vt.now_us(200.5) == 500_000


def test_realtime_stack_starts_from_the_attitudes_instant_and_predicts_its_age():
    """Realtime, asked at a later instant than its newest attitude sample, the stack gives
    the loop the estimate at that sample's instant and its age (the loop predicts over
    it); lockstep gives the estimate as it is."""
    from dfav_fc.core.estimator import StateEstimate

    stack = FlightStack(StackConfig(controller="cfc", lockstep=False,
                                    commander=CommanderConfig(params=P)))
    stack.build_controller()
    est = stack.estimator
    q = (1.0, 0.0, 0.0, 0.0)
    assert est.on_local_position_ned(1_000_000, (0.0, 0.0, -2.0), (1.0, 0.0, 0.0))
    assert est.on_attitude_quaternion(1_000_000, q, (0.0, 0.0, 0.0))
    assert est.on_highres_imu(1_000_000, (0.0, 0.0, -9.81), (0.0, 0.0, 0.0), (0.2, 0.0, 0.4))
    late: StateEstimate = est.estimate(1_030_000)
    assert late.valid and late.x[0] == pytest.approx(0.03)        # position predicted
    x, age = stack._control_state(late)
    assert age == pytest.approx(0.03) and x[0] == pytest.approx(0.0)
    stack.loop.latency_aware = False
    x, age = stack._control_state(late)
    assert age == 0.0 and x[0] == pytest.approx(0.03)
