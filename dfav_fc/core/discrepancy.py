"""Discrepancy data (paper Eq. 12): measured minus modelled forces and moments, per sample.

Translational part: the accelerometer measures specific force ``F_B / m`` directly, so the
residual ``a_meas - F_B_model(x, u, wind=0; nominal) / m_nom`` needs no differentiation.
Angular part: no sensor measures angular acceleration; it is the derivative of the gyro,
estimated by a three-point (central) difference, low-pass filtered (``AngularAccelEstimator``).

Time alignment: a central difference over samples k-2, k-1, k estimates the derivative AT
sample k-1, so every ``DiscrepancySample`` is emitted one sample late and refers to sample
k-1: its state, input, accelerometer reading and model value are all those of k-1. The
low-pass runs on the part of the difference quotient the model does not explain
(quotient - model); filtering both equally cancels the filter's lag on the known dynamics,
so only the slowly varying discrepancy (and the noise) sees the filter.

Everything here is pure numpy/CasADi; the ring buffer never allocates after construction.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import NamedTuple

import casadi as ca
import numpy as np

from dfav_fc.core.codegen import BufferedFunction
from dfav_fc.core.library import N_OUT
from dfav_fc.core.model import NU, NX, aero, state_derivative
from dfav_fc.core.params import VehicleParams


@dataclass(frozen=True)
class Measurement:
    """One synchronous measurement as the control loop sees it (SI units, body FRD)."""

    t_us: int
    x: np.ndarray                       # estimated state (12)
    u: np.ndarray                       # input applied since this sample (4), nominal model units
    specific_force_frd_m_s2: np.ndarray  # accelerometer (3)
    gyro_frd_rad_s: np.ndarray           # gyro (3)


@dataclass(frozen=True)
class DiscrepancySample:
    """Eq. 12 residual at time t_us: targets in ``library.OUTPUT_NAMES`` order."""

    t_us: int
    x: np.ndarray
    u: np.ndarray
    target: np.ndarray   # (6): [a_frd residual (m/s^2), omega_dot residual (rad/s^2)]


class _NominalModel:
    """Own CasADi functions (from the shared expressions) so threads never share one object."""

    def __init__(self, params: VehicleParams) -> None:
        x = ca.SX.sym("x", NX)
        u = ca.SX.sym("u", NU)
        pv = ca.DM(params.to_vector())
        zero_wind = ca.SX.zeros(3)
        spec_force = aero(x, u, zero_wind, pv).force_frd / params.mass_kg
        rate_dot = state_derivative(x, u, zero_wind, pv)[9:12]
        self.fn = BufferedFunction(ca.Function("nominal_residual_model", [x, u],
                                               [ca.densify(spec_force), ca.densify(rate_dot)]))

    def __call__(self, x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        sf, wd = self.fn(x, u)
        return sf.ravel().copy(), wd.ravel().copy()


def _nominal_model(params: VehicleParams) -> _NominalModel:
    # A new one per call: each holds the buffers it evaluates in, so a shared one would
    # not be thread-safe (the per-sample path, DiscrepancyEstimator, keeps its own).
    return _NominalModel(params)


def translational_residual_m_s2(x: np.ndarray, u: np.ndarray,
                                specific_force_frd_m_s2: np.ndarray,
                                params: VehicleParams) -> np.ndarray:
    """a_meas - F_B(x, u, wind=0; nominal) / m_nom, body FRD, m/s^2 (no differentiation)."""
    sf_model, _ = _nominal_model(params)(np.asarray(x, float), np.asarray(u, float))
    return np.asarray(specific_force_frd_m_s2, dtype=float) - sf_model


def model_angular_accel_rad_s2(x: np.ndarray, u: np.ndarray,
                               params: VehicleParams) -> np.ndarray:
    """omega_dot of the nominal model with zero wind (Eq. 4), rad/s^2."""
    return _nominal_model(params)(np.asarray(x, float), np.asarray(u, float))[1]


@dataclass(frozen=True)
class AngularAccelConfig:
    """Gyro differentiation: first-order low-pass cutoff and the longest usable sample gap."""

    cutoff_hz: float = 15.0
    max_gap_us: int = 50_000

    def __post_init__(self) -> None:
        if not (math.isfinite(self.cutoff_hz) and self.cutoff_hz > 0):
            raise ValueError(f"cutoff must be finite and > 0 Hz, got {self.cutoff_hz}")
        if self.max_gap_us <= 0:
            raise ValueError(f"max gap must be > 0 us, got {self.max_gap_us}")


class AngularAccelEstimator:
    """Filtered central difference of the gyro; needs three consecutive samples.

    ``update(t_k, w_k, known_k)`` returns ``(t_{k-1}, omega_dot(t_{k-1}))`` or None. The
    non-uniform three-point formula is exact for quadratics, so jitter in the sample times
    does not bias it. ``known_k`` (e.g. the nominal model's omega_dot at sample k) is
    subtracted before the low-pass and added back after, so only the unexplained part is
    filtered (and lagged). A gap > max_gap, a non-increasing time or a non-finite value
    restarts the chain: differences across a gap are not derivatives.
    """

    def __init__(self, config: AngularAccelConfig | None = None) -> None:
        self.config = config or AngularAccelConfig()
        self.reset()

    def reset(self) -> None:
        self._t: list[int] = []
        self._w: list[np.ndarray] = []
        self._known: list[np.ndarray] = []
        self._filtered: np.ndarray | None = None

    def update(self, t_us: int, gyro_frd_rad_s: np.ndarray,
               known_rad_s2: np.ndarray | None = None) -> tuple[int, np.ndarray] | None:
        w = np.asarray(gyro_frd_rad_s, dtype=float)
        known = np.zeros(3) if known_rad_s2 is None else np.asarray(known_rad_s2, float)
        if w.shape != (3,) or known.shape != (3,):
            raise ValueError(f"gyro and known value must be (3,), got {w.shape}, {known.shape}")
        if not (np.isfinite(w).all() and np.isfinite(known).all()):
            self.reset()
            return None
        if self._t and (t_us <= self._t[-1] or t_us - self._t[-1] > self.config.max_gap_us):
            self.reset()
        self._t.append(int(t_us))
        self._w.append(w)
        self._known.append(known)
        if len(self._t) < 3:
            return None
        del self._t[:-3], self._w[:-3], self._known[:-3]
        t0, t1, t2 = self._t
        h1, h2 = (t1 - t0) * 1e-6, (t2 - t1) * 1e-6
        w0, w1, w2 = self._w
        raw = (-h2 / (h1 * (h1 + h2)) * w0 + (h2 - h1) / (h1 * h2) * w1
               + h1 / (h2 * (h1 + h2)) * w2)
        unexplained = raw - self._known[1]
        if self._filtered is None:
            self._filtered = unexplained   # start without a transient
        else:
            a = 1.0 - math.exp(-2.0 * math.pi * self.config.cutoff_hz * 0.5 * (h1 + h2))
            self._filtered = self._filtered + a * (unexplained - self._filtered)
        return t1, self._known[1] + self._filtered


class DiscrepancyEstimator:
    """Measurements -> Eq. 12 samples, one sample late (see the module docstring)."""

    def __init__(self, params: VehicleParams, config: AngularAccelConfig | None = None) -> None:
        self.params = params
        self._model = _NominalModel(params)    # its own CasADi objects: one per thread
        self._accel = AngularAccelEstimator(config)
        # The last samples the gyro differentiator holds: the centre one becomes the output.
        self._recent: deque[tuple[int, np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = \
            deque(maxlen=3)

    def reset(self) -> None:
        self._accel.reset()
        self._recent.clear()

    def update(self, m: Measurement) -> DiscrepancySample | None:
        x = np.asarray(m.x, dtype=float)
        u = np.asarray(m.u, dtype=float)
        sf = np.asarray(m.specific_force_frd_m_s2, dtype=float)
        if x.shape != (NX,) or u.shape != (NU,) or sf.shape != (3,):
            raise ValueError(f"measurement shapes x {x.shape}, u {u.shape}, accel {sf.shape}")
        if not (np.isfinite(x).all() and np.isfinite(u).all() and np.isfinite(sf).all()):
            self.reset()
            return None
        sf_model, wd_model = self._model(x, u)
        out = self._accel.update(m.t_us, m.gyro_frd_rad_s, wd_model)
        self._recent.append((int(m.t_us), x, u, sf - sf_model, wd_model))
        if out is None:
            return None
        t_c, omega_dot = out
        t_r, x_c, u_c, trans_res, wd_c = self._recent[-2]
        if t_r != t_c:  # cannot happen unless the two chains disagree: refuse, do not guess
            self.reset()
            return None
        target = np.concatenate((trans_res, omega_dot - wd_c))
        return DiscrepancySample(t_c, x_c, u_c, target)


@dataclass(frozen=True)
class BufferConfig:
    capacity: int = 20_000
    max_gap_us: int = 50_000

    def __post_init__(self) -> None:
        if self.capacity < 1 or self.max_gap_us <= 0:
            raise ValueError("buffer capacity must be >= 1 and max gap > 0 us")


class BufferWindow(NamedTuple):
    """Read-only views, oldest first; valid until the next push (copy to keep)."""

    t_us: np.ndarray       # (n,) int64
    features: np.ndarray   # (n, n_features)
    targets: np.ndarray    # (n, 6)


class DiscrepancyBuffer:
    """Bounded ring buffer of (t_us, Theta row, target), preallocated.

    Each row is written twice (at i and i + capacity), so any window of the newest n <=
    capacity rows is one contiguous slice: ``window``/``all`` return views, no copies.
    ``push`` drops and counts non-finite rows, gaps > max_gap (the row after a gap is
    dropped and starts a new segment: it has no trustworthy predecessor) and non-increasing
    (stale, duplicated, reordered) timestamps.
    """

    COUNTER_NAMES = ("accepted", "dropped_nonfinite", "dropped_gap", "dropped_stale")

    def __init__(self, n_features: int, config: BufferConfig | None = None,
                 n_targets: int = N_OUT) -> None:
        self.config = config or BufferConfig()
        cap = self.config.capacity
        self.n_features = n_features
        self._t = np.zeros(2 * cap, dtype=np.int64)
        self._f = np.zeros((2 * cap, n_features))
        self._y = np.zeros((2 * cap, n_targets))
        self._head = 0          # next write index in [0, cap)
        self._len = 0
        self._last_t: int | None = None
        self._counters = dict.fromkeys(self.COUNTER_NAMES, 0)
        self.total_accepted = 0  # monotonic sample counter (survives wrap-around)

    def __len__(self) -> int:
        return self._len

    @property
    def capacity(self) -> int:
        return self.config.capacity

    @property
    def counters(self) -> dict[str, int]:
        return dict(self._counters)

    def clear(self) -> None:
        self._head = self._len = 0
        self._last_t = None

    def push(self, t_us: int, features: np.ndarray, target: np.ndarray) -> bool:
        f = np.asarray(features, dtype=float)
        y = np.asarray(target, dtype=float)
        if f.shape != (self.n_features,) or y.shape != (self._y.shape[1],):
            raise ValueError(f"row shapes {f.shape}, {y.shape} do not match the buffer")
        if not (np.isfinite(f).all() and np.isfinite(y).all()):
            self._counters["dropped_nonfinite"] += 1
            return False
        t = int(t_us)
        if self._last_t is not None:
            if t <= self._last_t:
                self._counters["dropped_stale"] += 1
                return False
            if t - self._last_t > self.config.max_gap_us:
                self._counters["dropped_gap"] += 1
                self._last_t = t
                return False
        self._last_t = t
        cap = self.capacity
        for i in (self._head, self._head + cap):
            self._t[i] = t
            self._f[i] = f
            self._y[i] = y
        self._head = (self._head + 1) % cap
        self._len = min(self._len + 1, cap)
        self._counters["accepted"] += 1
        self.total_accepted += 1
        return True

    def window(self, n: int) -> BufferWindow:
        """The newest min(n, len) rows, oldest first."""
        n = max(0, min(int(n), self._len))
        # Slot k and k + capacity hold the same row, so the newest n rows, slots
        # head-n .. head-1 (mod capacity), are the contiguous mirror range below.
        end = self._head + self.capacity
        views = []
        for arr in (self._t, self._f, self._y):
            v = arr[end - n:end]
            v.flags.writeable = False
            views.append(v)
        return BufferWindow(*views)

    def all(self) -> BufferWindow:
        return self.window(self._len)
