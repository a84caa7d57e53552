"""Controller: Problem 1 + Algorithm 1 + comparators in the in-process lockstep loop."""

import dataclasses

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from dfav_fc.core.actuators import allocate, input_bounds
from dfav_fc.core.controller import Controller, ControllerConfig
from dfav_fc.core.dob import DisturbanceObserver, DobConfig
from dfav_fc.core.estimator import Estimator, EstimatorConfig
from dfav_fc.core.frames import quat_from_euler_zyx
from dfav_fc.core.model import rk4_step
from dfav_fc.core.mpc import MpcConfig, ProblemOne
from dfav_fc.core.params import ActuatorLimits, VehicleParams
from dfav_fc.core.reference import make_trajectory
from dfav_fc.core.setpoints import HoldReference, TrajectoryReference
from dfav_fc.core.trim import trim_hover
from sim_bridge.lockstep import make_loop, run_lockstep
from sim_bridge.plant import PlantConfig
from sim_bridge.scenario import plant_config

P = VehicleParams()
LIM = ActuatorLimits()
HOLD = (0.0, 0.0, -50.0)


def hover_flight(kind: str, plant_cfg: PlantConfig, duration_s: float = 6.0,
                 offset=(0.3, -0.2, 0.2), config: ControllerConfig | None = None):
    loop = make_loop(kind, HoldReference(HOLD, params=P), P, config=config)
    x0 = np.zeros(12)
    x0[0:3] = np.array(HOLD) + np.array(offset)
    return loop, run_lockstep(loop, plant_cfg, duration_s, x0=x0)


def final_error_m(log, last_s: float = 2.0) -> float:
    a = log.arrays()
    m = a["t_s"] >= a["t_s"][-1] - last_s
    return float(np.max(np.linalg.norm(a["x"][m, :3] - a["x_ref"][m, :3], axis=1)))


def test_hover_settles_and_holds_within_1_cm_on_the_nominal_plant():
    _, log = hover_flight("nominal", PlantConfig())
    assert "mpc" in log.mode  # the initial offset is outside the terminal region
    assert final_error_m(log) < 0.01


@pytest.mark.parametrize("name", ["helix", "takeoff_bank_turn"])
def test_feasible_trajectories_tracked_within_5_cm(name):
    traj = make_trajectory(name, "feasible")
    loop = make_loop("nominal", TrajectoryReference(traj, P, offset_ned_m=(0, 0, -50)), P)
    log = run_lockstep(loop, PlantConfig(), 10.0)
    mae = log.position_mae_m(after_s=2.0)
    print(f"{name}: position MAE after 2 s = {mae} m")
    assert np.all(mae <= 0.05)


def test_case1_cfc_hover_is_offset_free_and_nominal_offset_is_reported():
    cfg = plant_config(1, seed=0)
    _, log_cfc = hover_flight("cfc", cfg, 8.0)
    _, log_nom = hover_flight("nominal", cfg, 8.0)
    err_cfc, err_nom = final_error_m(log_cfc), final_error_m(log_nom)
    print(f"case 1 hover offset: MPC-CFC {err_cfc * 100:.2f} cm, nominal MPC "
          f"{err_nom * 100:.2f} cm")
    assert err_cfc < 0.02
    assert err_nom > err_cfc


def test_learned_coefficients_change_prediction_without_rebuild():
    loop = make_loop("proposed", HoldReference(HOLD, params=P), P)
    ctrl = loop.controller
    builds = ProblemOne.builds
    x = trim_hover(P).x.copy()
    x[3] = 2.0  # moving, so velocity-dependent features are active
    u = np.tile(trim_hover(P).u, (5, 1))
    before = ctrl.problem.predict(x, u, coef=ctrl.coef)
    coef = np.zeros(ctrl.n_coef)
    coef[0] = -0.8  # constant term of the first output (body-x acceleration)
    ctrl.set_coefficients(coef, version=7)
    after = ctrl.problem.predict(x, u, coef=ctrl.coef)
    assert not np.allclose(before, after)
    act = ctrl.step(x, loop.reference.window(0.0, ctrl.problem.n, 0.05))
    assert act.mode in ("mpc", "lqr") and np.all(np.isfinite(act.u))
    assert ProblemOne.builds == builds and ctrl.model_version == 7
    with pytest.raises(ValueError):
        ctrl.set_coefficients(np.full(ctrl.n_coef, np.nan))


def _assert_actions_safe(log):
    lo, hi = input_bounds(P, LIM)
    u = np.asarray(log.u_cmd)
    assert np.all(np.isfinite(u))
    assert np.all(u >= lo - 1e-12) and np.all(u <= hi + 1e-12)


def test_forced_solver_failure_falls_back_and_keeps_flying():
    cfg = ControllerConfig(kind="nominal", mpc=MpcConfig(qp_active_set_iter_max=0,
                                                                 qp_iter_max=1))
    _, log = hover_flight("nominal", PlantConfig(), 4.0, config=cfg)
    assert "fallback_lqr" in log.mode and "mpc" not in log.mode
    _assert_actions_safe(log)
    assert final_error_m(log, 1.0) < 0.5  # still flying near the hold point


def test_a_failed_solve_does_not_poison_the_next_one():
    """A QP that fails (here: absurd body rates, HPIPM stops at its minimum step) leaves no
    stale guess behind: the next solve starts cold from the reference and succeeds."""
    loop = make_loop("nominal", HoldReference(HOLD, params=P), P)
    pb = loop.controller.problem
    h = trim_hover(P, LIM)
    x = h.x.copy()
    x[0:3] = HOLD
    xr, ur = np.tile(x, (pb.n + 1, 1)), np.tile(h.u, (pb.n, 1))
    assert pb.solve(x, xr, ur).success
    for _ in range(3):
        bad = x.copy()
        bad[9:12] = 1e3
        assert not pb.solve(bad, xr, ur).success
    res = pb.solve(x, xr, ur)
    assert res.success and np.all(np.isfinite(res.u_plan))
    assert np.max(np.abs(res.u_plan[0] - h.u)) < 0.05 * max(1.0, float(np.max(np.abs(h.u))))


def test_forced_deadline_miss_uses_the_shifted_plan_then_lqr():
    loop = make_loop("nominal", HoldReference(HOLD, params=P), P)
    ctrl = loop.controller
    x = trim_hover(P).x.copy()
    x[0:3] = np.array(HOLD) + [0.5, 0.0, 0.3]
    ref = loop.reference.window(0.0, ctrl.problem.n, 0.05)
    first = ctrl.step(x, ref)
    assert first.mode == "mpc"
    plan_u = ctrl._plan_u.copy()
    ctrl.config = dataclasses.replace(ctrl.config, deadline_s=1e-9)
    modes = [ctrl.step(x, ref) for _ in range(ctrl.problem.n + 2)]
    assert modes[0].mode == "fallback_plan" and modes[0].reason == "deadline"
    lo, hi = input_bounds(P, LIM)
    assert np.allclose(modes[0].u, np.clip(plan_u[1], lo, hi))  # the plan, shifted by one
    assert np.allclose(modes[1].u, np.clip(plan_u[2], lo, hi))
    assert modes[-1].mode == "fallback_lqr"
    for a in modes:
        assert np.all(np.isfinite(a.u))
    _, log = hover_flight("nominal", PlantConfig(), 3.0, config=ControllerConfig(
        kind="nominal", deadline_s=1e-9))
    _assert_actions_safe(log)
    assert set(log.mode) <= {"fallback_lqr", "fallback_plan", "lqr"}


_CTRL_CACHE: dict = {}


def _shared_loop():
    if "loop" not in _CTRL_CACHE:
        _CTRL_CACHE["loop"] = make_loop("proposed", HoldReference(HOLD, params=P), P)
    return _CTRL_CACHE["loop"]


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(pos=st.lists(st.floats(-3, 3), min_size=3, max_size=3),
       vel=st.lists(st.floats(-4, 4), min_size=3, max_size=3),
       eul=st.lists(st.floats(-0.7, 0.7), min_size=3, max_size=3),
       rates=st.lists(st.floats(-2.5, 2.5), min_size=3, max_size=3),
       t=st.floats(0, 20), use_traj=st.booleans())
def test_property_action_finite_and_within_bounds(pos, vel, eul, rates, t, use_traj):
    ctrl = _fresh_controller("proposed")
    if use_traj:
        ref_src = TrajectoryReference(make_trajectory("helix", "feasible"), P,
                                      offset_ned_m=HOLD)
    else:
        ref_src = HoldReference(HOLD, params=P)
    ref = ref_src.window(t, ctrl.problem.n, 0.05)
    x = np.concatenate([ref.x_ref[0, :3] + pos, vel, eul, rates])
    act = ctrl.step(x, ref)
    lo, hi = input_bounds(P, LIM)
    assert np.all(np.isfinite(act.u))
    assert np.all(act.u >= lo - 1e-12) and np.all(act.u <= hi + 1e-12)
    al = allocate(act.u, P, LIM)
    assert 0 <= al.omega_r_rad_s <= LIM.omega_r_max_rad_s
    assert np.all(np.abs(al.delta_rad) <= LIM.delta_max_rad + 1e-12)


# The whole state range the estimator can hand the controller (EstimatorConfig's plausibility
# bounds: |position| <= 1e5 m, |velocity| <= 200 m/s per axis, any attitude, |rate| <= 35
# rad/s), with half of the draws near the reference so ordinary states stay covered too.
_EST = EstimatorConfig()


def _axis(bound: float, near: float) -> st.SearchStrategy[float]:
    return st.one_of(st.floats(-near, near), st.floats(-bound, bound))


def _fresh_controller(kind: str):
    """A controller with no history (warm start, plan, target offsets) on the one compiled
    problem: every example starts from the same controller state, so a failure replays."""
    shared = _shared_loop().controller
    shared.problem.reset_warm_start()
    return Controller(ControllerConfig(kind=kind), P, LIM, shared.problem.discrepancy,
                      problem=shared.problem)


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(pos=st.lists(_axis(_EST.max_position_m, 3.0), min_size=3, max_size=3),
       vel=st.lists(_axis(_EST.max_velocity_m_s, 4.0), min_size=3, max_size=3),
       phi=_axis(np.pi, 0.7), theta=_axis(np.pi / 2, 0.7), psi=_axis(np.pi, 0.7),
       rates=st.lists(_axis(_EST.max_gyro_rad_s, 2.5), min_size=3, max_size=3),
       t=st.floats(0, 20), use_traj=st.booleans(),
       kind=st.sampled_from(["proposed", "cfc", "nominal"]))
def test_property_any_state_the_estimator_accepts_gives_a_bounded_action(
        pos, vel, phi, theta, psi, rates, t, use_traj, kind):
    """The state comes out of the estimator itself (position, attitude and IMU messages
    at the bounds it accepts), so the range is the estimator's, not a guess."""
    ctrl = _fresh_controller(kind)
    if use_traj:
        ref_src = TrajectoryReference(make_trajectory("helix", "feasible"), P,
                                      offset_ned_m=HOLD)
    else:
        ref_src = HoldReference(HOLD, params=P)
    ref = ref_src.window(t, ctrl.problem.n, 0.05)
    p = np.clip(ref.x_ref[0, :3] + np.asarray(pos), -_EST.max_position_m, _EST.max_position_m)
    est = Estimator(_EST)
    t_us = 1_000_000
    assert est.on_highres_imu(t_us, (0.0, 0.0, -9.80665), rates, None)
    assert est.on_attitude_quaternion(t_us, tuple(quat_from_euler_zyx(phi, theta, psi)), rates)
    assert est.on_local_position_ned(t_us, tuple(p), tuple(vel))
    e = est.estimate(t_us)
    assert e.valid
    if kind == "cfc":
        ctrl.observe(e.x, ctrl.hover_input(), 0.05)
    act = ctrl.step(e.x, ref)
    lo, hi = input_bounds(P, LIM)
    assert np.all(np.isfinite(act.u)), act
    assert np.all(act.u >= lo - 1e-12) and np.all(act.u <= hi + 1e-12), act
    al = allocate(act.u, P, LIM)
    assert 0 <= al.omega_r_rad_s <= LIM.omega_r_max_rad_s
    assert np.all(np.abs(al.delta_rad) <= LIM.delta_max_rad + 1e-12)


def test_dob_converges_to_a_constant_disturbance():
    import casadi as ca

    from dfav_fc.core.model import model_functions

    d_true = np.array([0.4, -0.3, 0.8, 0.3, -0.2, 0.1])
    dt = 0.05
    obs = DisturbanceObserver(P, DobConfig(gain_1_s=8.0))
    tr = trim_hover(P)
    x = tr.x.copy()
    x[2] = -50
    f = model_functions().f
    xs = ca.SX.sym("x", 12)
    e = np.zeros((12, 6))
    e[[3, 4, 5, 9, 10, 11], range(6)] = 1.0
    fd = ca.Function("fd", [xs], [f(xs, tr.u, np.zeros(3), P.to_vector()) + e @ d_true])
    step = ca.Function("s", [xs], [rk4_step(lambda a, *_: fd(a), xs, None, None, None, dt, 10)])
    for _ in range(30):  # 1.5 s = 12 observer time constants, open loop
        obs.update(x, tr.u, dt)
        x = np.asarray(step(x)).ravel()
    est = obs.update(x, tr.u, dt)
    assert np.allclose(est, d_true, rtol=0.02, atol=0.02)


def test_dob_holds_its_estimate_through_ground_contact_and_goes_on_from_it():
    """Near the ground the stack holds the observer (``FlightStack._observer_held``): a
    touch-down (the down velocity jumps, the ground's reaction acts) is not integrated,
    and integration resumes from the held estimate, without a kick."""
    dt = 0.05
    tr = trim_hover(P)
    x = tr.x.copy()

    def observer():
        obs = DisturbanceObserver(P, DobConfig(gain_1_s=8.0))
        obs.update(x, tr.u, dt)
        obs.z = obs.z + np.array([0.5, 0.0, -1.0, 0.0, 0.0, 0.0])   # an estimate to keep
        return obs, obs.update(x, tr.u, dt)

    held_obs, held = observer()
    free_obs, _ = observer()
    touched = x.copy()
    touched[5] = 0.4                       # the down velocity at touch-down
    free = free_obs.update(touched, tr.u, dt)
    assert abs(free[2] - held[2]) > 2.0    # integrated: a 3 m/s^2 kick on the down row
    for _ in range(20):
        assert np.array_equal(held_obs.hold(touched, tr.u), held)
    resumed = held_obs.update(touched, tr.u, dt)   # one period on from the held estimate
    assert np.max(np.abs(resumed - held)) < 1.0
    fresh = DisturbanceObserver(P, DobConfig(gain_1_s=8.0))
    assert np.array_equal(fresh.hold(x, tr.u), np.zeros(6))   # held before it ran: zero


def test_lqr_fallback_survives_a_large_position_step():
    """With the solver failing every step, a 5 m step is flown on the saturated LQR law."""
    cfg = ControllerConfig(kind="nominal", mpc=MpcConfig(qp_active_set_iter_max=0,
                                                                 qp_iter_max=1))
    _, log = hover_flight("nominal", PlantConfig(), 14.0, offset=(5.0, 0.0, 0.0), config=cfg)
    assert "fallback_lqr" in log.mode and "mpc" not in log.mode
    a = log.arrays()
    assert np.max(np.abs(a["x"][:, 6:8])) < np.pi / 4      # tilt stays bounded
    assert final_error_m(log, 2.0) < 0.1                    # and it arrives


def test_observer_restarts_after_a_state_gap_instead_of_failing_every_step():
    """A gap longer than the DOB can integrate (state lost for 0.5 s at L = 8 /s) restarts
    the observer; the next steps run normally (they used to raise on every step after)."""
    from dfav_fc.core.setpoints import HoldReference
    from sim_bridge.lockstep import make_loop

    loop = make_loop("cfc", HoldReference((0.0, 0.0, -5.0)), VehicleParams())
    x = loop.reference.window(0.0, 1, 0.05).x_ref[0].copy()
    loop.step(0.0, x)
    loop.step(0.05, x)
    out = loop.step(0.55, x)                      # 0.5 s since the last step
    assert np.all(np.isfinite(out.action.u))
    assert loop.controller.observer_restarts == 1
    out = loop.step(0.60, x)
    assert np.all(np.isfinite(out.action.u)) and loop.controller.observer_restarts == 1
