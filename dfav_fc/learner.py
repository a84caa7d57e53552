"""Adaptive-SINDy learner thread: the adapter between the control loop and the pure core.

The control loop calls ``offer(measurement)``, which never blocks: when the bounded queue is
full the sample is dropped and counted (the loop must never wait for the learner). The
thread processes samples strictly in arrival order:

1. measurement -> Eq. 12 discrepancy sample (``DiscrepancyEstimator``), library row,
   ring buffer (non-finite, gapped and stale samples dropped and counted);
2. no model yet: once ``baseline_samples`` are buffered, fit the baseline (grid search
   once), gate it on the newest ``holdout_fraction`` of the data, store, publish;
3. with a model: one-step residual and the model's own instability (largest real
   eigenvalue of the physics + learned Jacobian) -> ``DivergenceDetector``; on divergence
   collect ``recovery_samples`` post-onset samples, ``recover`` on the older part, gate on
   the newest part, store, publish. If the current model still explains the window, the
   alarm was a transient: it is cancelled and the detector re-armed. A rejected candidate
   is retried with a longer window (up to ``recovery_max_samples``), then given up; a new
   alarm after a rejection restarts the window at its own onset.

Published updates go to ``on_update`` callbacks as ``ModelRecord`` (version, parent, model).
Every exception is caught, counted and reported by ``status()``; after
``max_consecutive_errors`` in a row the thread stops cleanly instead of spinning. The
controller never depends on the learner being alive.
"""

from __future__ import annotations

import collections
import dataclasses
import math
import queue
import threading
import time
import traceback
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from dfav_fc.core.codegen import DenseBuffered
from dfav_fc.core.discrepancy import (
    AngularAccelConfig,
    BufferConfig,
    DiscrepancyBuffer,
    DiscrepancyEstimator,
    Measurement,
)
from dfav_fc.core.effectiveness import EffectivenessCheck
from dfav_fc.core.library import (
    Library,
    augmented_dynamics,
    default_library,
    flatten_coefficients,
    largest_real_eigenvalue_1_s,
)
from dfav_fc.core.params import VehicleParams
from dfav_fc.core.registry import ModelRecord, ModelRegistry, compose_per_output, gate
from dfav_fc.core.sindy import (
    DEFAULT_LAMBDAS,
    DivergenceConfig,
    DivergenceDetector,
    FitConfig,
    RecoveryConfig,
    SparseModel,
    fit_baseline,
    modify,
    offset_update,
    recover,
)

UpdateCallback = Callable[[ModelRecord], None]
InstabilityFn = Callable[[np.ndarray, np.ndarray, SparseModel], float]


@dataclass(frozen=True)
class LearnerConfig:
    queue_size: int = 1024
    buffer: BufferConfig = field(default_factory=BufferConfig)
    gyro: AngularAccelConfig = field(default_factory=AngularAccelConfig)
    baseline_samples: int = 2000
    lambdas_grid: tuple[float, ...] = DEFAULT_LAMBDAS
    n_folds: int = 5
    fit: FitConfig = field(default_factory=FitConfig)
    holdout_fraction: float = 0.2
    divergence: DivergenceConfig = field(default_factory=DivergenceConfig)
    recovery: RecoveryConfig = field(default_factory=RecoveryConfig)
    recovery_samples: int = 250
    recovery_max_samples: int = 2000
    max_abs_coef: float = 1e4
    # Extrapolation guard of the gate: |predicted discrepancy| at perturbed recent states
    # (m/s^2 x3, rad/s^2 x3); bigger than any fault or uncertainty of the study, far below
    # what a blown-up fit predicts.
    probe_limit: tuple[float, ...] = (6.0, 6.0, 6.0, 30.0, 30.0, 30.0)
    probe_states: int = 12
    # Library terms the learner may not use (substring match on feature names).
    # Vane inputs: closed-loop data barely excite them, and a wrongly learned control
    # effectiveness (a sign flip) is the one model error feedback cannot survive.
    # Attitude (sin/cos of roll and pitch): no term of the residual depends on it. The
    # accelerometer does not sense gravity and gravity exerts no moment about the centre
    # of mass, so attitude enters the specific force and the moments only through the
    # body-frame velocities, which are library terms of their own. In closed loop the
    # feedback makes the vane deflection a function of attitude, and fits then put the
    # vane-effectiveness error on it: "springs" such as q_dot = -80 sin(theta), or
    # p_dot = 1180 (cos(theta) - cos(phi)), which fly the vehicle into a limit cycle
    # (docs/learner.md, "Attitude terms").
    excluded_terms: tuple[str, ...] = ("u11", "u12", "u13", "sin(phi)", "cos(phi)",
                                       "sin(theta)", "cos(theta)")
    envelope_scaling: bool = True     # floor column scales by their flight-envelope spread
    # Model order, simplest first: the baseline is fitted on each cumulative tier (the last
    # tier is the whole library) and, per output, a richer fit replaces a simpler one only
    # if it lowers the holdout error by more than ``tier_margin`` (compose_per_output).
    # Closed-loop data of a short flight identify little more than the constant offsets;
    # an identification flight earns the richer terms.
    term_tiers: tuple[tuple[str, ...], ...] = (
        ("1",),
        ("vb_x", "vb_y", "vb_z", "p", "q", "r", "T", "sin(phi)", "sin(theta)"),
        ("V_af^2", "V_af*vb_x", "V_af*vb_y", "|V_B|*vb_x", "|V_B|*vb_y", "|V_B|*vb_z",
         "p*omega_r", "q*omega_r", "r*omega_r"),
    )
    tier_margin: float = 0.1
    # At most one active term per this many training samples in a chosen output column.
    samples_per_term: int = 40
    poll_timeout_s: float = 0.05
    max_consecutive_errors: int = 1000

    def __post_init__(self) -> None:
        if self.queue_size < 1 or self.baseline_samples < 2 * (self.n_folds + 1):
            raise ValueError("queue_size >= 1 and baseline_samples >= 2 (n_folds + 1) needed")
        if not 0.0 < self.holdout_fraction < 1.0:
            raise ValueError("holdout_fraction must be in (0, 1)")
        if not 2 <= self.recovery_samples <= self.recovery_max_samples <= self.buffer.capacity:
            raise ValueError("need 2 <= recovery_samples <= recovery_max_samples <= capacity")
        if self.baseline_samples > self.buffer.capacity:
            raise ValueError("baseline_samples must fit in the buffer")
        if self.samples_per_term < 1:
            raise ValueError("samples_per_term must be >= 1")
        if not 0.0 <= self.tier_margin < 1.0:
            raise ValueError("tier_margin must be in [0, 1)")


# The learner as the flight stack runs it (daemon, demo, study): a first baseline after 8 s
# of flight at 100 Hz, recovery windows of 1.5 s (shorter windows chased the gusts: see
# docs/learner.md). 8 s, not 4 s: a 4 s baseline of a flight started from the ground is
# fitted on the climb alone, where the controller's feedback makes velocity and tilt
# collinear, and the fit split them into an anti-drag term (a_x = +2.7 vb_x - 4.6
# sin(theta)) that flew the helix start off by up to 1.4 m (docs/results.md, daemon
# flights). ``LearnerConfig()``'s own defaults are the paper's longer windows.
# The divergence detector tolerates an error 5x the model's own growth (not 3x): at 3x,
# gusts and the helix's first seconds started a recovery fit within 1.6 s of every first
# model, and a daemon flight (case 3, seed 2) flew five models in its first 7 s, 1.12x
# MPC-CFC's error; at 5x two, 0.93x. The 10 m/s wing fault is still recovered within 2 s
# (tests/test_learning_closed_loop.py); in the demo's windy helix the fault raises the
# error less than the gusts do, and the observer takes it (docs/learner.md, "Divergence
# tolerance").
DETECTIONS_KEPT = 32          # divergence times kept for status(): more than a poll can miss
STACK_LEARNER = LearnerConfig(baseline_samples=800, recovery_samples=150,
                              divergence=DivergenceConfig(log_tolerance=math.log(5.0)))


def default_instability(library: Library, params: VehicleParams) -> InstabilityFn:
    """max Re eig of d(f_nom + discrepancy)/dx at the sample: the model's own error growth."""
    dyn = augmented_dynamics(library)
    pvec = params.to_vector()
    cache: dict[int, np.ndarray] = {}
    # On numpy buffers (DenseBuffered): through CasADi's DM conversions this call was the
    # learner's largest cost per sample (it runs at every sample a model is checked).
    jac = DenseBuffered(dyn.jac)

    def fn(x: np.ndarray, u: np.ndarray, model: SparseModel) -> float:
        key = id(model)
        if key not in cache:
            cache.clear()
            cache[key] = flatten_coefficients(model.coef)
        return largest_real_eigenvalue_1_s(jac(x, u, pvec, cache[key]))

    return fn


def envelope_column_scale(library: Library, params: VehicleParams, n: int = 2000,
                          seed: int = 0) -> np.ndarray:
    """Spread (std; RMS for the constant) of every library column over the flight envelope.

    States and inputs are drawn uniformly around hover: velocity +-3 m/s, roll/pitch
    +-0.3 rad, rates +-1 rad/s, thrust 0.7..1.3 m g, vane inputs +-0.05.
    """
    rng = np.random.default_rng(seed)
    x = np.zeros((n, 12))
    x[:, 3:6] = rng.uniform(-3, 3, (n, 3))
    x[:, 6:8] = rng.uniform(-0.3, 0.3, (n, 2))
    x[:, 8] = rng.uniform(-np.pi, np.pi, n)
    x[:, 9:12] = rng.uniform(-1, 1, (n, 3))
    u = np.zeros((n, 4))
    mg = params.mass_kg * params.g_m_s2
    u[:, 0] = rng.uniform(0.7 * mg, 1.3 * mg, n)
    u[:, 1:4] = rng.uniform(-0.05, 0.05, (n, 3))
    th = library.evaluate(x, u)
    std = np.std(th, axis=0)
    rms = np.sqrt(np.mean(th**2, axis=0))
    return np.where(std > 1e-9 * rms, std, rms)


class SampleWatermark:
    """The hand-off's watermark of a learner: samples are numbered as they are queued, and
    ``_done`` counts those processed (callbacks included), so a caller can wait until every
    sample up to a vehicle time has had its effect (dfav_fc.handoff). Shared by the thread
    and the worker process (dfav_fc.learner_worker); ``alive`` says whether anything will
    still process them."""

    alive: bool

    def _init_watermark(self, version: int = 0) -> None:
        self._done = threading.Condition(threading.Lock())
        self._n_queued = 0
        self._n_done = 0
        self._progress: tuple[int, int | None, int] = (0, None, version)

    def _queued(self) -> None:
        with self._done:
            self._n_queued += 1

    def _unqueued(self, n: int) -> None:
        """``n`` queued samples never reached the learner (a worker's full pipe): nothing
        will process them, so they are not waited for."""
        with self._done:
            self._n_queued -= n

    def _processed(self, n: int, t_us: int | None, version: int) -> None:
        with self._done:
            self._n_done = n
            self._progress = (n, t_us, version)
            self._done.notify_all()

    @property
    def samples_queued(self) -> int:
        """How many samples were queued so far (the number of the newest one)."""
        return self._n_queued

    def wait_processed(self, n: int, timeout_s: float) -> bool:
        """Wait until the first ``n`` queued samples are processed (their updates published).

        False when ``timeout_s`` passed first, or the learner is not running (then nothing
        will process them: waiting longer cannot help).
        """
        deadline = time.monotonic() + timeout_s
        with self._done:
            while self._n_done < n:
                remaining = deadline - time.monotonic()
                if remaining <= 0 or not self.alive:
                    return False
                self._done.wait(min(0.05, remaining))
        return True

    def progress(self) -> tuple[int, int | None, int]:
        """(samples processed, vehicle time of the newest, current model version), taken
        together: every model up to that version was published before that sample was
        marked processed (an external learner reports this as its watermark)."""
        with self._done:
            return self._progress


class LearnerThread(SampleWatermark):
    """Background adaptive-SINDy learner; see the module docstring."""

    def __init__(self, params: VehicleParams, config: LearnerConfig | None = None,
                 registry: ModelRegistry | None = None,
                 on_update: Sequence[UpdateCallback] = (),
                 library: Library | None = None,
                 instability: InstabilityFn | None = None,
                 name: str = "dfav-learner") -> None:
        self.config = cfg = config or LearnerConfig()
        self.params = params
        self.library = library or default_library(params)
        self._library_row = self.library.row_function()   # this learner's own buffers
        self.registry = registry
        self._callbacks: list[UpdateCallback] = list(on_update)
        self._instability = instability or default_instability(self.library, params)
        self._effectiveness = EffectivenessCheck(self.library, params)
        self._queue: queue.Queue[Measurement] = queue.Queue(maxsize=cfg.queue_size)
        self._estimator = DiscrepancyEstimator(params, cfg.gyro)
        self._buffer = DiscrepancyBuffer(self.library.n_features, cfg.buffer)
        self._stop = threading.Event()
        self._lock = threading.Lock()   # guards the counters and status fields
        self._init_watermark()
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._counters = dict.fromkeys(
            ("offered", "dropped_queue_full", "processed", "errors", "callback_errors",
             "baseline_fits", "divergences", "false_alarms", "recoveries",
             "recoveries_accepted", "gate_rejections", "published"), 0)
        self._last_error: str | None = None
        self._last_gate: str | None = None
        # (detection, onset) times of the newest divergences: a poller that sees the counter
        # jump by two between its polls reports two events, each at its own time.
        self._detections: collections.deque[tuple[int, int | None]] = collections.deque(
            maxlen=DETECTIONS_KEPT)
        self._stopped_reason: str | None = None
        self._consecutive_errors = 0
        self.current: ModelRecord | None = None
        self.measurement_t_us: int | None = None
        # (t_us, library row, measured discrepancy) of the newest accepted sample: any
        # model's one-step prediction error is target - row @ coef (for monitoring; read
        # without the lock, one tuple assignment is atomic).
        self.last_sample: tuple[int, np.ndarray, np.ndarray] | None = None
        self._detector: DivergenceDetector | None = None
        self._recovery_start: int | None = None    # buffer.total_accepted at onset
        self._recovery_needed = cfg.recovery_samples
        self._recovery_rejected = False
        self._next_baseline_at = cfg.baseline_samples
        self._baseline_rejections = 0             # rejected baselines in a row (back-off)
        self._recent_xu: collections.deque[tuple[np.ndarray, np.ndarray]] = collections.deque(
            maxlen=max(1, cfg.buffer.capacity))
        self._allowed = np.array([not any(t in n for t in cfg.excluded_terms)
                                  for n in self.library.names], dtype=float)
        self._tier_masks = self._build_tier_masks()
        if cfg.envelope_scaling and cfg.fit.column_floor is None:
            floor = envelope_column_scale(self.library, params)
            self.config = cfg = dataclasses.replace(
                cfg, fit=dataclasses.replace(cfg.fit, column_floor=tuple(floor)))
        self._calibration: list[np.ndarray] | None = None   # see adopt()
        self._resume: str | None = None     # what became of the registry's newest model
        if registry is not None:
            self._resume_from(registry.load_latest())

    # ------------------------------------------------------------------ control-loop side

    def add_callback(self, fn: UpdateCallback) -> None:
        with self._lock:
            self._callbacks.append(fn)

    def offer(self, sample: Measurement, block_s: float = 0.0) -> bool:
        """Enqueue (waiting at most ``block_s``); False (and counted) when the queue is full.

        The control loop passes 0 (never wait). A lockstep hand-off may wait a bounded
        time, since a dropped sample would make the flight depend on the machine's load.
        """
        try:   # one producer (the control loop): queue order is numbering order
            if block_s > 0:
                self._queue.put(sample, timeout=block_s)
            else:
                self._queue.put_nowait(sample)
        except queue.Full:
            with self._lock:
                self._counters["offered"] += 1
                self._counters["dropped_queue_full"] += 1
            return False
        self._queued()
        with self._lock:
            self._counters["offered"] += 1
        return True

    def start(self) -> LearnerThread:
        self._thread.start()
        return self

    def stop(self, timeout_s: float | None = 5.0) -> None:
        """Ask the thread to finish the sample in hand and join it."""
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout_s)

    @property
    def alive(self) -> bool:
        """Whether the thread runs (cheap: no lock, no copies; for per-loop checks)."""
        return self._thread.is_alive()

    def status(self) -> dict[str, Any]:
        with self._lock:
            cur = self.current
            return {
                "alive": self._thread.is_alive(),
                "stopped_reason": self._stopped_reason,
                "last_error": self._last_error,
                "last_gate_reason": self._last_gate,
                "resume": self._resume,
                "counters": dict(self._counters),
                "buffer": self._buffer.counters,
                "queue_depth": self._queue.qsize(),
                "current_version": None if cur is None else cur.version,
                "diverged": bool(self._detector is not None and self._detector.diverged),
                "detections": [list(d) for d in self._detections],
            }

    # ------------------------------------------------------------------ learner side

    def _run(self) -> None:
        cfg = self.config
        while not self._stop.is_set():
            try:
                sample = self._queue.get(timeout=cfg.poll_timeout_s)
            except queue.Empty:
                continue
            keep_going = self.process_guarded(sample)
            self._mark_done()
            if not keep_going:
                return
        with self._lock:
            self._stopped_reason = self._stopped_reason or "stopped"

    def process_guarded(self, sample: Measurement) -> bool:
        """``process`` that survives anything: an error is counted (and kept as
        ``last_error``); False once ``max_consecutive_errors`` follow one another (then
        the learner stops). The thread's body, and the worker process's
        (dfav_fc.learner_worker)."""
        try:
            self.process(sample)
            self._consecutive_errors = 0
        except Exception as exc:  # the learner must survive anything
            self._consecutive_errors += 1
            with self._lock:
                self._counters["errors"] += 1
                self._last_error = "".join(
                    traceback.format_exception_only(type(exc), exc)).strip()
            if self._consecutive_errors >= self.config.max_consecutive_errors:
                with self._lock:
                    self._stopped_reason = f"{self._consecutive_errors} consecutive errors"
                return False
        return True

    def _mark_done(self) -> None:
        cur = self.current
        self._processed(self._n_done + 1, self.measurement_t_us,
                        0 if cur is None else int(cur.version))

    def process(self, m: Measurement) -> None:
        """One sample, synchronously (the thread's body; also usable without a thread)."""
        with self._lock:
            self._counters["processed"] += 1
        # The newest measurement this learner has seen: a model published while processing
        # it was fitted on data up to here (its own data time, created_t_us, lags by the
        # angular-acceleration filter). The deterministic hand-off schedules from this.
        self.measurement_t_us = int(m.t_us)
        ds = self._estimator.update(m)
        if ds is None:
            return
        # Excluded columns are zero: the fits treat them as dead and never select them.
        features = self._library_row(ds.x, ds.u) * self._allowed
        if not self._buffer.push(ds.t_us, features, ds.target):
            return
        self._recent_xu.append((ds.x, ds.u))
        self.last_sample = (ds.t_us, features, ds.target)
        if self.current is None:
            if self._buffer.total_accepted >= self._next_baseline_at:
                if self._fit_baseline(ds.t_us):
                    self._baseline_rejections = 0
                else:
                    # Back off: a rejected baseline is retried after a quarter more data,
                    # doubling with every rejection in a row (up to four baselines' worth).
                    # A vehicle the physics already describes has nothing to learn, and
                    # each tiered fit (~0.3 s) holds a lockstep flight: retried every
                    # quarter, six fits in a 20 s hover made the daemon wait 6.2 s of a
                    # 10 s bench (lockstep 4.9x instead of 11x; docs/learner.md).
                    self._baseline_rejections += 1
                    quarters = min(2 ** (self._baseline_rejections - 1), 16)
                    self._next_baseline_at = (self._buffer.total_accepted + quarters
                                              * max(1, self.config.baseline_samples // 4))
            return
        model = self.current.model
        assert self._detector is not None
        residual = ds.target - features @ model.coef
        if self._calibration is not None:
            self._calibrate(residual, model)
        lam = self._instability(ds.x, ds.u, model)
        st = self._detector.update(ds.t_us, residual, lam)
        if st.event == "on" and (self._recovery_start is None or self._recovery_rejected):
            # A new alarm after a rejected attempt restarts the window at the new onset, so
            # a false alarm's window cannot grow over a later real change.
            with self._lock:
                self._counters["divergences"] += 1
                self._detections.append((int(st.detection_t_us if st.detection_t_us
                                             is not None else ds.t_us),
                                         None if st.onset_t_us is None
                                         else int(st.onset_t_us)))
            # Samples from the first over-bound one on are post-change data.
            dc = self.config.divergence
            recent = self._buffer.window(max(dc.k_on, dc.window) + 1).t_us
            back = int(np.count_nonzero(recent >= (st.onset_t_us or ds.t_us)))
            self._recovery_start = self._buffer.total_accepted - max(back, 1)
            self._recovery_needed = self.config.recovery_samples
            self._recovery_rejected = False
        if self._recovery_start is not None:
            have = self._buffer.total_accepted - self._recovery_start
            if have >= self._recovery_needed:
                self._try_recovery(have, ds.t_us)

    def _calibrate(self, residual: np.ndarray, model: SparseModel) -> None:
        assert self._calibration is not None and self._detector is not None
        self._calibration.append(residual)
        if len(self._calibration) < self.config.recovery_samples:
            return
        r = np.asarray(self._calibration)
        self._calibration = None
        mad = 1.4826 * np.median(np.abs(r - np.median(r, axis=0)), axis=0)
        if np.any(mad > model.noise_rms):
            self._detector.reset(np.maximum(model.noise_rms, mad))

    def _split(self, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        w = self._buffer.window(n)
        n_hold = max(1, int(round(self.config.holdout_fraction * w.t_us.size)))
        th, y = np.array(w.features), np.array(w.targets)
        return th[:-n_hold], y[:-n_hold], th[-n_hold:], y[-n_hold:]

    @property
    def tier_masks(self) -> list[np.ndarray]:
        """The cumulative column masks of the model-order tiers (copies)."""
        return [m.copy() for m in self._tier_masks]

    def _build_tier_masks(self) -> list[np.ndarray]:
        """Cumulative column masks of the model-order tiers (the last: every allowed term)."""
        names = self.library.names
        masks, seen = [], np.zeros(len(names), bool)
        for tier in self.config.term_tiers:
            unknown = sorted(set(tier) - set(names))
            if unknown:
                raise ValueError(f"term_tiers names not in the library: {unknown}")
            seen = seen | np.array([n in tier for n in names])
            masks.append(seen * self._allowed)
        full = self._allowed.copy()
        if not masks or np.any(masks[-1] != full):
            masks.append(full)
        return masks

    def _fit_baseline(self, t_us: int) -> bool:
        cfg = self.config
        th, y, th_h, y_h = self._split(len(self._buffer))
        with self._lock:
            self._counters["baseline_fits"] += 1
        fits = [fit_baseline(th * m, y, cfg.lambdas_grid, cfg.n_folds, self.library.names,
                             cfg.fit) for m in self._tier_masks]
        return self._compose_gate_publish(fits, th_h, y_h, t_us, {"kind": "baseline"},
                                          th.shape[0])

    def _compose_gate_publish(self, candidates: list[SparseModel], th_h: np.ndarray,
                              y_h: np.ndarray, t_us: int, info: dict[str, Any],
                              n_train: int, free_terms: list | None = None) -> bool:
        """Per-output choice among the candidates, then the whole-model gate."""
        current = None if self.current is None else self.current.model
        probe = self._probe_features()
        limit = np.asarray(self.config.probe_limit)
        cand, chosen, cm = compose_per_output(candidates, current, th_h, y_h,
                                              self.config.max_abs_coef, probe, limit,
                                              self.config.tier_margin,
                                              max(1, n_train // self.config.samples_per_term),
                                              free_terms)
        if cand is None:
            with self._lock:
                self._last_gate = "no output improved: " + "; ".join(
                    f"{o}: {w}" for o, w in cm["kept_because"].items())
                self._counters["gate_rejections"] += 1
            return False
        return self._gate_and_publish(cand, th_h, y_h, t_us, {**info, **cm}, probe)

    def _try_recovery(self, have: int, t_us: int) -> None:
        cfg = self.config
        assert self.current is not None
        n = min(have, self._buffer.capacity)
        th, y, th_h, y_h = self._split(n)
        with self._lock:
            self._counters["recoveries"] += 1
        cand, report = recover(self.current.model, th, y, cfg.recovery)
        if not report.outputs:
            # The current model explains the post-onset window: the alarm was a transient.
            # Cancel instead of growing the window (it could swallow a later real change).
            with self._lock:
                self._counters["false_alarms"] += 1
            self._recovery_start = None
            assert self._detector is not None
            self._detector.reset()
            return
        info = self._recovery_info(report, "recovery")
        cands, free = self._recovery_candidates(cand, th, y)
        if self._compose_gate_publish(cands, th_h, y_h, t_us, info, th.shape[0], free):
            with self._lock:
                self._counters["recoveries_accepted"] += 1
            self._recovery_start = None
        elif n >= cfg.recovery_max_samples or n >= self._buffer.capacity:
            self._recovery_start = None          # give up; re-arm the detector
            assert self._detector is not None
            self._detector.reset()
        else:
            self._recovery_rejected = True
            self._recovery_needed = min(2 * self._recovery_needed, cfg.recovery_max_samples)

    def _recovery_info(self, report: Any, kind: str) -> dict[str, Any]:
        return {"kind": kind, "steps": list(report.steps), "outputs": list(report.outputs),
                "added": {k: list(v) for k, v in report.added.items()},
                "deleted": {k: list(v) for k, v in report.deleted.items()},
                "onset_t_us": self._detector.onset_t_us if self._detector else None}

    def _recovery_candidates(self, recovered: SparseModel, th: np.ndarray, y: np.ndarray
                             ) -> tuple[list[SparseModel], list[np.ndarray | None]]:
        """Simplest first: the offset alone (one coefficient per output), the modification
        (active terms refit), the full recovery; compose_per_output takes, per output, the
        one that earns its place on the holdout (the others keep the current column)."""
        cur = self.current.model if self.current is not None else recovered
        mod = modify(cur, th, y, self.config.recovery.modification_ridge_per_sample)
        cands: list[SparseModel] = [mod, recovered]
        free: list[np.ndarray | None] = [None, None]
        if "1" in cur.feature_names and self._allowed[cur.feature_names.index("1")]:
            cands.insert(0, offset_update(cur, th, y))
            free.insert(0, np.ones(cur.coef.shape[1], int))
        return cands, free

    def _probe_features(self) -> np.ndarray:
        """Library rows at recent states pushed a little beyond the data (gate's guard)."""
        if not self._recent_xu:
            return np.zeros((0, self.library.n_features))
        idx = np.linspace(0, len(self._recent_xu) - 1, self.config.probe_states).astype(int)
        xs, us = [], []
        pert = [(3, 1.5), (4, 1.5), (5, 1.5), (6, 0.15), (7, 0.15), (9, 0.5), (10, 0.5),
                (11, 0.5)]
        for i in idx:
            x, u = self._recent_xu[int(i)]
            for j, dv in pert:
                for sgn in (-1.0, 1.0):
                    xp = x.copy()
                    xp[j] += sgn * dv
                    xs.append(xp)
                    us.append(u)
            for du in ([0.15 * u[0], 0, 0, 0], [-0.15 * u[0], 0, 0, 0], [0, 0.04, 0, 0],
                       [0, -0.04, 0, 0], [0, 0, 0.04, 0], [0, 0, -0.04, 0], [0, 0, 0, 0.05],
                       [0, 0, 0, -0.05]):
                xs.append(x)
                us.append(u + np.asarray(du))
        return self.library.evaluate(np.array(xs), np.array(us)) * self._allowed

    def _gate_and_publish(self, cand: SparseModel, th_h: np.ndarray, y_h: np.ndarray,
                          t_us: int, info: dict[str, Any], probe: np.ndarray) -> bool:
        current = None if self.current is None else self.current.model
        ok, reason, metrics = gate(cand, current, th_h, y_h, self.config.max_abs_coef,
                                   probe, np.asarray(self.config.probe_limit))
        if ok:
            why = self._effectiveness.violation(flatten_coefficients(cand.coef))
            if why is not None:
                ok, reason = False, f"control effectiveness: {why}"
        with self._lock:
            self._last_gate = reason
            if not ok:
                self._counters["gate_rejections"] += 1
        if not ok:
            return False
        metrics = {**metrics, **info, "gate": reason}
        parent = None if self.current is None else self.current.version
        if self.registry is not None:
            rec = self.registry.store(cand, parent, metrics, t_us)
        else:
            version = 1 if self.current is None else self.current.version + 1
            rec = ModelRecord(version, parent, int(t_us), cand, metrics)
        self._adopt(rec)
        with self._lock:
            self._counters["published"] += 1
            callbacks = list(self._callbacks)
        for fn in callbacks:
            try:
                fn(rec)
            except Exception as exc:  # a subscriber must not kill the learner
                with self._lock:
                    self._counters["callback_errors"] += 1
                    self._last_error = f"callback: {exc!r}"
        return True

    def _resume_from(self, rec: ModelRecord | None) -> None:
        """Start from the registry's newest model if this learner would accept it.

        The registry's checksum says the file is intact, not that the model fits: it must
        be on this learner's library and inside its coefficient bound (what ``gate``
        demands of every new model). A refused model is not flown (the learner starts from
        physics) and ``status()["resume"]`` says why."""
        if rec is None:
            return
        coef = rec.model.coef
        if rec.model.feature_names != self.library.names:
            why = "its features differ from the learner's library"
        elif not np.all(np.isfinite(coef)):
            why = "non-finite coefficients"
        elif coef.size and float(np.max(np.abs(coef))) > self.config.max_abs_coef:
            why = (f"coefficient {float(np.max(np.abs(coef))):.3g} exceeds bound "
                   f"{self.config.max_abs_coef:.3g}")
        else:
            self.adopt(rec)
            self._resume = f"resumed v{rec.version}"
            return
        self._resume = f"v{rec.version} refused: {why}"

    def adopt(self, rec: ModelRecord, calibrate: bool = True) -> None:
        """Start from a model identified elsewhere (an identification flight, a registry).

        Its noise level may have been measured on other data (another flight, other
        sensors: the harness's identification flight has no sensor noise). With
        ``calibrate`` the divergence detector starts from it and, after
        ``recovery_samples`` samples of this learner's own data, raises it to their robust
        spread (MAD) where that is larger: with noisier sensors than the model was
        identified with, every window would otherwise look like a divergence. The lockstep
        harness passes ``calibrate=False`` for a model identified on its own measurement
        path (same sensors: nothing to calibrate).
        """
        if rec.model.feature_names != self.library.names:
            raise ValueError("the model's features differ from the learner's library")
        self._adopt(rec)
        self._calibration = [] if calibrate else None

    def _adopt(self, rec: ModelRecord) -> None:
        with self._lock:
            self.current = rec
        # The sensor noise does not change with the model: keep the baseline noise level.
        noise = rec.model.noise_rms
        if self._detector is None:
            self._detector = DivergenceDetector(noise, self.config.divergence)
        else:
            self._detector.reset()
