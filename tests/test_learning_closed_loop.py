"""Proposed controller (physics + adaptive SINDy) in the in-process lockstep loop."""

import time

import numpy as np

from dfav_fc.core.library import N_OUT
from dfav_fc.core.mpc import ProblemOne
from dfav_fc.core.params import VehicleParams
from dfav_fc.core.setpoints import HoldReference
from sim_bridge.lockstep import attach_learner, make_loop, run_lockstep
from sim_bridge.plant import PlantConfig
from sim_bridge.scenario import plant_config

P = VehicleParams()
HOLD = (0.0, 0.0, -50.0)


def position_error(log) -> tuple[np.ndarray, np.ndarray]:
    a = log.arrays()
    return a["t_s"], np.linalg.norm(a["x"][:, :3] - a["x_ref"][:, :3], axis=1)


def test_case1_hover_holds_within_2_cm_once_the_baseline_is_in():
    loop = make_loop("proposed", HoldReference(HOLD, params=P), P)
    il = attach_learner(loop)
    builds = ProblemOne.builds
    log = run_lockstep(loop, plant_config(1, seed=0), 10.0, measurement_rate_hz=100,
                       on_measurement=il.on_measurement, before_step=il.before_step,
                       step_hook=il.step_hook)
    t, err = position_error(log)
    versions = np.asarray(log.model_version)
    assert versions.max() >= 1, il.learner.status()
    t_in = t[np.argmax(versions > 0)]
    before = err[(t >= 2.0) & (t < t_in)]
    after = err[t >= t_in + 2.0]
    print(f"case 1 hover: model in at {t_in:.2f} s; error before {before.mean() * 100:.1f} cm,"
          f" after {after.max() * 100:.2f} cm (max)")
    assert before.mean() > 0.05          # physics alone leaves an offset (30 % uncertainty)
    assert after.max() < 0.02            # the learned model removes it
    assert ProblemOne.builds == builds   # every update was a parameter change
    assert il.sink.counters["rollbacks"] == 0


def test_watchdog_rolls_back_a_model_that_flies_badly():
    loop = make_loop("proposed", HoldReference(HOLD, params=P), P)
    il = attach_learner(loop)  # no measurements are fed: the learner stays idle
    names = il.sink.feature_names
    wrong = np.zeros((len(names), N_OUT))
    wrong[names.index("1"), 2] = 8.0  # claims 8 m/s^2 (bounded to ~5) of extra downward pull

    def before(t_s: float) -> None:
        if abs(t_s - 1.0) < 1e-9:
            assert il.sink.offer(5, names, wrong)
        il.before_step(t_s)

    log = run_lockstep(loop, PlantConfig(), 8.0, before_step=before,
                       step_hook=il.step_hook)
    t, err = position_error(log)
    assert il.sink.counters["rollbacks"] == 1, il.sink.events
    assert err[(t > 1.0) & (t < 4.0)].max() > 0.25       # the bad model did hurt
    assert err[t > 7.0].max() < 0.02                      # and the vehicle recovered
    assert loop.controller.model_version == 0 and not np.any(loop.controller.coef)
    assert not il.sink.offer(5, names, wrong) and il.sink.counters["refused_bad"] == 1


def test_learner_thread_feeds_the_loop_without_blocking_it():
    loop = make_loop("proposed", HoldReference(HOLD, params=P), P)
    il = attach_learner(loop, synchronous=False)
    try:
        log = run_lockstep(loop, plant_config(1, seed=1), 8.0, measurement_rate_hz=100,
                           on_measurement=il.on_measurement, before_step=il.before_step)
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and il.learner.status()["current_version"] is None:
            time.sleep(0.05)
        st = il.learner.status()
        assert st["alive"] and st["current_version"] is not None, st
        assert il.sink.apply_pending(8.0) is not None or loop.controller.model_version > 0
        offered = st["counters"]["offered"]
        assert offered == 800  # every sample offered; offer() never blocked the loop
        assert len(log.t_s) == 160
    finally:
        il.learner.stop()
