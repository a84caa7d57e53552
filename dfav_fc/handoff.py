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
* anything else (an external learner over Zenoh, a fleet's model, a registry resume):
  applied at the first step after it arrived (``offer``); their timing is not ours.

The budget (default 0.1 s, two control periods) is what the learner may take for one
update without the flight noticing: a recovery update takes ~2 ms, a first baseline
~0.4 s (then realtime applies it late, and says so). See docs/architecture.md.
"""

from __future__ import annotations

import collections
import math
import threading
from dataclasses import dataclass

import numpy as np

from dfav_fc.core.discrepancy import Measurement
from dfav_fc.core.model_gate import ModelGate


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

    def __init__(self, gate: ModelGate, config: HandoffConfig | None = None) -> None:
        self.gate = gate
        self.config = config or HandoffConfig()
        self.learner = None
        self._lock = threading.Lock()
        self._scheduled: list[tuple[int, object]] = []     # (effective t_us, ModelRecord)
        self._arrived: list[tuple[int, tuple[str, ...], np.ndarray]] = []
        self._offered: collections.deque[tuple[int, int]] = collections.deque()  # t_us, n
        self.counters = {"scheduled": 0, "arrived": 0, "handed": 0, "late": 0,
                         "waits": 0, "wait_timeouts": 0, "samples": 0, "samples_dropped": 0}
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
        seen = getattr(self.learner, "measurement_t_us", None)
        t_fit = max(int(record.created_t_us), int(seen) if seen is not None else 0)
        eff = t_fit + int(round(self.config.budget_s * 1e6))
        with self._lock:
            self._scheduled.append((eff, record))
            self.counters["scheduled"] += 1

    def offer(self, version: int, feature_names: tuple[str, ...], coef: np.ndarray) -> bool:
        """Any other source (any thread): the gate checks it at the next control step."""
        with self._lock:
            self._arrived.append((int(version), tuple(feature_names), np.asarray(coef)))
            self.counters["arrived"] += 1
        return True

    def offer_record(self, record) -> bool:
        return self.offer(record.version, record.model.feature_names, record.model.coef)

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
    def before_step(self, t_s: float) -> int | None:
        """Hand over what is due at ``t_s`` and apply it; returns the applied version."""
        t_us = int(round(t_s * 1e6))
        if self.config.lockstep and self.learner is not None:
            self._wait_for_learner(t_us - int(round(self.config.budget_s * 1e6)))
        with self._lock:
            due = [(e, r) for e, r in self._scheduled if e <= t_us]
            self._scheduled = [(e, r) for e, r in self._scheduled if e > t_us]
            arrived, self._arrived = self._arrived, []
        for e, _ in due:
            # Late: it was due at an earlier step but was not ready (realtime only; in
            # lockstep the wait above makes every model ready in time).
            if self._t_prev_us is not None and e <= self._t_prev_us:
                self.counters["late"] += 1
                self.lateness_s.append((t_us - e) * 1e-6)
        self._t_prev_us = t_us
        for _, rec in sorted(due, key=lambda er: er[1].version):
            self.gate.offer_record(rec)
            self.counters["handed"] += 1
        for version, names, coef in arrived:
            self.gate.offer(version, names, coef)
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
        if not self.learner.wait_processed(n, self.config.max_wait_s):
            self.counters["wait_timeouts"] += 1

    def status(self) -> dict:
        late = np.asarray(self.lateness_s) if self.lateness_s else np.zeros(1)
        applied = list(self.applied)[-50:]
        return {**self.counters, "budget_s": self.config.budget_s,
                "lockstep": self.config.lockstep,
                "lateness_max_s": float(late.max()),
                "applied": [[round(t, 3), v] for t, v in applied]}
