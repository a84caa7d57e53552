"""Deterministic hand-off of learned models to the flight stack's one model gate.

Every model reaches the controller through :class:`ModelHandoff` and then the gate
(:class:`dfav_fc.core.model_gate.ModelGate`), on the control thread, at the top of a
control period. Sources and when their models take effect:

* the built-in learner thread (``attach_learner``): a model fitted on samples up to
  vehicle time ``t_fit`` (the newest measurement the learner had seen) takes
  effect at the first control step at or after ``t_fit + budget_s``. In **lockstep** the
  step waits (bounded by ``max_wait_s`` of wall time) until the learner has processed every
  sample up to ``t - budget_s``, so which model flies when is a function of the vehicle's
  data alone: a lockstep flight is identical on a busy and on a quiet machine. In
  **realtime** nothing waits: a model that is ready after its time is applied at the next
  step and its lateness (vehicle time) is counted;
* the external learner process (``attach_remote``, ``dfav-fc run --learner external``):
  the same rule, over the bus. Its update carries ``t_fit`` (``ModelUpdate.t_us``); it
  reports how far it got (``LearnerEvent`` kind ``progress``: the newest sample processed
  and its newest version fitted in this run, published after that version; a model it
  resumed from its registry is not named there, dfav_fc.telemetry). In **lockstep** the step waits
  until the learner has reported every sample up to ``t - budget_s`` and the versions it
  reported have arrived, so a thread and a process give the same flight. Not waited for: a
  learner that is not alive, or has not reported yet (it joined late: its data began
  mid-flight and the flight cannot be a function of the data alone anyway);
* anything else (a fleet's model, a registry resume): applied at the first step after it
  arrived (``offer``); their timing is not ours.

A lockstep wait blocks the thread that steps the loop, in the daemon its only thread for
the links: the wait runs in slices of ``WAIT_SLICE_S`` and calls ``while_waiting`` (the
daemon: send the ground its due telemetry and heartbeats) between them, so a ground
station does not see the link go quiet for the length of a learner's fit.

The budget (default 0.1 s, two control periods) is what the learner may take for one
update without the flight noticing: a recovery update takes ~2 ms, a first baseline
~0.25 s (then realtime applies it late, and says so). See docs/architecture.md.
"""

from __future__ import annotations

import collections
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from dfav_fc.core.discrepancy import Measurement
from dfav_fc.core.model_gate import ModelGate

WAIT_SLICE_S = 0.05     # wall time between ``while_waiting`` calls in a lockstep wait


@dataclass(frozen=True)
class HandoffConfig:
    budget_s: float = 0.1          # vehicle time from a model's newest sample to its use
    lockstep: bool = True          # wait for the learner (lockstep) or apply when ready
    max_wait_s: float = 60.0       # wall-time bound of one lockstep wait (a hung learner)
    offer_block_s: float = 1.0     # lockstep: wall time a full learner queue may block

    def __post_init__(self) -> None:
        if not (math.isfinite(self.budget_s) and 0.0 <= self.budget_s <= 5.0):
            raise ValueError(f"hand-off budget must be in [0, 5] s, got {self.budget_s}")
        if not (self.max_wait_s > 0 and self.offer_block_s >= 0):
            raise ValueError("max_wait_s must be > 0 and offer_block_s >= 0")


class ModelHandoff:
    """Thread-safe inbox in front of the gate; see the module docstring."""

    def __init__(self, gate: ModelGate, config: HandoffConfig | None = None,
                 while_waiting: Callable[[], None] | None = None) -> None:
        self.gate = gate
        self.config = config or HandoffConfig()
        # Called between slices of a lockstep wait (control thread, no lock held); what
        # it raises is counted, never propagated: the wait must end as it would have.
        self.while_waiting = while_waiting
        self.learner = None
        self._lock = threading.Lock()
        # (effective t_us, version, feature names, coef, gate keywords), in arrival order
        self._scheduled: list[tuple[int, int, tuple[str, ...], np.ndarray, dict]] = []
        self._arrived: list[tuple[int, tuple[str, ...], np.ndarray, dict]] = []
        self._offered: collections.deque[tuple[int, int]] = collections.deque()  # t_us, n
        self.counters = {"scheduled": 0, "arrived": 0, "handed": 0, "late": 0,
                         "waits": 0, "wait_timeouts": 0, "samples": 0, "samples_dropped": 0,
                         "remote_waits": 0, "remote_wait_timeouts": 0,
                         "wait_services": 0, "wait_service_errors": 0}
        # Wall time spent waiting for a learner (lockstep): the vehicle waits meanwhile too;
        # the stack reports it apart from its compute time.
        self.wait_s_total = 0.0
        self.wait_s_max = 0.0           # the longest single step's wait
        # The external learner (attach_remote): samples sent, its reported progress.
        self.remote = False
        self._remote_cv = threading.Condition(self._lock)
        self._remote_sent: collections.deque[int] = collections.deque()   # sample t_us
        self._remote_alive = False
        self._remote_done_us: int | None = None       # newest sample it reported processed
        self._remote_reported_version = 0              # newest version it said it published
        self._remote_version = 0                       # newest version of it that arrived
        self._remote_stalled = False                   # a wait timed out: no more waits
        # The newest lateness figures and applied versions: bounded, however long it runs.
        self.lateness_s: collections.deque[float] = collections.deque(maxlen=1000)
        self.applied: collections.deque[tuple[float, int]] = collections.deque(maxlen=200)
        self._t_prev_us: int | None = None

    # -------------------------------------------------------------- sources
    def attach_learner(self, learner) -> None:
        """The built-in learner: its samples come from :meth:`on_sample`, its models
        are scheduled at their vehicle time (register before ``learner.start()``)."""
        self.learner = learner
        learner.add_callback(self._on_record)

    def _on_record(self, record) -> None:     # learner thread, inside learner.process(m)
        t_fit = fit_time_us(record, self.learner)
        self._schedule(t_fit, record.version, record.model.feature_names, record.model.coef,
                       {"output_names": tuple(record.model.output_names)})

    def _schedule(self, t_fit_us: int, version: int, names, coef, kw: dict) -> None:
        eff = int(t_fit_us) + int(round(self.config.budget_s * 1e6))
        with self._lock:
            self._scheduled.append((eff, int(version), tuple(names), np.asarray(coef), kw))
            self.counters["scheduled"] += 1

    # -------------------------------------------------------------- external learner
    def attach_remote(self) -> None:
        """The external learner: samples are announced with :meth:`remote_sample`, its
        models come through :meth:`offer` with ``t_fit_us``, its progress and liveliness
        through :meth:`remote_progress` and :meth:`remote_alive`."""
        self.remote = True

    def remote_sample(self, t_us: int) -> None:
        """A sample was sent to the external learner (control thread)."""
        if self.remote and self.config.lockstep:
            with self._lock:
                if self._remote_alive and self._remote_done_us is not None \
                        and not self._remote_stalled:
                    self._remote_sent.append(int(t_us))

    def remote_progress(self, t_us: int, version: int | None) -> None:
        """The learner processed every sample up to ``t_us`` and published up to
        ``version`` (bus thread)."""
        with self._remote_cv:
            self._remote_done_us = max(self._remote_done_us or 0, int(t_us))
            self._remote_reported_version = max(self._remote_reported_version,
                                                int(version or 0))
            self._remote_cv.notify_all()

    def remote_alive(self, alive: bool) -> None:
        """Liveliness of the learner process (bus thread); a new one starts from scratch."""
        with self._remote_cv:
            self._remote_alive = bool(alive)
            self._remote_done_us = None
            self._remote_reported_version = self._remote_version = 0
            self._remote_stalled = False
            self._remote_sent.clear()
            self._remote_cv.notify_all()

    def _wait_for_remote(self, cutoff_us: int) -> None:
        need = None
        with self._remote_cv:
            while self._remote_sent and self._remote_sent[0] <= cutoff_us:
                need = self._remote_sent.popleft()
            if need is None:
                return
            self.counters["remote_waits"] += 1

        def ready() -> bool:
            return not self._remote_alive or self._remote_done_us is None or (
                self._remote_done_us >= need
                and self._remote_version >= self._remote_reported_version)

        def wait(timeout_s: float) -> bool:
            with self._remote_cv:
                return self._remote_cv.wait_for(ready, timeout_s)

        if not self._sliced(wait, lambda: True):
            # A hung learner, or progress that lies (it is not signed): stop waiting
            # for this learner run rather than stall every step; counted.
            with self._remote_cv:
                if ready():       # a new learner run came up since the last slice
                    return
                self.counters["remote_wait_timeouts"] += 1
                self._remote_stalled = True
                self._remote_sent.clear()

    def _sliced(self, wait: Callable[[float], bool], alive: Callable[[], bool]) -> bool:
        """``wait(timeout_s) -> done`` until done (True), ``max_wait_s`` or not ``alive``
        (False); without ``while_waiting`` in one piece, else in slices with it between."""
        if self.while_waiting is None:
            return wait(self.config.max_wait_s)
        deadline = time.monotonic() + self.config.max_wait_s
        while True:
            remaining = deadline - time.monotonic()
            if wait(max(0.0, min(WAIT_SLICE_S, remaining))):
                return True
            if remaining <= WAIT_SLICE_S or not alive():
                return False
            self.counters["wait_services"] += 1
            try:
                self.while_waiting()
            except Exception:       # noqa: BLE001 - a hook must not end the flight
                self.counters["wait_service_errors"] += 1

    def offer(self, version: int, feature_names: tuple[str, ...], coef: np.ndarray, *,
              output_names: tuple[str, ...] | None = None,
              source: tuple[str, int] | None = None, t_fit_us: int | None = None) -> bool:
        """Any other source (any thread): the gate checks it at the next control step
        (``ModelGate.offer`` takes the same arguments). With ``t_fit_us`` (the external
        learner's models): at ``t_fit_us + budget_s``, as the built-in learner's."""
        kw = {"output_names": output_names, "source": source}
        if t_fit_us is not None:
            self._schedule(t_fit_us, version, feature_names, coef, kw)
            with self._remote_cv:
                self._remote_version = max(self._remote_version, int(version))
                self._remote_cv.notify_all()
            return True
        with self._lock:
            self._arrived.append((int(version), tuple(feature_names), np.asarray(coef), kw))
            self.counters["arrived"] += 1
        return True

    def offer_record(self, record) -> bool:
        return self.offer(record.version, record.model.feature_names, record.model.coef,
                          output_names=tuple(record.model.output_names))

    def on_sample(self, m: Measurement) -> bool:
        """An IMU-rate sample for the built-in learner (control thread)."""
        if self.learner is None:
            return False
        block = self.config.offer_block_s if self.config.lockstep else 0.0
        if not self.learner.offer(m, block_s=block):
            self.counters["samples_dropped"] += 1
            return False
        self.counters["samples"] += 1
        if self.config.lockstep:
            self._offered.append((int(m.t_us), self.learner.samples_queued))
        return True

    # -------------------------------------------------------------- control thread
    def flush_samples(self, force: bool = True) -> None:
        """Hand the learner what it was offered (a worker process takes them in batches;
        a thread has them already). ``force=False``: only a full batch."""
        flush = getattr(self.learner, "flush", None)
        if flush is not None:
            flush(force)

    def before_step(self, t_s: float, vehicle_t_us: int | None = None) -> int | None:
        """Hand over what is due at ``t_s`` and apply it; returns the applied version.
        ``vehicle_t_us``: the same instant in vehicle time, which fit times and sample
        times are in (realtime the loop's clock is the daemon's; lockstep: the same)."""
        t_us = int(round(t_s * 1e6)) if vehicle_t_us is None else int(vehicle_t_us)
        cutoff_us = t_us - int(round(self.config.budget_s * 1e6))
        self.flush_samples()
        t0 = time.perf_counter()
        if self.config.lockstep and self.learner is not None:
            self._wait_for_learner(cutoff_us)
        if self.config.lockstep and self.remote:
            self._wait_for_remote(cutoff_us)
        waited_s = time.perf_counter() - t0
        self.wait_s_total += waited_s
        self.wait_s_max = max(self.wait_s_max, waited_s)
        with self._lock:
            due = [d for d in self._scheduled if d[0] <= t_us]
            self._scheduled = [d for d in self._scheduled if d[0] > t_us]
            arrived, self._arrived = self._arrived, []
        for e, *_ in due:
            # Late: it was due at an earlier step but was not ready (realtime only; in
            # lockstep the wait above makes every model ready in time).
            if self._t_prev_us is not None and e <= self._t_prev_us:
                self.counters["late"] += 1
                self.lateness_s.append((t_us - e) * 1e-6)
        self._t_prev_us = t_us
        for _, version, names, coef, kw in sorted(due, key=lambda d: d[1]):
            self.gate.offer(version, names, coef, **kw)
            self.counters["handed"] += 1
        for version, names, coef, kw in arrived:
            self.gate.offer(version, names, coef, **kw)
            self.counters["handed"] += 1
        applied = self.gate.apply_pending(t_s)
        if applied is not None:
            self.applied.append((t_s, applied))
        return applied

    def _wait_for_learner(self, cutoff_us: int) -> None:
        n = 0
        while self._offered and self._offered[0][0] <= cutoff_us:
            n = self._offered.popleft()[1]
        if n == 0:
            return
        self.counters["waits"] += 1
        learner = self.learner
        if not self._sliced(lambda timeout_s: learner.wait_processed(n, timeout_s),
                            lambda: learner.alive):
            self.counters["wait_timeouts"] += 1

    def status(self) -> dict:
        """Counters, the budget and the newest applied versions (for ``dfav-fc stats``)."""
        late = np.asarray(self.lateness_s) if self.lateness_s else np.zeros(1)
        applied = list(self.applied)[-50:]
        return {**self.counters, "budget_s": self.config.budget_s,
                "wait_s_total": round(self.wait_s_total, 3),
                "wait_s_max": round(self.wait_s_max, 3),
                "lockstep": self.config.lockstep,
                "lateness_max_s": float(late.max()),
                "applied": [[round(t, 3), v] for t, v in applied]}


def fit_time_us(record, learner=None) -> int:
    """The vehicle time a learner's model was fitted up to: the newest measurement the
    learner had seen when it published (``created_t_us``, its data time, lags by the
    angular-acceleration filter). Thread and process compute it alike."""
    seen = getattr(learner, "measurement_t_us", None)
    return max(int(record.created_t_us), int(seen) if seen is not None else 0)
