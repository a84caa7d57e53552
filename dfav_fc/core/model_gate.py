"""The one model gate: every learned model reaches the controller through it.

Pure (no threads, no clock): the flight stack's hand-off (``dfav_fc.handoff``) calls
``offer`` and ``apply_pending`` on the control thread, between two control steps (never
during a solve), whatever the model's source: the built-in learner thread, an external
learner over Zenoh, the lockstep harness, a registry resume or a fleet's model. Only the
newest pending model is kept; models with the wrong features or outputs, the wrong shape,
non-finite or out-of-bound values, or a version not newer than the newest of their source
are refused and counted. The transport adapters only decode and authenticate.

A model's *source* is its learner's identity and epoch (``(learner_id, epoch_us)``, the
learner process's start): versions are ordered within one learner, and a new epoch of the
same learner (a restart) supersedes the old one whatever its version numbers. So a stale
high version of an earlier run can never block the running learner. Models without a
source (the built-in learner, a registry resume) are ordered by version against the
flying model.

A watchdog guards the flight against a model that passed the learner's gate but flies
badly (closed-loop data confound the controller's feedback with the dynamics): for
``watch_s`` after an update, if the position error exceeds both ``abs_limit_m`` and
``factor`` times its level before the update, the last *proven* model (one that flew a
whole watch window untroubled; physics alone at first) is restored, every version applied
since is refused from then on, and updates pause for ``cooldown_s``.

With ``governance`` (``dfav_fc.core.governance``, on in the flight stack) the gate also
gets the discrepancy samples (``observe_sample``) and governs for as long as a model
flies: a model that predicts worse than physics over the sliding window is rolled back to
physics (and refused from then on), a new model replaces the flying one only once data it
was not fitted on show it better by a margin, and replacements keep a minimum dwell unless
the flying model diverged badly. Refused and superseded updates are the gust-driven
refits, counted.
"""

from __future__ import annotations

import collections
from dataclasses import dataclass

import numpy as np

from dfav_fc.core.controller import Controller
from dfav_fc.core.effectiveness import EffectivenessCheck
from dfav_fc.core.governance import (
    GovernanceConfig,
    PredictionWindow,
    mse_per_output_of,
    observer_alpha,
    score,
    worst_ratio,
)
from dfav_fc.core.library import flatten_coefficients


@dataclass(frozen=True)
class WatchdogConfig:
    watch_s: float = 3.0
    abs_limit_m: float = 0.25
    factor: float = 4.0
    cooldown_s: float = 2.0


Source = tuple[str, int]          # (learner_id, epoch_us); ("", 0) = no source given
NO_SOURCE: Source = ("", 0)
MAX_ABS_COEF = 1e4                # the learner's own gate bound (LearnerConfig.max_abs_coef)
EVENTS_KEPT = 64


class ModelGate:
    def __init__(self, controller: Controller, feature_names: tuple[str, ...],
                 watchdog: WatchdogConfig | None = WatchdogConfig(), *,
                 output_names: tuple[str, ...] | None = None,
                 max_abs_coef: float = MAX_ABS_COEF,
                 governance: GovernanceConfig | None = None) -> None:
        from dfav_fc.core.library import OUTPUT_NAMES

        self.controller = controller
        self.feature_names = tuple(feature_names)
        self.output_names = tuple(output_names or OUTPUT_NAMES)
        if not (np.isfinite(max_abs_coef) and max_abs_coef > 0):
            raise ValueError(f"max_abs_coef must be finite and > 0, got {max_abs_coef}")
        self.max_abs_coef = float(max_abs_coef)
        self.watchdog = watchdog
        self._pending: tuple[int, np.ndarray, Source] | None = None
        self.counters = {"offered": 0, "applied": 0, "refused_features": 0,
                         "refused_shape": 0, "refused_stale": 0, "refused_values": 0,
                         "refused_bounds": 0, "refused_bad": 0, "rollbacks": 0,
                         "refused_not_better": 0, "superseded": 0, "dwell_waits": 0,
                         "urgent_replacements": 0, "prediction_rollbacks": 0,
                         "refused_effectiveness": 0, "set_aside": 0}
        self.last_refusal = ""
        # (t_s, text) of the newest rollbacks, bounded however long it flies; ``n_events``
        # counts them all (a reader reports those past the count it last saw).
        self.events: collections.deque[tuple[float, str]] = collections.deque(maxlen=EVENTS_KEPT)
        self.n_events = 0
        # Newest (epoch, version) offered per learner id; versions rolled back, per source.
        self._newest: dict[str, tuple[int, int]] = {}
        self._bad_versions: set[tuple[Source, int]] = set()
        self._flying: Source = NO_SOURCE
        self._proven: tuple[int, np.ndarray, Source] = (controller.model_version,
                                                        controller.coef.copy(), NO_SOURCE)
        self._since_proven: set[tuple[Source, int]] = set()
        self._applied_at: float | None = None
        self._pause_until = -np.inf
        self._err_before = 0.0
        self._t = 0.0
        self.governance = governance
        self._window = PredictionWindow(governance.window_samples if governance else 1)
        # A controller with a disturbance observer (learned-dob) is judged against what it
        # would fly without the model: physics + that observer (governance.mse_per_output).
        self._observer_gain_1_s = (controller.config.dob.gain_1_s
                                   if getattr(controller, "dob", None) is not None else None)
        self._sample_us = -1                 # newest discrepancy sample seen
        self._pending_since_us = -1          # samples newer than this judge the pending one
        self._pending_dwelled = False
        self._flying_since_us = -1           # samples newer than this judge the flying one
        self._replaced_at = -np.inf          # vehicle time of the last replacement
        self.last_verdict: dict = {}
        # (version, coef, source, under watch since) of the model set aside for a landing.
        self._aside: tuple[int, np.ndarray, Source, float | None] | None = None
        # Built here, not at the first offer: that is on the control thread, in flight.
        prob = controller.problem
        library = getattr(prob.discrepancy, "library", None)
        self._effectiveness = (EffectivenessCheck(library, prob.params, prob.limits)
                               if library is not None else None)

    @property
    def gust_refits(self) -> int:
        """Updates that never flew: not better on data they were not fitted on, or
        superseded while they waited (a refit chasing a transient)."""
        return self.counters["refused_not_better"] + self.counters["superseded"]

    def status(self) -> dict:
        return {**self.counters, "gust_refits": self.gust_refits,
                "last_verdict": dict(self.last_verdict)}

    def observe_sample(self, t_us: int, row: np.ndarray, target: np.ndarray) -> None:
        """One Eq. 12 discrepancy sample (library row, measured target), in time order."""
        if self.governance is not None and self._window.add(t_us, row, target):
            self._sample_us = int(t_us)

    def _refuse(self, counter: str, reason: str) -> bool:
        self.counters[counter] += 1
        self.last_refusal = reason
        return False

    def offer(self, version: int, feature_names: tuple[str, ...], coef: np.ndarray, *,
              output_names: tuple[str, ...] | None = None,
              source: Source | None = None) -> bool:
        """Queue a model (n_features, n_outputs) for the next control step; False if
        refused (``counters`` and ``last_refusal`` say why)."""
        self.counters["offered"] += 1
        version = int(version)
        src: Source = NO_SOURCE if source is None else (str(source[0]), int(source[1]))
        if tuple(feature_names) != self.feature_names:
            return self._refuse("refused_features",
                                "feature names differ from the controller's library")
        if output_names is not None and tuple(output_names) != self.output_names:
            return self._refuse("refused_shape", f"outputs {tuple(output_names)[:8]} are not "
                                f"{self.output_names}")
        if (src, version) in self._bad_versions:
            return self._refuse("refused_bad", f"version {version} was rolled back")
        if src == NO_SOURCE:
            newest = self._pending[0] if self._pending and self._pending[2] == src else \
                self.controller.model_version
            if version <= newest:
                return self._refuse("refused_stale", f"stale version {version} <= {newest}")
        else:
            seen = self._newest.get(src[0])
            if seen is not None and (src[1], version) <= seen:
                return self._refuse("refused_stale", f"stale version {version} (epoch "
                                    f"{src[1]}) of {src[0]!r}: newest is {seen[1]} (epoch "
                                    f"{seen[0]})")
        try:
            flat = flatten_coefficients(np.asarray(coef, dtype=float))
        except ValueError as exc:
            return self._refuse("refused_shape", str(exc))
        if flat.size != self.controller.n_coef:
            return self._refuse("refused_shape", f"{flat.size} coefficients, the controller "
                                f"takes {self.controller.n_coef}")
        if not np.all(np.isfinite(flat)):
            return self._refuse("refused_values", "non-finite coefficients")
        if flat.size and float(np.max(np.abs(flat))) > self.max_abs_coef:
            return self._refuse("refused_bounds", f"a coefficient beyond +-{self.max_abs_coef:g}")
        # Any learner's model, the bus's included, passes the control-effectiveness check
        # (effectiveness.py) before it can fly.
        why = None if self._effectiveness is None else self._effectiveness.violation(flat)
        if why is not None:
            return self._refuse("refused_effectiveness", why)
        if src != NO_SOURCE:
            self._newest[src[0]] = (src[1], version)
        if self._pending is not None:
            self.counters["superseded"] += 1
        self._pending = (version, flat, src)
        self._pending_since_us = self._sample_us
        self._pending_dwelled = False
        return True

    def offer_record(self, record) -> bool:
        """Callback form for ``LearnerThread`` (receives a ``ModelRecord``)."""
        return self.offer(record.version, record.model.feature_names, record.model.coef,
                          output_names=tuple(record.model.output_names))

    @property
    def aside(self) -> bool:
        return self._aside is not None

    def set_aside(self, aside: bool) -> bool:
        """While ``aside`` (a landing) the controller flies physics (and its observer) and
        no model is applied; the one that flew before comes back when it ends (a landing
        cancelled). A model is fitted to the data it flew in: a descent to the ground is
        not in it. Measured: the quick case-1 demo of takeoff_bank_turn, seed 1, landed
        at 2.6 m/s with its model oscillating the thrust between 8 and 31 N from the
        descent's start; on physics and the observer (MPC-CFC) at 0.84 m/s.
        True when this call changed what flies."""
        if aside == (self._aside is not None):
            return False
        ctrl = self.controller
        if aside:
            self._aside = (ctrl.model_version, ctrl.coef.copy(), self._flying,
                           self._applied_at)
            self.counters["set_aside"] += 1
            self._applied_at = None
            if not np.any(ctrl.coef):
                return False
            ctrl.set_coefficients(np.zeros_like(ctrl.coef), 0)
            self._flying = NO_SOURCE
            return True
        version, coef, source, applied_at = self._aside
        self._aside = None
        if not np.any(coef):
            return False
        ctrl.set_coefficients(coef, version)
        self._flying, self._applied_at = source, applied_at
        self._flying_since_us = self._sample_us
        return True

    def apply_pending(self, t_s: float | None = None) -> int | None:
        """Apply the newest pending model; returns its version, or None if nothing new."""
        t = self._t if t_s is None else t_s
        if self._aside is not None:
            return None
        if t < self._pause_until:
            return None
        if self._pending is None:
            return None
        if (self.governance is not None and self.governance.judge_updates
                and not self._judge_pending(t)):
            return None
        pending, self._pending = self._pending, None
        self._replaced_at = t
        self._flying_since_us = self._sample_us
        self.controller.set_coefficients(pending[1], pending[0])
        self._flying = pending[2]
        self._since_proven.add((pending[2], pending[0]))
        self._applied_at = t
        self.counters["applied"] += 1
        return pending[0]

    def _alpha(self) -> float:
        return observer_alpha(self._observer_gain_1_s, self._window.period_s())

    def _judge_pending(self, t: float) -> bool:
        """Governance of a replacement: True to apply the pending model now; a model that
        is not better on the samples after its arrival is refused (``_pending`` cleared)."""
        gov = self.governance
        theta, y = self._window.since(self._pending_since_us, gov.max_wait_samples)
        if y.shape[0] < gov.holdout_samples:
            return False
        a = self._alpha()
        mse_new, mse_fly, mse_phys = mse_per_output_of(
            theta, y, [self._pending[1], self.controller.coef, None], a)
        score_new, score_fly = score(mse_new, gov.output_scale), score(mse_fly, gov.output_scale)
        urgent = score_fly > gov.urgent_ratio * score_new
        worst = worst_ratio(mse_new, mse_phys, gov.output_scale)
        verdict = {"version": self._pending[0], "t_s": round(t, 3), "n": int(y.shape[0]),
                   "score_new": round(score_new, 3), "score_flying": round(score_fly, 3),
                   "worst_output_vs_physics": round(worst, 3),
                   "rmse_new": np.round(np.sqrt(mse_new), 3).tolist(),
                   "rmse_flying": np.round(np.sqrt(mse_fly), 3).tolist(),
                   "rmse_physics": np.round(np.sqrt(mse_phys), 3).tolist()}
        better = (score_new < (1.0 - gov.replace_margin) * score_fly
                  and worst <= gov.output_limit_ratio)
        if not better:
            self.last_verdict = {**verdict, "decision": "refused: not better"}
            self.counters["refused_not_better"] += 1
            self._pending = None
            return False
        if not urgent and t - self._replaced_at < gov.min_dwell_s:
            if not self._pending_dwelled:
                self.counters["dwell_waits"] += 1
                self._pending_dwelled = True
            self.last_verdict = {**verdict, "decision": "waits: dwell"}
            return False
        if urgent and t - self._replaced_at < gov.min_dwell_s:
            self.counters["urgent_replacements"] += 1
        self.last_verdict = {**verdict, "decision": "applied"}
        return True

    def _prediction_watchdog(self, t_s: float) -> bool:
        """The flying model against physics over the sliding window; True on rollback."""
        gov = self.governance
        coef = self.controller.coef
        if not np.any(coef):
            return False
        theta, y = self._window.since(self._flying_since_us, gov.window_samples)
        if y.shape[0] < gov.holdout_samples:
            return False
        a = self._alpha()
        mse_model, mse_phys = mse_per_output_of(theta, y, [coef, None], a)
        ratio = score(mse_model, gov.output_scale) / max(score(mse_phys, gov.output_scale),
                                                        1e-12)
        worst = worst_ratio(mse_model, mse_phys, gov.output_scale)
        # A full window for a verdict by the margin; a model already ``urgent_ratio`` times
        # worse than physics (or one output ``output_limit_ratio`` times) is not given the
        # whole window to fly the vehicle off.
        limit = 1.0 + gov.worse_margin if y.shape[0] >= gov.min_window_samples else \
            gov.urgent_ratio
        if ratio <= limit and worst <= gov.output_limit_ratio:
            return False
        version = self.controller.model_version
        self._bad_versions.add((self._flying, version))
        self._bad_versions.update(self._since_proven)
        self._since_proven.clear()
        self.controller.set_coefficients(np.zeros_like(coef), 0)
        self._flying = NO_SOURCE
        self._proven = (0, np.zeros_like(coef), NO_SOURCE)
        self.counters["rollbacks"] += 1
        self.counters["prediction_rollbacks"] += 1
        self._event(t_s, f"model v{version} rolled back to physics: its prediction error "
                         f"is {ratio:.2f} x physics' (worst output {worst:.2f} x) over the "
                         f"last {y.shape[0]} samples")
        self._applied_at = None
        self._pause_until = t_s + (self.watchdog.cooldown_s if self.watchdog else 0.0)
        self._pending = None
        self._flying_since_us = self._sample_us
        return True

    def _event(self, t_s: float, text: str) -> None:
        self.events.append((t_s, text))
        self.n_events += 1

    def events_since(self, n: int) -> list[tuple[float, str]]:
        """The events after the first ``n`` (those still kept), oldest first."""
        new = min(self.n_events - int(n), len(self.events))
        return list(self.events)[len(self.events) - new:] if new > 0 else []

    def monitor(self, t_s: float, position_error_m: float) -> bool:
        """Feed the tracking error each period; True when it rolled a model back."""
        self._t = t_s
        if self.governance is not None and self._prediction_watchdog(t_s):
            return True
        wd = self.watchdog
        if wd is None or not np.isfinite(position_error_m):
            return False
        if self._applied_at is not None and t_s - self._applied_at > wd.watch_s:
            self._proven = (self.controller.model_version, self.controller.coef.copy(),
                            self._flying)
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
            self._flying = self._proven[2]
            self.counters["rollbacks"] += 1
            self._event(t_s, f"models {[v for _, v in bad]} rolled back to "
                             f"v{self._proven[0]}: position error {position_error_m:.2f} m")
            self._applied_at = None
            self._pause_until = t_s + wd.cooldown_s
            self._pending = None
            self._flying_since_us = self._sample_us
            return True
        return False
