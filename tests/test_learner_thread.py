"""LearnerThread: end-to-end baseline + recovery in the thread, non-blocking offer, errors."""

import threading

import casadi as ca
import numpy as np
import pytest
from helpers import wait_until

from dfav_fc.core.discrepancy import Measurement
from dfav_fc.core.library import N_OUT, default_library
from dfav_fc.core.model import aero, state_derivative
from dfav_fc.core.params import VehicleParams
from dfav_fc.core.registry import ModelRegistry
from dfav_fc.learner import LearnerConfig, LearnerThread

P = VehicleParams()
LIB = default_library(P)
N_SAMPLES, N_CHANGE = 2600, 1800


def _truth_function() -> ca.Function:
    """Specific force and angular acceleration of nominal physics + a planted discrepancy."""
    x, u = ca.SX.sym("x", 12), ca.SX.sym("u", 4)
    c = ca.SX.sym("c", LIB.n_features, N_OUT)
    pv = ca.DM(P.to_vector())
    d = c.T @ LIB.casadi(x, u)
    sf = aero(x, u, ca.SX.zeros(3), pv).force_frd / P.mass_kg + d[0:3]
    wd = state_derivative(x, u, ca.SX.zeros(3), pv)[9:12] + d[3:6]
    return ca.Function("truth", [x, u, c], [sf, wd])


def _coef(terms: dict[int, dict[str, float]]) -> np.ndarray:
    c = np.zeros((LIB.n_features, N_OUT))
    for i, d in terms.items():
        for name, v in d.items():
            c[LIB.names.index(name), i] = v
    return c


C_BEFORE = _coef({0: {"V_af*vb_x": -0.06}, 2: {"T": -0.1, "1": 0.3},
                  3: {"V_af^2*u11": 0.25, "p": -0.5}, 4: {"V_af^2*u12": 0.25}, 5: {"T": 0.2}})
C_AFTER = C_BEFORE.copy()
C_AFTER[LIB.names.index("V_af^2*u11"), 3] = -0.35     # vane damage at sample N_CHANGE


def _sines(rng, fmax=1.0, k=5):
    f, ph, a = rng.uniform(0.05, fmax, k), rng.uniform(0, 2 * np.pi, k), rng.normal(size=k)
    a /= np.sqrt(np.sum(a**2) / 2)
    return lambda t: float(np.sum(a * np.sin(2 * np.pi * f * t + ph)))


def measurement_stream(n: int, seed: int = 0, dt_s: float = 0.01,
                       planted: tuple[np.ndarray, np.ndarray] | None = None
                       ) -> list[Measurement]:
    """Smooth flight; body rates integrated (RK4) from physics + planted discrepancy under a
    rate-damping vane law; accelerometer, gyro and state with sensor noise. ``planted``:
    the discrepancy's coefficients before and after sample N_CHANGE (default C_BEFORE,
    C_AFTER)."""
    c_before, c_after = planted if planted is not None else (C_BEFORE, C_AFTER)
    truth = _truth_function()
    rng = np.random.default_rng(seed)
    vel = [_sines(rng) for _ in range(3)]
    att = [_sines(rng) for _ in range(2)]
    thrust = _sines(rng)
    excite = [_sines(rng, fmax=2.0) for _ in range(3)]

    def xu(t, w, vanes):
        x = np.zeros(12)
        x[3:6] = [a * v(t) for a, v in zip((4.0, 3.0, 1.5), vel, strict=True)]
        x[6:8] = [0.15 * a(t) for a in att]
        x[9:12] = w
        return x, np.array([15.68 + 6.0 * thrust(t), *vanes])

    w = np.zeros(3)
    out = []
    for k in range(n):
        t = k * dt_s
        c = c_before if k < N_CHANGE else c_after
        vanes = -0.02 * w + np.array([0.02 * e(t) for e in excite])
        x, u = xu(t, w, vanes)
        sf = np.asarray(truth(x, u, c)[0]).ravel()
        noise_x = np.concatenate([np.zeros(3), rng.normal(0, 0.03, 3), rng.normal(0, 0.003, 3),
                                  rng.normal(0, 0.01, 3)])
        out.append(Measurement(round(t * 1e6), x + noise_x, u, sf + rng.normal(0, 0.05, 3),
                               w + rng.normal(0, 0.01, 3)))

        def f(tt, ww, c=c, vanes=vanes):
            xx, uu = xu(tt, ww, vanes)
            return np.asarray(truth(xx, uu, c)[1]).ravel()

        k1 = f(t, w)
        k2 = f(t + dt_s / 2, w + dt_s / 2 * k1)
        k3 = f(t + dt_s / 2, w + dt_s / 2 * k2)
        k4 = f(t + dt_s, w + dt_s * k3)
        w = w + dt_s / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return out


@pytest.fixture(scope="module")
def stream() -> list[Measurement]:
    return measurement_stream(N_SAMPLES)


# Open-loop, well-excited test data: learn every term, scale by the data.
OPEN_LOOP = {"excluded_terms": (), "envelope_scaling": False}


def test_thread_fits_detects_recovers_and_publishes(stream, tmp_path):
    records = []
    reg = ModelRegistry(tmp_path)
    # The planted change is in a vane term, which the closed-loop defaults exclude.
    cfg = LearnerConfig(queue_size=N_SAMPLES, baseline_samples=1500, recovery_samples=250,
                        **OPEN_LOOP)
    learner = LearnerThread(P, cfg, registry=reg, on_update=[records.append]).start()
    try:
        for m in stream:
            assert learner.offer(m)
        assert wait_until(lambda: learner.status()["counters"]["processed"] == N_SAMPLES,
                          30.0)
    finally:
        learner.stop()
    st = learner.status()
    assert not st["alive"] and st["stopped_reason"] == "stopped"
    assert st["counters"]["errors"] == 0 and st["counters"]["dropped_queue_full"] == 0
    assert len(records) >= 2
    base, rec = records[0], records[1]
    assert base.metrics["kind"] == "baseline" and base.parent_version is None
    j = LIB.names.index("V_af^2*u11")
    assert base.model.coef[j, 3] == pytest.approx(0.25, rel=0.1)
    # The change is detected and recovered from post-change data.
    assert rec.metrics["kind"] == "recovery" and rec.parent_version == base.version
    assert rec.metrics["onset_t_us"] >= N_CHANGE * 10_000
    assert "p_dot_rad_s2" in rec.metrics["outputs"]
    assert rec.model.coef[j, 3] == pytest.approx(-0.35, rel=0.1)
    assert st["current_version"] == records[-1].version
    # Everything published was persisted; a restart resumes the last good model.
    assert reg.load_latest().version == records[-1].version
    resumed = LearnerThread(P, cfg, registry=ModelRegistry(tmp_path))
    assert resumed.status()["current_version"] == records[-1].version
    np.testing.assert_array_equal(resumed.current.model.coef, records[-1].model.coef)


ATTITUDE = ("sin(phi)", "cos(phi)", "sin(theta)", "cos(theta)")


def _baseline(stream_: list[Measurement], **cfg) -> np.ndarray:
    learner = LearnerThread(P, LearnerConfig(queue_size=len(stream_), baseline_samples=1500,
                                             envelope_scaling=False, **cfg))
    for m in stream_[:1600]:
        learner.process(m)
    assert learner.current is not None
    return learner.current.model.coef


def test_the_default_library_has_no_attitude_terms():
    """Gravity acts at the centre of mass and the accelerometer does not sense it, so no
    residual of Eq. 12 depends on attitude; in closed loop a fit would put the vanes'
    effectiveness error there (docs/learner.md, "Attitude terms"). Planted here as a pitch
    "spring", it is learned with the terms allowed and never by default."""
    c = _coef({0: {"V_af*vb_x": -0.06}, 4: {"sin(theta)": -8.0, "1": 0.4}})
    data = measurement_stream(1600, seed=3, planted=(c, c))
    rows = [LIB.names.index(n) for n in ATTITUDE]
    allowed = _baseline(data, excluded_terms=("u11", "u12", "u13"))
    assert allowed[LIB.names.index("sin(theta)"), 4] == pytest.approx(-8.0, rel=0.15)
    default = _baseline(data)
    assert set(ATTITUDE) <= set(LearnerConfig().excluded_terms)
    assert not np.any(default[rows, :]), default[rows, :]
    assert default[LIB.names.index("1"), 4] != 0.0      # it still learns what it may


def test_offer_never_blocks_when_the_queue_is_full(stream):
    learner = LearnerThread(P, LearnerConfig(queue_size=5))   # not started: nobody consumes
    results = []
    t = threading.Thread(target=lambda: results.extend(learner.offer(m) for m in stream[:20]))
    t.start()
    t.join(timeout=10.0)
    assert not t.is_alive(), "offer() blocked"
    assert results == [True] * 5 + [False] * 15
    c = learner.status()["counters"]
    assert c["offered"] == 20 and c["dropped_queue_full"] == 15
    assert learner.status()["queue_depth"] == 5


def test_exceptions_are_caught_reported_and_the_thread_survives(stream):
    def bad_callback(rec):
        raise RuntimeError("subscriber failed")

    # About error handling: a 200-sample baseline must be published, so the extrapolation
    # guard (tested in test_registry.py) is opened wide here.
    learner = LearnerThread(P, LearnerConfig(baseline_samples=200, queue_size=1000,
                                             probe_limit=(1e9,) * 6, **OPEN_LOOP),
                            on_update=[bad_callback]).start()
    try:
        bad = Measurement(0, np.zeros(5), np.zeros(4), np.zeros(3), np.zeros(3))
        assert learner.offer(bad)
        assert wait_until(lambda: learner.status()["counters"]["errors"] == 1, 30.0)
        st = learner.status()
        assert st["alive"] and "ValueError" in st["last_error"]
        for m in stream[:260]:
            learner.offer(m)
        assert wait_until(lambda: learner.status()["counters"]["processed"] == 261,
                          30.0)
        st = learner.status()
        assert st["alive"] and st["current_version"] == 1      # baseline published anyway
        assert st["counters"]["callback_errors"] == 1 and "subscriber" in st["last_error"]
    finally:
        learner.stop()
    assert not learner.status()["alive"]


def test_thread_stops_cleanly_after_repeated_errors():
    queue_size = 8
    learner = LearnerThread(P, LearnerConfig(max_consecutive_errors=3,
                                             queue_size=queue_size)).start()
    bad = Measurement(0, np.zeros(5), np.zeros(4), np.zeros(3), np.zeros(3))
    for _ in range(5):
        learner.offer(bad)
    assert wait_until(lambda: not learner.status()["alive"], 30.0)
    st = learner.status()
    assert st["counters"]["errors"] == 3 and "3 consecutive errors" in st["stopped_reason"]
    # Still non-blocking with the thread gone: nobody consumes, the queue fills up, and
    # offer() refuses (and counts) instead of waiting. The join only bounds a hang.
    dropped0 = st["counters"]["dropped_queue_full"]
    results: list[bool] = []
    t = threading.Thread(target=lambda: results.extend(learner.offer(bad)
                                                       for _ in range(queue_size + 4)))
    t.start()
    t.join(timeout=30.0)
    assert not t.is_alive(), "offer() blocked on the full queue of a stopped learner"
    n_ok = results.count(True)
    assert 1 <= n_ok <= queue_size and results == [True] * n_ok + [False] * (len(results) - n_ok)
    c = learner.status()
    assert c["queue_depth"] == queue_size
    assert c["counters"]["dropped_queue_full"] - dropped0 == len(results) - n_ok
    learner.stop()                                       # idempotent join


def test_rejected_baseline_is_retried_with_backoff(stream):
    """A baseline the gate refuses is retried after a quarter more data, the wait doubling
    with every refusal in a row: a vehicle with nothing to learn costs a few fits, not one
    every quarter window (each holds a lockstep flight)."""
    learner = LearnerThread(P, LearnerConfig(baseline_samples=200, max_abs_coef=1e-9))
    fits_at = []
    for m in stream[:1000]:
        before = learner.status()["counters"]["baseline_fits"]
        learner.process(m)                    # synchronous: the thread's body
        if learner.status()["counters"]["baseline_fits"] > before:
            fits_at.append(learner._buffer.total_accepted)
    st = learner.status()
    assert st["current_version"] is None and "bound" in st["last_gate_reason"]
    # Fits at 200 samples, then 50, 100, 200, 400 more (a fixed quarter: 16 fits).
    assert fits_at == [200, 250, 350, 550, 950], fits_at
    assert st["counters"]["gate_rejections"] == 5


def test_worker_process_publishes_exactly_what_the_thread_publishes(stream, tmp_path):
    """The daemon's default learner runs in a worker process (dfav_fc.learner_worker): the
    same samples give the same models, bit for bit, persisted the same way; every model
    arrives before the progress mark of the sample that produced it."""
    from dfav_fc.learner_worker import LearnerWorker

    cfg = LearnerConfig(queue_size=N_SAMPLES, baseline_samples=1500, recovery_samples=250,
                        **OPEN_LOOP)
    thread_records = []
    thread = LearnerThread(P, cfg, registry=ModelRegistry(tmp_path / "thread"),
                           on_update=[thread_records.append])
    for m in stream:
        thread.process(m)
    worker_records, seen_at = [], []
    worker = LearnerWorker(P, cfg, str(tmp_path / "worker"), library_names=tuple(LIB.names))
    worker.add_callback(worker_records.append)
    worker.add_callback(lambda rec: seen_at.append(worker.progress()[0]))
    worker.start()
    try:
        for m in stream:
            assert worker.offer(m, block_s=5.0)
        assert worker.samples_queued == N_SAMPLES
        assert worker.wait_processed(N_SAMPLES, 60.0)
        st = worker.status()
    finally:
        worker.stop()
    assert len(thread_records) >= 2 and len(worker_records) == len(thread_records)
    for a, b in zip(thread_records, worker_records, strict=True):
        assert (a.version, a.parent_version, a.created_t_us) == \
            (b.version, b.parent_version, b.created_t_us)
        assert a.metrics["kind"] == b.metrics["kind"]
        np.testing.assert_array_equal(a.model.coef, b.model.coef)
    # a model is handed over while its sample is in hand: before that sample's progress
    assert all(n < N_SAMPLES for n in seen_at)
    assert worker.progress() == (N_SAMPLES, stream[-1].t_us, worker_records[-1].version)
    assert st["alive"] and st["worker"] == "process" and st["queue_depth"] == 0
    assert st["current_version"] == worker_records[-1].version
    assert st["counters"]["errors"] == 0 and st["counters"]["dropped_queue_full"] == 0
    assert ModelRegistry(tmp_path / "worker").load_latest().version == \
        worker_records[-1].version
    assert not worker.alive


def test_a_killed_worker_is_reported_and_nothing_waits_for_it(stream):
    import os
    import signal

    from dfav_fc.learner_worker import LearnerWorker

    worker = LearnerWorker(P, LearnerConfig(queue_size=64)).start()
    try:
        assert worker.offer(stream[0], block_s=1.0)
        assert worker.wait_processed(1, 30.0)
        os.kill(worker.status()["worker_pid"], signal.SIGKILL)
        assert wait_until(lambda: not worker.alive, 10.0)
        assert not worker.offer(stream[1])                  # dropped, never blocks
        # nobody will process it: False at once (a wait for the timeout would hang here)
        assert not worker.wait_processed(2, 3600.0)
        st = worker.status()
        assert not st["alive"] and st["stopped_reason"] == "worker process exited (-9)"
        assert st["counters"]["dropped_queue_full"] == 1
    finally:
        worker.stop()


def test_a_stalled_worker_never_blocks_the_control_thread(stream):
    """Realtime: the worker process is stopped (SIGSTOP, as a starved machine would), so
    its pipe fills. Offering never blocks; the samples the pipe cannot take are dropped and
    counted, and not waited for; once it runs again it processes what it was given."""
    import os
    import signal

    from dfav_fc.learner_worker import LearnerWorker

    worker = LearnerWorker(P, LearnerConfig(queue_size=64)).start()
    pid = worker.status()["worker_pid"]
    try:
        os.kill(pid, signal.SIGSTOP)
        n = 2000
        for m in stream[:n]:
            assert worker.offer(m)          # taken into the batch at once
        worker.flush()
        st = worker.status()
        dropped = st["counters"]["dropped_queue_full"]
        assert 0 < dropped < n              # the pipe took some, dropped the rest
        assert worker.samples_queued == n - dropped
        os.kill(pid, signal.SIGCONT)
        assert worker.wait_processed(worker.samples_queued, 120.0)
        assert worker.status()["queue_depth"] == 0
        assert worker.progress()[1] is not None
    finally:
        os.kill(pid, signal.SIGCONT)
        worker.stop()


def test_a_lockstep_wait_keeps_calling_its_hook_until_the_learner_is_done(stream):
    """The daemon's ground link lives on the thread that steps the loop: a lockstep step
    that waits for the learner (seconds, a baseline fit) calls ``while_waiting`` (the
    daemon: send the ground its due telemetry) between slices of the wait. Here the learner
    is held (SIGSTOP) until the hook has run five times, two of them raising: the wait
    goes on through errors, ends when the learner is done, and is not a timeout."""
    import os
    import signal

    from dfav_fc.core.model_gate import ModelGate
    from dfav_fc.core.setpoints import HoldReference
    from dfav_fc.handoff import HandoffConfig, ModelHandoff
    from dfav_fc.learner_worker import LearnerWorker
    from sim_bridge.lockstep import make_loop

    ctrl = make_loop("learned-dob", HoldReference((0.0, 0.0, -5.0)), P).controller
    calls: list[int] = []
    worker = LearnerWorker(P, LearnerConfig(queue_size=64))
    handoff = ModelHandoff(ModelGate(ctrl, LIB.names), HandoffConfig(lockstep=True),
                           while_waiting=lambda: hook())
    handoff.attach_learner(worker)
    worker.start()
    pid = worker.status()["worker_pid"]

    def hook() -> None:
        calls.append(worker.progress()[0])
        if len(calls) <= 2:
            raise RuntimeError("telemetry failed")
        if len(calls) == 5:
            os.kill(pid, signal.SIGCONT)

    try:
        assert handoff.on_sample(stream[0]) and worker.wait_processed(1, 30.0)
        os.kill(pid, signal.SIGSTOP)                  # a fit that takes as long as we like
        for m in stream[1:20]:
            assert handoff.on_sample(m)
        handoff.before_step(stream[19].t_us * 1e-6 + 0.2)
        # held, the learner did nothing; let go (call 5), it may need a slice or more
        assert len(calls) >= 5 and calls[:5] == [1] * 5, calls
        assert worker.progress()[0] == 20             # and the step waited until it had
        c = handoff.counters
        assert (c["waits"], c["wait_timeouts"]) == (1, 0)
        assert c["wait_services"] == len(calls) and c["wait_service_errors"] == 2
    finally:
        os.kill(pid, signal.SIGCONT)
        worker.stop()


def test_a_hung_learner_ends_the_sliced_wait_at_its_bound(stream):
    """A learner that never answers: the wait ends at ``max_wait_s`` (counted as a
    timeout), and the hook ran throughout it."""
    import os
    import signal

    from dfav_fc.core.model_gate import ModelGate
    from dfav_fc.core.setpoints import HoldReference
    from dfav_fc.handoff import WAIT_SLICE_S, HandoffConfig, ModelHandoff
    from dfav_fc.learner_worker import LearnerWorker
    from sim_bridge.lockstep import make_loop

    ctrl = make_loop("learned-dob", HoldReference((0.0, 0.0, -5.0)), P).controller
    calls: list[float] = []
    worker = LearnerWorker(P, LearnerConfig(queue_size=64))
    handoff = ModelHandoff(ModelGate(ctrl, LIB.names),
                           HandoffConfig(lockstep=True, max_wait_s=0.5),
                           while_waiting=lambda: calls.append(1.0))
    handoff.attach_learner(worker)
    worker.start()
    pid = worker.status()["worker_pid"]
    try:
        assert handoff.on_sample(stream[0]) and worker.wait_processed(1, 30.0)
        os.kill(pid, signal.SIGSTOP)
        assert handoff.on_sample(stream[1])
        handoff.before_step(stream[1].t_us * 1e-6 + 0.2)
        assert handoff.counters["wait_timeouts"] == 1
        # every slice but the last ends in a call; a slow slice makes fewer, never more
        assert 1 <= len(calls) <= round(0.5 / WAIT_SLICE_S)
        assert handoff.counters["wait_services"] == len(calls)
        assert handoff.status()["wait_s_max"] >= 0.5
    finally:
        os.kill(pid, signal.SIGCONT)
        worker.stop()


def test_progress_names_the_versions_this_run_fitted_never_a_resumed_one(stream, tmp_path):
    """An external learner's ``progress`` names the newest version it published, and a
    lockstep daemon waits until that version has arrived. A model resumed from the registry
    is published at start, perhaps before the daemon listens: named, it could never arrive,
    and the daemon waited out its 60 s bound (a take-off in the suite once did). So a
    resumed run names none until it fits one; a fresh run names what it fitted. Real
    Zenoh sessions on loopback."""
    import time

    from helpers import free_port

    from dfav_fc.adapters.zenoh_bus import Bus, BusConfig
    from dfav_fc.telemetry import LearnerPublisher

    port = free_port()
    hub, spoke = Bus(BusConfig.hub(port), "t1"), Bus(BusConfig.spoke(port), "t1")
    got: list = []
    try:
        assert hub.wait_for_peers(1, 10.0) and spoke.wait_for_peers(1, 10.0)
        hub.subscribe("learner", got.append)
        cfg = LearnerConfig(queue_size=N_SAMPLES, baseline_samples=1500, recovery_samples=250,
                            **OPEN_LOOP)

        def progress_of(learner, samples) -> object:
            pub = LearnerPublisher(spoke, "t1", learner, serve_latest=False, role="external")
            learner.start()
            try:
                for m in samples:
                    assert learner.offer(m, block_s=5.0)
                assert learner.wait_processed(len(samples), 60.0)
            finally:
                learner.stop()
            deadline = time.monotonic() + 10.0
            while not got and time.monotonic() < deadline:   # until the route has spread
                pub.event("learner_up")
                time.sleep(0.05)
            assert got and pub.progress()
            while not any(e.kind == "progress" for e in got) and time.monotonic() < deadline:
                time.sleep(0.02)
            reports = [e for e in got if e.kind == "progress"]
            got.clear()
            assert len(reports) == 1, reports
            return reports[0]

        fresh = LearnerThread(P, cfg, registry=ModelRegistry(tmp_path))
        fitted = progress_of(fresh, stream)
        assert fresh.current is not None and fresh.current.version >= 2
        assert fitted.version == fresh.current.version
        resumed = LearnerThread(P, cfg, registry=ModelRegistry(tmp_path))
        assert resumed.current.version == fresh.current.version
        ev = progress_of(resumed, stream[:50])
        assert ev.version is None and ev.t_us == stream[49].t_us
    finally:
        spoke.close()
        hub.close()
