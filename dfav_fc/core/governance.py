"""Learning governance: a learned model flies only while it predicts better than physics.

Why. A discrepancy model fitted on closed-loop data explains the data *of the controller
that flew them*. The feedback makes the control inputs functions of the state (hover:
``u12 ~ -K theta - K' q``), so an error of the vane effectiveness (the vane inputs are not
in the learner's library) is fitted as a state term, e.g. a pitch "spring"
``q_dot ~ -154 sin(theta)`` learned on 1.5 s of hover data where theta varied by 0.7 deg.
Flown, the model changes the controller's feedback, the relation it was fitted on no longer
holds, and the loop degrades slowly: the vehicle drifted off and fell 6-10 s after the
update (docs/learner.md, "Governance"). A position-error watchdog of a few seconds after
each update cannot see that. The model's own one-step prediction error can: it grows as
soon as the relation breaks, long before the position does.

So, per IMU-rate discrepancy sample (Eq. 12: measured target, library row), computed on
the control thread from the same measurements the learner gets (deterministic in
lockstep):

* **watchdog for as long as a model flies**: over a sliding window of the newest samples,
  the flying model's mean squared prediction error is compared with the physics
  baseline's (zero discrepancy: what the controller predicts without the model; for a
  controller with a disturbance observer, physics + that observer, and the model with
  the observer on its residual: ``mse_per_output``'s ``observer_alpha``). The
  score sums the outputs' errors in units of ``output_scale`` (what matters for the
  position). When the model's score is worse by ``worse_margin``, or any one output is
  ``output_limit_ratio`` times worse (each output floored by its scale, so outputs the
  model leaves alone compare 1:1), the flight returns to physics and the version is
  refused from then on. Before a full window, only a model already ``urgent_ratio`` times
  worse is rolled back;
* **replacement only if better** (``judge_updates``, off by default: see there): a new
  model waits in the gate until ``holdout_samples`` samples newer than its arrival (data
  it was not fitted on) show its score beats the flying model's by ``replace_margin`` (and
  no output ``output_limit_ratio`` times worse than physics); an update that does not is
  refused (counted: it fitted a transient, a gust);
* **dwell**: successive replacements are at least ``min_dwell_s`` apart, unless the
  divergence is large (the flying model's error is ``urgent_ratio`` times the new one's on
  those samples: a wing fault), so a gust cannot make the model chase it.

Pure: no threads, no clock; the gate (``dfav_fc.core.model_gate``) owns one.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

# At import, not in mse_per_output: imported lazily there, scipy.signal took 0.5-2.7 s on
# the control thread at the watchdog's first verdict, 0.25 s after the first model flew,
# and realtime flights were lost while the commands stood still (docs/reliability.md).
from scipy.signal import lfilter

N_OUT = 6


@dataclass(frozen=True)
class GovernanceConfig:
    # Replacement judged on post-arrival data, with the dwell (items b, c). Off by default:
    # measured, it refused the wing-fault recovery and cost tracking (docs/learner.md).
    judge_updates: bool = False
    window_samples: int = 200          # sliding window of the flying-model watchdog (2 s)
    min_window_samples: int = 50       # samples the flying model must have before a verdict
    worse_margin: float = 0.25         # roll back when model MSE > (1 + margin) x physics'
    holdout_samples: int = 25          # post-arrival samples a new model is judged on
    replace_margin: float = 0.05       # a new model must lower the MSE by this (relative)
    max_wait_samples: int = 150        # newest post-arrival samples a waiting model is judged on
    min_dwell_s: float = 2.0           # between two replacements ...
    urgent_ratio: float = 4.0          # ... unless the flying model is this much worse
    # Per output (m/s^2 x3, rad/s^2 x3): the prediction error that matters about as much
    # for the position as 0.05 m/s^2 of acceleration (about the sensors' noise). A roll or
    # pitch acceleration error tilts the thrust through the attitude loop (~0.2 s: 1 rad/s^2
    # ~ 0.2 m/s^2); a yaw error does not tilt it at all. Errors are compared in these
    # units, summed over the outputs, and each output's error is floored by its scale.
    output_scale: tuple[float, ...] = (0.05, 0.05, 0.05, 0.25, 0.25, 2.0)
    output_limit_ratio: float = 100.0  # any one output this much worse than physics: out
    def __post_init__(self) -> None:
        if not 10 <= self.min_window_samples <= self.window_samples <= 100_000:
            raise ValueError("need 10 <= min_window_samples <= window_samples <= 100000")
        if not 1 <= self.holdout_samples <= self.max_wait_samples <= self.window_samples:
            raise ValueError("need 1 <= holdout_samples <= max_wait_samples <= window_samples")
        for name in ("worse_margin", "replace_margin", "min_dwell_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and 0.0 <= v <= 100.0):
                raise ValueError(f"{name} must be in [0, 100], got {v}")
        for name in ("urgent_ratio", "output_limit_ratio"):
            v = getattr(self, name)
            if not (math.isfinite(v) and 1.0 <= v <= 1e6):
                raise ValueError(f"{name} must be in [1, 1e6], got {v}")
        if len(self.output_scale) != N_OUT or not all(
                math.isfinite(f) and f > 0 for f in self.output_scale):
            raise ValueError(f"output_scale needs {N_OUT} finite values > 0")


class PredictionWindow:
    """The newest discrepancy samples (t_us, library row, target), for model comparisons.

    Held in a ring written twice (at ``k`` and ``k + capacity``), so the newest samples are
    always one contiguous slice: ``since`` is a binary search and a copy, not a list built
    over the window at every control step (0.3-0.5 ms of the gate's per-step watchdog with
    the window as a deque of rows)."""

    def __init__(self, capacity: int) -> None:
        self.capacity = int(capacity)
        self._t = np.zeros(2 * self.capacity, dtype=np.int64)
        self._rows: np.ndarray | None = None      # (2 capacity, n_features), at the first add
        self._y = np.zeros((2 * self.capacity, N_OUT))
        self._next = 0                              # ring index of the next sample
        self._n = 0                                 # samples held (<= capacity)

    def __len__(self) -> int:
        return self._n

    def _newest(self) -> slice:
        """Where the samples held are, oldest first (one contiguous slice)."""
        end = self._next + self.capacity          # the newest is at next - 1 (+ capacity)
        return slice(end - self._n, end)

    def add(self, t_us: int, row: np.ndarray, target: np.ndarray) -> bool:
        row = np.asarray(row, dtype=float).ravel()
        target = np.asarray(target, dtype=float).ravel()
        if not (np.all(np.isfinite(row)) and np.all(np.isfinite(target))):
            return False
        if self._n and int(t_us) <= int(self._t[self._next - 1 + self.capacity]):
            return False                            # not newer than the newest held
        if self._rows is None:
            self._rows = np.zeros((2 * self.capacity, row.size))
        elif self._rows.shape[1] != row.size:
            raise ValueError(f"library row of {row.size} features, the window holds "
                             f"{self._rows.shape[1]}")
        k = self._next
        for i in (k, k + self.capacity):
            self._t[i], self._rows[i], self._y[i] = int(t_us), row, target
        self._next = (k + 1) % self.capacity
        self._n = min(self._n + 1, self.capacity)
        return True

    def since(self, t_us: int, n_max: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(rows, targets) of the samples newer than ``t_us`` (the newest ``n_max``).

        Views into the ring, not copies (the gate reads 200 x n_features of them every
        control period): valid until the next :meth:`add`, and not to be written."""
        if not self._n:
            return np.zeros((0, 0)), np.zeros((0, N_OUT))
        sl = self._newest()
        start = sl.start + int(np.searchsorted(self._t[sl], int(t_us), side="right"))
        if n_max is not None:
            start = max(start, sl.stop - int(n_max))
        if start >= sl.stop:
            return np.zeros((0, 0)), np.zeros((0, N_OUT))
        rows, y = self._rows[start:sl.stop], self._y[start:sl.stop]
        rows.flags.writeable = y.flags.writeable = False   # a view: the caller reads only
        return rows, y

    def period_s(self) -> float:
        """Mean spacing of the samples held (s); nan with fewer than two."""
        if self._n < 2:
            return math.nan
        t = self._t[self._newest()]
        return (int(t[-1]) - int(t[0])) * 1e-6 / (self._n - 1)

    def clear(self) -> None:
        self._n = self._next = 0


def mse_per_output(theta: np.ndarray, y: np.ndarray, coef_flat: np.ndarray | None,
                   observer_alpha: float = 0.0) -> np.ndarray:
    """Mean squared one-step prediction error per output; ``None`` = physics alone.

    ``observer_alpha`` > 0: the controller also flies a disturbance observer on what the
    model leaves (MPC-CFC, learned-dob), so its prediction of sample k is the model plus
    the observer's estimate from the samples before k. The observer's error dynamics are
    first order (``dfav_fc.core.dob``: d_hat' = L (d - d_hat)), so that estimate is the
    exponential average of the residuals, ``alpha = 1 - exp(-L dt)`` per sample. Judged
    so, a model counts only for what the observer cannot follow on its own."""
    return mse_per_output_of(theta, y, [coef_flat], observer_alpha)[0]


def mse_per_output_of(theta: np.ndarray, y: np.ndarray,
                      coefs: list[np.ndarray | None], observer_alpha: float = 0.0
                      ) -> list[np.ndarray]:
    """:func:`mse_per_output` of several models on the same window, in one pass: their
    residuals side by side through one filter and one mean. Each column is filtered and
    summed on its own, in the same order, so each model gets the bits it gets alone (the
    gate judges two or three models every control period)."""
    if y.shape[0] == 0:
        return [np.full(N_OUT, np.nan) for _ in coefs]
    y = np.asarray(y, dtype=float)
    r = np.empty((y.shape[0], N_OUT * len(coefs)))
    for i, coef_flat in enumerate(coefs):
        if coef_flat is None:
            r[:, i * N_OUT:(i + 1) * N_OUT] = y
        else:
            coef = np.asarray(coef_flat, dtype=float).reshape(N_OUT, -1).T  # (n_features, 6)
            r[:, i * N_OUT:(i + 1) * N_OUT] = y - theta @ coef
    if observer_alpha <= 0.0:
        mse = np.mean(r ** 2, axis=0)
    elif r.shape[0] < 2:
        mse = np.full(r.shape[1], np.nan)
    else:
        a = float(observer_alpha)
        # est_k = (1 - a) est_{k-1} + a r_k, started at the first residual (the observer
        # has been running before the window); the prediction of r_k is est_{k-1}.
        est, _ = lfilter([a], [1.0, -(1.0 - a)], r[1:], axis=0, zi=((1.0 - a) * r[:1]))
        err = np.empty_like(r[1:])
        err[0] = r[1] - r[0]
        err[1:] = r[2:] - est[:-1]
        mse = np.mean(err ** 2, axis=0)
    return [mse[i * N_OUT:(i + 1) * N_OUT] for i in range(len(coefs))]


def observer_alpha(gain_1_s: float | None, period_s: float) -> float:
    """Per-sample weight of the observer's exponential average; 0 without an observer."""
    if not gain_1_s or not (math.isfinite(period_s) and period_s > 0):
        return 0.0
    return 1.0 - math.exp(-float(gain_1_s) * period_s)


def score(mse: np.ndarray, output_scale: np.ndarray) -> float:
    """One number per model: the outputs' MSEs in units of their scale, summed."""
    return float(np.sum(mse / np.asarray(output_scale, dtype=float) ** 2))


def worst_ratio(mse_a: np.ndarray, mse_b: np.ndarray, output_scale: np.ndarray) -> float:
    """max over outputs of (MSE_a + floor^2) / (MSE_b + floor^2): how much worse a is."""
    f2 = np.asarray(output_scale, dtype=float) ** 2
    return float(np.max((mse_a + f2) / (mse_b + f2)))
