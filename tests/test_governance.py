"""Learning governance: a learned model flies only while it predicts better than physics.

The unit tests drive the one model gate with Eq. 12 samples of a known discrepancy. The
flight test is the hover of ``test_process_faults``' learner-kill test, in process and in
lockstep (deterministic): a learner fed from 7.33 s of hover on fits its 150-sample
baseline, whose pitch row (``q_dot ~ -154 sin(theta) + 7 q``, the vane-effectiveness error
aliased onto the state by the feedback) flew the vehicle off ~10 s after the update.
"""

import dataclasses

import numpy as np
import pytest

from dfav_fc.core.governance import GovernanceConfig, PredictionWindow, mse_per_output
from dfav_fc.core.library import default_library, flatten_coefficients
from dfav_fc.core.model_gate import ModelGate
from dfav_fc.core.params import VehicleParams
from dfav_fc.core.setpoints import HoldReference
from sim_bridge.lockstep import make_loop

NAMES = default_library(VehicleParams()).names
N_F = len(NAMES)


@pytest.fixture(scope="module")
def loop():
    return make_loop("proposed", HoldReference((0.0, 0.0, -50.0)), VehicleParams())


def _offset_model(az_m_s2: float) -> np.ndarray:
    coef = np.zeros((N_F, 6))
    coef[NAMES.index("1"), 2] = az_m_s2
    return coef


def _feed_samples(gate: ModelGate, t0_s: float, t1_s: float, sample, rng) -> float:
    """100 Hz samples ``sample(t) -> (library row, noiseless target)`` plus sensor noise;
    the control loop's monitor every 50 ms. Returns the time reached."""
    t = t0_s
    while t < t1_s - 1e-9:
        row, target = sample(t)
        target = target + rng.normal(0.0, [0.03, 0.03, 0.1, 0.5, 0.5, 0.3])
        gate.observe_sample(int(round(t * 1e6)), row, target)
        t += 0.01
        if round(t * 100) % 5 == 0:
            gate.monitor(t, 0.0)
    return t


def _feed(gate: ModelGate, t0_s: float, t1_s: float, az_m_s2: float, rng) -> float:
    """The true discrepancy is a constant az offset."""
    row = np.zeros(N_F)
    row[NAMES.index("1")] = 1.0
    target = np.zeros(6)
    target[2] = az_m_s2
    return _feed_samples(gate, t0_s, t1_s, lambda t: (row, target), rng)


def test_config_bounds():
    GovernanceConfig()
    for bad in ({"min_window_samples": 5}, {"holdout_samples": 0},
                {"worse_margin": -0.1}, {"urgent_ratio": 0.5},
                {"output_scale": (0.05,) * 5}, {"output_scale": (0.05,) * 5 + (0.0,)}):
        with pytest.raises(ValueError):
            GovernanceConfig(**bad)


def test_prediction_window_and_errors():
    w = PredictionWindow(3)
    assert w.add(1, np.ones(2), np.zeros(6)) and not w.add(1, np.ones(2), np.zeros(6))
    assert not w.add(2, np.array([np.nan, 1.0]), np.zeros(6))     # non-finite: refused
    for t in (2, 3, 4):
        w.add(t, np.ones(2), np.full(6, 2.0))
    assert len(w) == 3
    theta, y = w.since(2)
    assert theta.shape == (2, 2)
    coef = np.zeros((2, 6))
    coef[0, :] = 2.0                                      # predicts the target exactly
    assert np.allclose(mse_per_output(theta, y, flatten_coefficients(coef)), 0.0)
    assert np.allclose(mse_per_output(theta, y, None), 4.0)


def test_watchdog_runs_for_as_long_as_the_model_flies(loop):
    """A model that fits flies on; when the vehicle changes 6 s later (beyond the 3 s
    post-update watch) it predicts worse than physics and goes, and stays refused."""
    ctrl = loop.controller
    ctrl.set_coefficients(np.zeros(ctrl.n_coef), 0)
    gate = ModelGate(ctrl, NAMES, governance=GovernanceConfig())
    rng = np.random.default_rng(0)
    t = _feed(gate, 0.0, 1.0, -0.8, rng)
    assert gate.offer(1, NAMES, _offset_model(-0.8))
    assert gate.apply_pending(t) == 1
    t = _feed(gate, t, 7.0, -0.8, rng)                     # it predicts the data: kept
    assert ctrl.model_version == 1 and gate.counters["prediction_rollbacks"] == 0
    t_change = t
    t = _feed(gate, t, 10.0, +0.3, rng)                    # the discrepancy changed
    assert gate.counters["prediction_rollbacks"] == 1, gate.events
    assert ctrl.model_version == 0 and not np.any(ctrl.coef)       # physics again
    t_rb = gate.events[-1][0]
    assert t_change < t_rb <= t_change + 1.0, gate.events            # within 1 s
    # what the daemon tells the ground (one STATUSTEXT per event past those it reported)
    assert gate.n_events == 1 and gate.events_since(1) == []
    assert "v1 rolled back to physics" in gate.events_since(0)[0][1], gate.events
    assert not gate.offer(1, NAMES, _offset_model(-0.8))           # rolled back: refused
    assert gate.counters["refused_bad"] == 1
    gate.offer(2, NAMES, _offset_model(0.3))
    assert gate.apply_pending(t + gate.watchdog.cooldown_s) == 2     # a new version flies
    ctrl.set_coefficients(np.zeros(ctrl.n_coef), 0)


def test_the_gate_keeps_its_newest_events_and_counts_them_all(loop):
    """Bounded however long it flies; a reader that fell behind gets what is kept."""
    from dfav_fc.core.model_gate import EVENTS_KEPT

    gate = ModelGate(loop.controller, NAMES, governance=GovernanceConfig())
    for k in range(EVENTS_KEPT + 10):
        gate._event(0.1 * k, f"event {k}")
    assert gate.n_events == EVENTS_KEPT + 10 and len(gate.events) == EVENTS_KEPT
    assert [t for _, t in gate.events_since(EVENTS_KEPT + 7)] == [
        f"event {k}" for k in range(EVENTS_KEPT + 7, EVENTS_KEPT + 10)]
    assert gate.events_since(0)[0][1] == "event 10"          # the oldest kept
    assert gate.events_since(gate.n_events) == []


def test_a_model_matching_physics_is_never_rolled_back(loop):
    """No discrepancy at all: a (useless) small model is within the margin of physics."""
    ctrl = loop.controller
    ctrl.set_coefficients(np.zeros(ctrl.n_coef), 0)
    gate = ModelGate(ctrl, NAMES, governance=GovernanceConfig())
    rng = np.random.default_rng(1)
    t = _feed(gate, 0.0, 0.5, 0.0, rng)
    gate.offer(1, NAMES, _offset_model(0.01))
    gate.apply_pending(t)
    _feed(gate, t, 10.0, 0.0, rng)
    assert gate.counters["prediction_rollbacks"] == 0 and ctrl.model_version == 1
    ctrl.set_coefficients(np.zeros(ctrl.n_coef), 0)


def test_judged_updates_refuse_a_gust_fit_and_keep_the_dwell(loop):
    """With ``judge_updates``: a refit that is worse on the data after its arrival is
    refused and counted as a gust refit; a better one waits out the dwell unless the
    flying model is far off."""
    ctrl = loop.controller
    ctrl.set_coefficients(np.zeros(ctrl.n_coef), 0)
    gov = GovernanceConfig(judge_updates=True, min_dwell_s=2.0)
    gate = ModelGate(ctrl, NAMES, governance=gov)
    rng = np.random.default_rng(2)
    t = _feed(gate, 0.0, 0.5, -0.8, rng)
    gate.offer(1, NAMES, _offset_model(-0.8))
    assert gate.apply_pending(t) is None                   # waits for post-arrival data
    t = _feed(gate, t, t + 0.3, -0.8, rng)
    assert gate.apply_pending(t) == 1                      # far better than physics
    t_applied = t
    gate.offer(2, NAMES, _offset_model(-0.2))              # a fit of a transient
    t = _feed(gate, t, t + 0.3, -0.8, rng)
    assert gate.apply_pending(t) is None and gate.counters["refused_not_better"] == 1
    assert gate.gust_refits == 1 and ctrl.model_version == 1
    gate.offer(3, NAMES, _offset_model(-0.9))              # the vehicle changed a little
    t = _feed(gate, t, t + 0.3, -0.9, rng)
    assert gate.apply_pending(t) is None and gate.counters["dwell_waits"] == 1
    applied = None
    while applied is None and t < t_applied + 3.0:
        t = _feed(gate, t, t + 0.05, -0.9, rng)
        applied = gate.apply_pending(t)
    assert applied == 3 and 2.0 <= t - t_applied < 2.1     # once the dwell is over
    ctrl.set_coefficients(np.zeros(ctrl.n_coef), 0)


# The model the learner fitted on 1.5 s of hover data before attitude terms were excluded
# from its fits (docs/learner.md, "Attitude terms"; dfav_fc/core/governance.py): a pitch
# "spring" q_dot = -154 sin(theta), a known bad model for the watchdog. Planted, not
# learned: since the estimator predicts the velocity to the control instant, the learner's
# own hover fits with the attitude terms allowed no longer fly the vehicle off (2 cm).
SPRING = (("sin(theta)", 4, -154.0),)


def _hover(governance, planted=None, **learner) -> tuple[float, dict]:
    """20 s hover at 2.5 m, Case 1 seed 0 vehicle, learned-dob; the learner sees the
    samples from 7.33 s on, fits a 150-sample baseline and never recovers (the kill
    test's ``LEARN_ONCE``). ``learner``: LearnerConfig fields over STACK_LEARNER's.
    ``planted``: (feature, output, value) terms of a model offered to the gate at 7.5 s
    instead (the learner then stays off). Returns (max distance from the hold point m,
    gate counters)."""
    from dfav_fc.core.modes import CommanderConfig
    from dfav_fc.learner import STACK_LEARNER, LearnerThread
    from dfav_fc.stack import FlightStack, StackConfig
    from sim_bridge import harness
    from sim_bridge.scenario import plant_config
    from sim_bridge.sensors import SensorConfig

    class LateLearner(LearnerThread):
        def offer(self, sample, block_s=0.0):
            return True if sample.t_us < 7_330_000 else super().offer(sample, block_s)

    params = VehicleParams()
    stack = FlightStack(StackConfig(controller="learned-dob", ground_hold=False,
                                    commander=CommanderConfig(params=params),
                                    governance=governance))
    stack.build_controller()
    learner_thread = None
    if planted is None:
        cfg = dataclasses.replace(STACK_LEARNER, baseline_samples=150, recovery_samples=20000,
                                  recovery_max_samples=20000, **learner)
        learner_thread = LateLearner(params, cfg,
                                     library=stack.loop.controller.problem.discrepancy.library)
        stack.attach_learner(learner_thread)
        learner_thread.start()
    coef = np.zeros((N_F, 6))
    for name, out, value in planted or ():
        coef[NAMES.index(name), out] = value
    x0 = np.zeros(12)
    x0[2] = -2.5
    vehicle = harness.study_vehicle(plant_config(1, seed=0, fault_time_s=1e3), x0,
                                    SensorConfig(seed=0))
    worst = [0.0]

    def start(st, t_s):
        assert st.commander.arm(t_s).accepted
        assert st.commander.goto(t_s, (0.0, 0.0, -2.5)).accepted

    def on_step(t_s, cmd, x):
        if planted is not None and abs(t_s - 7.5) < 1e-6:
            assert stack.gate.offer(1, NAMES, coef)
        worst[0] = max(worst[0], float(np.linalg.norm(x[0:3] - (0.0, 0.0, -2.5))))
        if worst[0] > 5.0:
            raise harness.StopFlight()

    try:
        harness.fly(stack, vehicle, 20.0, on_step=on_step, before_first_step=start)
    finally:
        if learner_thread is not None:
            learner_thread.stop()
    if learner_thread is not None:
        assert learner_thread.status()["counters"]["published"] == 1
    return worst[0], dict(stack.gate.counters)


@pytest.mark.slow
def test_hover_fitted_model_that_flew_the_vehicle_off_is_rolled_back():
    # Without governance the hover-fitted spring flies the vehicle metres off (to the 5 m
    # stop; measured 2026-12-22), with it the gate rolls it back on its prediction error.
    off, counters = _hover(None, SPRING)
    assert off > 2.0 and counters["applied"] == 1 and counters["rollbacks"] == 0, counters
    worst, counters = _hover(GovernanceConfig(), SPRING)
    assert counters["prediction_rollbacks"] == 1, counters
    assert worst < 0.2, (worst, counters)


@pytest.mark.slow
def test_without_attitude_terms_the_hover_fitted_model_holds_without_a_watchdog():
    # The same hover and data with the default library: no spring to fit, so the model
    # flies and holds, with nothing to roll back.
    worst, counters = _hover(None)
    assert counters["applied"] == 1 and counters["rollbacks"] == 0, counters
    assert worst < 0.2, (worst, counters)


def _feed_fast(gate: ModelGate, t0_s: float, t1_s: float, k_true: float, offset: float,
               rng) -> float:
    """The discrepancy is ``offset + k_true * vb_x`` with vb_x a 3 Hz oscillation: a
    state-dependent term faster than the observer (L = 8/s) can follow."""
    ix, i1 = NAMES.index("vb_x"), NAMES.index("1")

    def sample(t: float):
        row = np.zeros(N_F)
        row[i1] = 1.0
        row[ix] = np.sin(2 * np.pi * 3.0 * t)
        target = np.zeros(6)
        target[0] = offset + k_true * row[ix]
        return row, target

    return _feed_samples(gate, t0_s, t1_s, sample, rng)


def _vbx_model(k: float) -> np.ndarray:
    coef = np.zeros((N_F, 6))
    coef[NAMES.index("vb_x"), 0] = k
    return coef


@pytest.fixture(scope="module")
def dob_loop():
    return make_loop("learned-dob", HoldReference((0.0, 0.0, -50.0)), VehicleParams())


def test_with_an_observer_the_baseline_is_physics_plus_that_observer(dob_loop):
    """learned-dob flies a disturbance observer on what the model leaves, so the gate
    judges its model against physics + the observer, not physics alone:

    * a model wrong about a constant offset (what the observer takes anyway) flies on,
      where the proposed controller's gate rolls it back (the first test);
    * a model of a fast state-dependent term flies on, and one with that term's sign
      wrong (twice the error the observer cannot follow) is rolled back."""
    from dfav_fc.core.governance import observer_alpha

    ctrl = dob_loop.controller
    assert ctrl.dob is not None
    ctrl.set_coefficients(np.zeros(ctrl.n_coef), 0)
    gate = ModelGate(ctrl, NAMES, governance=GovernanceConfig())
    rng = np.random.default_rng(3)
    t = _feed(gate, 0.0, 1.0, -0.8, rng)
    assert gate.offer(1, NAMES, _offset_model(-0.8)) and gate.apply_pending(t) == 1
    t = _feed(gate, t, 10.0, +0.3, rng)                    # the offset changed: DOB's job
    assert gate.counters["prediction_rollbacks"] == 0 and ctrl.model_version == 1

    ctrl.set_coefficients(np.zeros(ctrl.n_coef), 0)
    gate = ModelGate(ctrl, NAMES, governance=GovernanceConfig())
    t = _feed_fast(gate, 0.0, 1.0, 0.6, 0.2, rng)
    assert gate.offer(1, NAMES, _vbx_model(0.6)) and gate.apply_pending(t) == 1
    t = _feed_fast(gate, t, 6.0, 0.6, 0.2, rng)            # right: it flies on
    assert gate.counters["prediction_rollbacks"] == 0 and ctrl.model_version == 1
    gate.offer(2, NAMES, _vbx_model(-0.6))
    assert gate.apply_pending(t) == 2
    _feed_fast(gate, t, 9.0, 0.6, 0.2, rng)                # wrong sign: rolled back
    assert gate.counters["prediction_rollbacks"] == 1, gate.events
    assert ctrl.model_version == 0 and not np.any(ctrl.coef)
    # The observer's weight per sample: 1 - exp(-L dt), none without an observer.
    assert observer_alpha(8.0, 0.01) == pytest.approx(1 - np.exp(-0.08))
    assert observer_alpha(None, 0.01) == 0.0
    ctrl.set_coefficients(np.zeros(ctrl.n_coef), 0)


def test_observer_prediction_error_is_the_residual_less_its_running_estimate():
    """``mse_per_output`` with an observer: for a constant residual the observer's
    estimate is exact (zero error); for a step it lags by the first-order response."""
    theta = np.zeros((50, 1))
    y = np.full((50, 6), 0.7)
    assert np.allclose(mse_per_output(theta, y, None, observer_alpha=0.1), 0.0)
    y[25:] += 1.0                                          # a step of 1 at sample 25
    a = 0.1
    expected = np.mean(np.r_[np.zeros(24), (1 - a) ** np.arange(25)] ** 2)
    assert np.allclose(mse_per_output(theta, y, None, observer_alpha=a), expected)


def test_a_model_change_is_bumpless_for_the_observer(dob_loop):
    """learned-dob predicts with model + observer estimate; when the gate replaces or
    rolls back the model, that sum must not jump (the observer would need ~3/L to take up
    the difference, and the MPC would fly the kick meanwhile)."""
    ctrl = dob_loop.controller
    ctrl.set_coefficients(np.zeros(ctrl.n_coef), 0)
    ctrl.dob.reset()
    x = np.zeros(12)
    x[2] = -50.0
    u = ctrl._hover.u.copy()
    for _ in range(40):                      # converge on a hover with no disturbance
        ctrl.observe(x, u, 0.05)
    coef = _offset_model(-0.8)
    ctrl.set_coefficients(flatten_coefficients(coef), 1)
    corr = ctrl.dob.correction
    total_before = ctrl.disturbance_estimate + corr(x, u)[[3, 4, 5, 9, 10, 11]]
    assert abs(corr(x, u)[5]) > 0.1         # the model does add a term on the down row
    ctrl.set_coefficients(np.zeros(ctrl.n_coef), 0)          # rolled back to physics
    total_after = ctrl.disturbance_estimate + corr(x, u)[[3, 4, 5, 9, 10, 11]]
    assert np.allclose(total_after, total_before, atol=1e-9)
    ctrl.observe(x, u, 0.05)                 # and the observer goes on from there
    assert np.all(np.isfinite(ctrl.disturbance_estimate))
    ctrl.dob.reset()


def test_a_landing_sets_the_model_aside_and_a_cancelled_one_brings_it_back(loop):
    """While landing the controller flies physics (and its observer) and nothing new is
    applied; when the landing ends without touching down (cancelled: hold) the model that
    flew comes back, under the same watch."""
    ctrl = loop.controller
    ctrl.set_coefficients(np.zeros(ctrl.n_coef), 0)
    gate = ModelGate(ctrl, NAMES, governance=GovernanceConfig())
    rng = np.random.default_rng(1)
    t = _feed(gate, 0.0, 1.0, -0.8, rng)
    assert gate.offer(1, NAMES, _offset_model(-0.8)) and gate.apply_pending(t) == 1
    flown = ctrl.coef.copy()
    assert gate.set_aside(True) and gate.aside
    assert ctrl.model_version == 0 and not np.any(ctrl.coef)         # physics
    assert not gate.set_aside(True)                                  # already aside
    t = _feed(gate, t, 2.0, -0.8, rng)
    assert gate.offer(2, NAMES, _offset_model(-0.9))
    assert gate.apply_pending(t + 10.0) is None                      # none while landing
    assert ctrl.model_version == 0
    assert gate.set_aside(False) and not gate.aside
    assert ctrl.model_version == 1
    np.testing.assert_array_equal(ctrl.coef, flown)
    assert gate.counters["set_aside"] == 1 and gate.counters["rollbacks"] == 0
    # Nothing flying: aside changes nothing, but still nothing is applied meanwhile.
    ctrl.set_coefficients(np.zeros(ctrl.n_coef), 0)
    assert not gate.set_aside(True)
    assert gate.apply_pending(t + 20.0) is None
    assert not gate.set_aside(False) and ctrl.model_version == 0


def test_prediction_window_keeps_the_newest_in_order_across_wraparound():
    """The ring against the plain definition (the newest ``capacity`` accepted samples,
    in time order): random streams with repeated or decreasing stamps and non-finite rows
    (refused), queried at random times and lengths, across many wraps."""
    rng = np.random.default_rng(1)
    for cap in (1, 3, 10, 200):
        w, kept, t = PredictionWindow(cap), [], 0
        for _ in range(2000):
            t += int(rng.integers(-2, 10))
            row, y = rng.normal(size=5), rng.normal(size=6)
            if rng.random() < 0.02:
                row[0] = np.nan
            ok = bool(np.all(np.isfinite(row))) and (not kept or t > kept[-1][0])
            assert w.add(t, row, y) == ok
            if ok:
                kept = (kept + [(t, row, y)])[-cap:]
            assert len(w) == len(kept)
            q = t - int(rng.integers(0, 40 * cap + 5))
            n = None if rng.random() < 0.5 else int(rng.integers(1, cap + 3))
            want = [k for k in kept if k[0] > q]
            want = want[-n:] if n else want
            theta, target = w.since(q, n)
            assert theta.shape[0] == target.shape[0] == len(want)
            if want:
                np.testing.assert_array_equal(theta, np.array([k[1] for k in want]))
                np.testing.assert_array_equal(target, np.array([k[2] for k in want]))
        if len(kept) >= 2:
            assert w.period_s() == pytest.approx(
                (kept[-1][0] - kept[0][0]) * 1e-6 / (len(kept) - 1))


def _mse_one_at_a_time(theta, y, coef_flat, a):
    """The watchdog's error measure as it was written for one model (the reference)."""
    from scipy.signal import lfilter

    r = y if coef_flat is None else y - theta @ np.asarray(coef_flat).reshape(6, -1).T
    if a <= 0.0:
        return np.mean(r ** 2, axis=0)
    est, _ = lfilter([a], [1.0, -(1.0 - a)], r[1:], axis=0, zi=((1.0 - a) * r[:1]))
    est = np.vstack([r[:1], est])
    return np.mean((r[1:] - est[:-1]) ** 2, axis=0)


def test_models_judged_together_get_the_bits_each_gets_alone():
    from dfav_fc.core.governance import mse_per_output, mse_per_output_of

    rng = np.random.default_rng(5)
    for n in (2, 3, 25, 200, 1000):
        theta = rng.normal(size=(n, 72)) * rng.uniform(0.01, 100, 72)
        y = rng.normal(size=(n, 6)) * [0.1, 0.1, 0.3, 2.0, 2.0, 1.0]
        coefs = [rng.normal(size=432) * 0.01, None, rng.normal(size=432) * 1e-4]
        for a in (0.0, 0.05, 0.6):
            together = mse_per_output_of(theta, y, coefs, a)
            for c, got in zip(coefs, together, strict=True):
                want = _mse_one_at_a_time(theta, y, c, a)
                np.testing.assert_array_equal(got, want)
                np.testing.assert_array_equal(mse_per_output(theta, y, c, a), want)
