"""The one model gate: every learned model reaches the controller through it.

Pure (no threads, no clock): the flight stack's hand-off (``dfav_fc.handoff``) calls
``offer`` and ``apply_pending`` on the control thread, between two control steps (never
during a solve), whatever the model's source: the built-in learner thread, an external
learner over Zenoh, the lockstep harness, a registry resume or a fleet's model. Only the
newest pending model is kept; models with the wrong features or shape, non-finite values
or a version not newer than the current one are refused and counted.

A watchdog guards the flight against a model that passed the learner's gate but flies
badly (closed-loop data confound the controller's feedback with the dynamics): for
``watch_s`` after an update, if the position error exceeds both ``abs_limit_m`` and
``factor`` times its level before the update, the last *proven* model (one that flew a
whole watch window untroubled; physics alone at first) is restored, every version applied
since is refused from then on, and updates pause for ``cooldown_s``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dfav_fc.core.controller import Controller
from dfav_fc.core.library import flatten_coefficients


@dataclass(frozen=True)
class WatchdogConfig:
    watch_s: float = 3.0
    abs_limit_m: float = 0.25
    factor: float = 4.0
    cooldown_s: float = 2.0


class ModelGate:
    def __init__(self, controller: Controller, feature_names: tuple[str, ...],
                 watchdog: WatchdogConfig | None = WatchdogConfig()) -> None:
        self.controller = controller
        self.feature_names = tuple(feature_names)
        self.watchdog = watchdog
        self._pending: tuple[int, np.ndarray] | None = None
        self.counters = {"offered": 0, "applied": 0, "refused_features": 0,
                         "refused_stale": 0, "refused_values": 0, "refused_bad": 0,
                         "rollbacks": 0}
        self.last_refusal = ""
        self.events: list[tuple[float, str]] = []
        self._bad_versions: set[int] = set()
        self._proven: tuple[int, np.ndarray] = (controller.model_version,
                                                controller.coef.copy())
        self._since_proven: set[int] = set()
        self._applied_at: float | None = None
        self._pause_until = -np.inf
        self._err_before = 0.0
        self._t = 0.0

    def offer(self, version: int, feature_names: tuple[str, ...], coef: np.ndarray) -> bool:
        """Queue a model (n_features, 6) for the next control step; False if refused."""
        self.counters["offered"] += 1
        if tuple(feature_names) != self.feature_names:
            self.counters["refused_features"] += 1
            self.last_refusal = "feature names differ from the controller's library"
            return False
        if version in self._bad_versions:
            self.counters["refused_bad"] += 1
            self.last_refusal = f"version {version} was rolled back"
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

    def apply_pending(self, t_s: float | None = None) -> int | None:
        """Apply the newest pending model; returns its version, or None if nothing new."""
        t = self._t if t_s is None else t_s
        if t < self._pause_until:
            return None
        pending, self._pending = self._pending, None
        if pending is None:
            return None
        self.controller.set_coefficients(pending[1], pending[0])
        self._since_proven.add(pending[0])
        self._applied_at = t
        self.counters["applied"] += 1
        return pending[0]

    def monitor(self, t_s: float, position_error_m: float) -> bool:
        """Feed the tracking error each period; True when it rolled a model back."""
        self._t = t_s
        wd = self.watchdog
        if wd is None or not np.isfinite(position_error_m):
            return False
        if self._applied_at is not None and t_s - self._applied_at > wd.watch_s:
            self._proven = (self.controller.model_version, self.controller.coef.copy())
            self._since_proven.clear()
            self._applied_at = None
        if self._applied_at is None:
            # Slow average of the error while no update is under watch.
            self._err_before = 0.9 * self._err_before + 0.1 * position_error_m
            return False
        if position_error_m > max(wd.abs_limit_m, wd.factor * self._err_before):
            bad = sorted(self._since_proven)
            self._bad_versions.update(bad)
            self._since_proven.clear()
            self.controller.set_coefficients(self._proven[1], self._proven[0])
            self.counters["rollbacks"] += 1
            self.events.append((t_s, f"models {bad} rolled back to v{self._proven[0]}: "
                                     f"position error {position_error_m:.2f} m"))
            self._applied_at = None
            self._pause_until = t_s + wd.cooldown_s
            self._pending = None
            return True
        return False
