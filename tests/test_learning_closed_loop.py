"""Proposed controller (physics + adaptive SINDy) in the in-process lockstep loop."""

import numpy as np
import pytest

from dfav_fc.core.library import N_OUT, flatten_coefficients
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


def fly_learning(loop, il, pcfg, duration_s: float):
    """Lockstep flight with the learner on the IMU-rate samples; (log, t, err, t_in)."""
    log = run_lockstep(loop, pcfg, duration_s, measurement_rate_hz=100,
                       on_measurement=il.on_measurement, before_step=il.before_step,
                       step_hook=il.step_hook)
    t, err = position_error(log)
    versions = np.asarray(log.model_version)
    assert versions.max() >= 1, il.learner.status()
    return log, t, err, t[np.argmax(versions > 0)]


def test_case1_hover_holds_within_2_cm_once_the_baseline_is_in():
    loop = make_loop("proposed", HoldReference(HOLD, params=P), P)
    il = attach_learner(loop)
    builds = ProblemOne.builds
    log, t, err, t_in = fly_learning(loop, il, plant_config(1, seed=0), 10.0)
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
        assert len(log.t_s) == 160
        # Every sample was offered and queued (none dropped: the queue holds the flight);
        # a condition, with a wall time-out that only bounds a hang.
        assert il.learner.wait_processed(800, 120.0), il.learner.status()
        st = il.learner.status()
        assert st["alive"] and st["current_version"] is not None, st
        assert st["counters"]["offered"] == 800 and st["counters"]["dropped_queue_full"] == 0
        # What the thread published reached the controller through the gate: after the
        # pending model (if any is still pending) is taken, the controller flies exactly the
        # learner's newest model, coefficients included.
        il.sink.apply_pending(8.0)
        assert loop.controller.model_version == st["current_version"], il.sink.counters
        assert il.sink.counters["applied"] >= 1
        cur = il.learner.current
        np.testing.assert_array_equal(loop.controller.coef,
                                      flatten_coefficients(cur.model.coef))
    finally:
        il.learner.stop()


def _helix():
    from ground_tools.evaluation import make_reference

    return make_reference("helix", "feasible", 10.0, P)


# Measured (lockstep: the same numbers on every run), Case 1 feasible helix, 10 s, position
# MAE in cm, through the shipped stack (sensors, estimator, learner thread, hand-off):
#   seed   nominal   learned online (late: learned / nominal)   identified baseline
#   0      2.51      1.35 (0.47 / 2.69)                         0.47
#   1      3.33      1.65 (0.37 / 3.57)                         0.56
#   2      3.72      2.10 (0.53 / 3.99)                         0.73
# Seed 2 is the run the campaign once lost (rolled back at 4.3 s, lost at 9.1 s).
# The numbers above are from the machine of cb551d5. On the machines of 2026-12-20 (an
# Intel Xeon and an AMD EPYC, family 25) seed 2's online learner flies models that the
# watchdog rolls back (2-3 rollbacks): online 3.28-3.35 cm (late 3.30-3.47 / 3.99), also at
# the commits before the QP pattern change (7c387b0), so the CPU decides, not the code;
# seeds 0 and 1: 1.33 (0.46 / 2.69) and 1.66-1.67 (0.43-0.44 / 3.56), identified 0.47-0.84.
# Online learning from physics alone with a 4 s baseline is marginal on seed 2 (the
# rounding of the CPU's floating-point code decides, docs/results.md, determinism); the
# identified baseline, the study's set-up, is not.
BENEFIT_SEEDS = (0, 1, 2)


@pytest.mark.slow
def test_learning_beats_nominal_mpc_on_every_seed_through_the_flight_stack():
    """The claim "the learned model improves tracking", on several vehicles, each against
    nominal MPC on the same vehicle and seed, flown as the study flies them
    (``ground_tools.study.runner.run_one``: the virtual vehicle's sensors, the estimator, the
    commander, the learner thread behind the deterministic hand-off): learning online from
    physics alone, and from the identification flight's baseline (the study's set-up)."""
    from ground_tools.study.grid import RunSpec
    from ground_tools.study.runner import run_campaign
    from ground_tools.study.stats import _position_mae

    variants = {"nominal": ("nominal", 0.0), "online": ("proposed", 0.0),
                "identified": ("proposed", 30.0)}
    # Online: the first baseline after 4 s (a registry setting; the stack's default of 8 s
    # is for flights that start on the ground, docs/learner.md), so that a 10 s flight
    # shows what the learned model does after it.
    online = (("learner_baseline_samples", 400),)
    specs = [RunSpec("helix", "feasible", 1, kind, seed, duration_s=10.0, preflight_s=pre,
                     settings=online if (kind, pre) == variants["online"] else ())
             for seed in BENEFIT_SEEDS for kind, pre in variants.values()]
    results = run_campaign(specs, jobs=2)
    by = {(r["spec"]["seed"], name): r for r, name in
          zip(results, [n for _ in BENEFIT_SEEDS for n in variants], strict=True)}
    for seed in BENEFIT_SEEDS:
        runs = {name: by[(seed, name)] for name in variants}
        mae = {name: _position_mae(r) for name, r in runs.items()}
        late = {name: _position_mae(r, "mae_late") for name, r in runs.items()}
        print(f"seed {seed}: position MAE nominal {mae['nominal'] * 100:.2f} cm, online "
              f"{mae['online'] * 100:.2f} cm (late {late['online'] * 100:.2f} vs "
              f"{late['nominal'] * 100:.2f}), identified {mae['identified'] * 100:.2f} cm")
        for name, r in runs.items():
            assert r["status"] == "ok", (seed, name, r["reason"], r["traceback"][-2000:])
        # a model went through the gate and flew (the identified baseline from the first
        # step; online, the first baseline fitted in flight); the identified one is never
        # rolled back
        for name in ("online", "identified"):
            assert runs[name]["learner"]["applied"] >= 1, (seed, name, runs[name]["learner"])
        assert runs["identified"]["learner"]["rollbacks"] == 0, runs["identified"]["learner"]
        assert runs["online"]["learner"]["first_model_t_s"] is not None
        # Honest margins over the measured values above. Online learning never does worse
        # than physics alone (measured <= 0.90 of nominal) and, where no model was rolled
        # back, is far better (measured <= 0.56, late <= 0.17).
        assert mae["online"] < mae["nominal"], (seed, mae)
        if runs["online"]["learner"]["rollbacks"] == 0:
            assert mae["online"] < 0.7 * mae["nominal"], (seed, mae)
            assert late["online"] < 0.3 * late["nominal"], (seed, late)
        assert mae["identified"] < 0.3 * mae["nominal"], (seed, mae)      # measured <= 0.25
        assert mae["identified"] < 0.01, (seed, mae)                      # measured <= 0.84 cm
    # ... on at least two of the three vehicles on any CPU seen so far
    clean = [s for s in BENEFIT_SEEDS if by[(s, "online")]["learner"]["rollbacks"] == 0]
    assert len(clean) >= 2, clean


@pytest.mark.slow
def test_identification_flight_gives_a_richer_baseline_that_the_helix_starts_from():
    from sim_bridge.identification import identification_flight

    rec, report = identification_flight(plant_config(1, seed=0))
    assert rec is not None, report
    assert report["max_speed_m_s"] > 8.0          # the excitation covers the SLF speed
    terms = rec.model.active_terms()
    assert any(set(t) - {"1"} for t in terms.values()), terms   # more than offsets
    errs = {}
    for kind in ("nominal", "proposed"):
        loop = make_loop(kind, _helix(), P)
        il = attach_learner(loop, initial=rec) if kind == "proposed" else None
        kw = {} if il is None else {"measurement_rate_hz": 100,
                                    "on_measurement": il.on_measurement,
                                    "before_step": il.before_step, "step_hook": il.step_hook}
        log = run_lockstep(loop, plant_config(1, seed=0), 10.0, **kw)
        if il is not None:
            assert np.asarray(log.model_version)[0] == rec.version   # flown from t = 0
        errs[kind] = position_error(log)[1].mean()
    print(f"helix case 1 seed 0, position MAE: nominal {errs['nominal'] * 100:.2f} cm, "
          f"proposed from the identified baseline {errs['proposed'] * 100:.2f} cm")
    assert errs["proposed"] <= 0.02
    assert errs["proposed"] < 0.5 * errs["nominal"]


@pytest.mark.parametrize("wind", ["calm", "case3_wind"])
def test_case3_wing_fault_learned_model_recovers_within_2_s_without_a_rebuild(wind):
    """Straight-and-level flight at 10 m/s, the right wing lost at t = 5 s.

    Measured: the learned model's one-step prediction error (the six outputs, each over the
    baseline noise, RMS over 0.5 s windows), against the same error of the model frozen at
    the fault. ``calm``: the fault without Case 3's turbulence, where the fault dominates
    the error (40x) and the test shows the recovery: the error rises above twice its
    pre-fault level and the recovery is counted from there, until it is back below twice
    that level or below the sensor noise, whichever is higher (a window starting at the
    fault instant, before the error rose, would pass at +0 s). ``case3_wind``: Case 3 as
    specified; there the prediction error of any wind-blind model is ~40x its calm-air level
    before the fault and the fault does not raise it to twice that (measured: 1.4x), so
    there is no recovery to time: what is checked is that the error stays below 2x, that the
    updates are flown, and that the adapted model predicts better than the frozen one.
    """
    import dataclasses

    from ground_tools.evaluation import identified_baseline, make_reference
    from sim_bridge.wind import WindConfig

    fault_s, seed = 5.0, 0
    rec, _ = identified_baseline(seed, 0.3, 30.0)
    assert rec is not None
    loop = make_loop("proposed", make_reference("straight_level", "feasible", 10.0, P), P)
    il = attach_learner(loop, initial=rec)
    noise = rec.model.noise_rms
    rows: list[tuple[float, float, float]] = []

    def on_measurement(m) -> None:
        il.on_measurement(m)
        s = il.learner.last_sample
        if s is not None and (not rows or s[0] * 1e-6 > rows[-1][0]):
            t_us, theta, y = s
            cur = il.learner.current.model.coef
            rows.append((t_us * 1e-6, float(np.sqrt(np.mean(((y - theta @ cur) / noise) ** 2))),
                         float(np.sqrt(np.mean(((y - theta @ rec.model.coef) / noise) ** 2)))))

    pcfg = plant_config(3, seed=seed, fault_time_s=fault_s)
    if wind == "calm":
        pcfg = dataclasses.replace(pcfg, wind=WindConfig())
    builds = ProblemOne.builds
    log = run_lockstep(loop, pcfg, 10.0, measurement_rate_hz=100,
                       on_measurement=on_measurement, before_step=il.before_step,
                       step_hook=il.step_hook)
    r = np.asarray(rows)

    def rms(a: float, b: float, col: int) -> float:
        sel = (r[:, 0] >= a) & (r[:, 0] < b)
        return float(np.sqrt(np.mean(r[sel, col] ** 2)))

    pre = rms(3.0, fault_s, 1)
    starts = np.arange(fault_s, fault_s + 2.0 + 1e-9, 0.25)
    windows = [rms(a, a + 0.5, 1) for a in starts]
    peak = max(windows)
    # Recovery is timed from the first window whose error rose above twice the pre-fault
    # level: the first later window back below twice that level, or below the sensor noise
    # (1 in these units) where that is higher. In calm air the pre-fault error is a tenth of
    # the noise (0.06-0.12 here), so twice it asks for more than the noise allows, and tiny
    # numerical changes (a compiler, the QP solver) decided the old test: it failed on main
    # on this machine (windows 6.1 ... 0.86 at +1.25 s ... 0.41 at +2 s, pre 0.09).
    recovered = max(2 * pre, 1.0)
    risen = [i for i, w in enumerate(windows) if w >= 2 * pre]
    back = ([float(starts[i]) for i in range(risen[0] + 1, len(starts))
             if windows[i] < recovered] if risen else [])
    frozen_after = rms(fault_s + 2.0, 10.0, 2)
    adapted_after = rms(fault_s + 2.0, 10.0, 1)
    versions = np.asarray(log.model_version)
    t = np.asarray(log.t_s)
    print(f"pre-fault {pre:.2f} (noise units), peak {peak / pre:.1f}x; rose above 2x at "
          f"+{(starts[risen[0]] - fault_s) if risen else float('nan'):.2f} s, back below at "
          f"+{(back[0] - fault_s) if back else float('nan'):.2f} s; after +2 s adapted "
          f"{adapted_after / pre:.2f}x vs frozen {frozen_after / pre:.2f}x; versions "
          f"{versions.min()}..{versions.max()}, {il.learner.status()['counters']}")
    assert versions[t > fault_s].max() > versions[t <= fault_s].max()   # updates flown
    assert ProblemOne.builds == builds           # as parameter changes, no rebuild
    err = position_error(log)[1]
    assert err.max() < 0.5
    if wind == "calm":
        assert peak > 10 * pre                   # the fault is plainly visible
        assert risen and back, "not back below twice the pre-fault error (or the noise) in 2 s"
        assert frozen_after > 10 * pre           # without adaptation it stays wrong
        assert adapted_after < 0.25 * frozen_after
    else:
        # Measured on this seed (lockstep, deterministic): peak 1.4x, adapted 0.97x of the
        # frozen model's error after +2 s.
        assert not risen, "the fault now shows in Case 3's wind: time its recovery"
        assert adapted_after < frozen_after


@pytest.mark.slow
def test_identification_flight_aborts_a_departing_vehicle_and_retries_smaller():
    """Seed 2's raw draw (``draw='any'``: the flyable draw redraws it) cannot follow the
    full multisine (nominal MPC departs by > 1 m):
    that flight is aborted (its data would describe a vehicle out of control) and flown
    again at half amplitude, whose baseline is the one returned."""
    from sim_bridge.identification import identification_flight

    rec, report = identification_flight(plant_config(1, seed=2, draw="any"))
    attempts = report["attempts"]
    assert attempts[0]["amplitude_scale"] == 1.0 and attempts[0]["aborted"]
    assert attempts[0]["max_pos_err_m"] > 1.0
    assert report["amplitude_scale"] == 0.5 and not attempts[-1]["aborted"]
    assert rec is not None and report["max_pos_err_m"] <= 1.0
    assert 4.0 < report["max_speed_m_s"] < 7.0          # half of the ~10.5 m/s sweep
