"""Hand learned models to a controller between control steps (never during a solve).

The learner (a thread, another process over Zenoh, or inline in the lockstep harness) calls
``offer``; the control loop calls ``apply_pending`` at the top of its period. Only the
newest pending model is kept; models with the wrong features or shape, non-finite values
or a version not newer than the current one are refused and counted.
"""

from __future__ import annotations

import threading

import numpy as np

from dfav_fc.core.controller import Controller
from dfav_fc.core.library import flatten_coefficients


class ControllerModelSink:
    def __init__(self, controller: Controller, feature_names: tuple[str, ...]) -> None:
        self.controller = controller
        self.feature_names = tuple(feature_names)
        self._lock = threading.Lock()
        self._pending: tuple[int, np.ndarray] | None = None
        self.counters = {"offered": 0, "applied": 0, "refused_features": 0,
                         "refused_stale": 0, "refused_values": 0}
        self.last_refusal = ""

    def offer(self, version: int, feature_names: tuple[str, ...], coef: np.ndarray) -> bool:
        """Queue a model (n_features, 6) for the next control step; False if refused."""
        with self._lock:
            self.counters["offered"] += 1
            if tuple(feature_names) != self.feature_names:
                self.counters["refused_features"] += 1
                self.last_refusal = "feature names differ from the controller's library"
                return False
            newest = self._pending[0] if self._pending else self.controller.model_version
            if version <= newest:
                self.counters["refused_stale"] += 1
                self.last_refusal = f"stale version {version} <= {newest}"
                return False
            try:
                flat = flatten_coefficients(np.asarray(coef, dtype=float))
            except ValueError as exc:
                self.counters["refused_values"] += 1
                self.last_refusal = str(exc)
                return False
            if flat.size != self.controller.n_coef or not np.all(np.isfinite(flat)):
                self.counters["refused_values"] += 1
                self.last_refusal = "wrong size or non-finite coefficients"
                return False
            self._pending = (int(version), flat)
            return True

    def offer_record(self, record) -> bool:
        """Callback form for ``LearnerThread`` (receives a ``ModelRecord``)."""
        return self.offer(record.version, record.model.feature_names, record.model.coef)

    def apply_pending(self) -> int | None:
        """Apply the newest pending model; returns its version, or None if nothing new."""
        with self._lock:
            pending, self._pending = self._pending, None
        if pending is None:
            return None
        self.controller.set_coefficients(pending[1], pending[0])
        self.counters["applied"] += 1
        return pending[0]
