"""Nonlinear disturbance observer of MPC-CFC (the paper's comparator, refs. [16, 17]).

d_hat = z + L x2,  z_dot = -L z - L (L x2 + f(x) + g(x) u), on x2 = (V_ned, omega_B):
for a constant lumped disturbance d on those rows, d_hat -> d with time constant 1/L. The
estimate is held constant over the MPC horizon (which is why it cannot follow disturbances
faster than the observer, the paper's argument).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from dfav_fc.core.codegen import BufferedFunction
from dfav_fc.core.model import NW, model_functions
from dfav_fc.core.params import VehicleParams

_DYN = [3, 4, 5, 9, 10, 11]


@dataclass(frozen=True)
class DobConfig:
    gain_1_s: float = 8.0        # L; discrete stability needs L * dt < 2
    limit: float = 20.0          # |d_hat| clamp (m/s^2, rad/s^2): a bad sample cannot explode

    def __post_init__(self) -> None:
        if not (np.isfinite(self.gain_1_s) and self.gain_1_s > 0):
            raise ValueError(f"DOB gain must be finite and > 0, got {self.gain_1_s}")


class DisturbanceObserver:
    """``correction(x, u) -> (12,)``: a model term added to the physics (learned-dob: the
    learned discrepancy), so the observer estimates only what that model leaves."""

    def __init__(self, params: VehicleParams, config: DobConfig | None = None,
                 correction: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None
                 ) -> None:
        self.params = params
        self.config = config or DobConfig()
        self.correction = correction
        # Its own buffers (one observer per controller, one controller per thread): the
        # model through CasADi's DM conversions took ~10x its evaluation.
        self._f = BufferedFunction(model_functions().f)
        self._p = params.to_vector()
        self._zero_wind = np.zeros(NW)
        self.z = np.zeros(6)
        self._initialised = False

    @property
    def estimate(self) -> np.ndarray:
        return self._d.copy() if self._initialised else np.zeros(6)

    def update(self, x: np.ndarray, u_prev: np.ndarray, dt_s: float) -> np.ndarray:
        """Advance over the last period (previous state, input applied since), then estimate.

        z_k = z_{k-1} + dt (-L z_{k-1} - L (L x2_{k-1} + f_bar)),  d_hat_k = z_k + L x2_k,
        with f_bar the trapezoidal mean of f(x_{k-1}, u) and f(x_k, u): the forward-Euler
        f(x_{k-1}) alone biases the estimate by dt/2 * df/dt on a manoeuvring vehicle.
        """
        lg = self.config.gain_1_s
        x = np.asarray(x, float)
        if not self._initialised:
            return self._start(x, u_prev)
        if not 0 < lg * dt_s < 2:
            raise ValueError(f"DOB unstable: L*dt = {lg * dt_s:.3f} (needs < 2)")
        xp = self._x_prev
        f = 0.5 * (self._xdot(xp, u_prev) + self._xdot(x, u_prev))[_DYN]
        if self.correction is not None:
            f = f + 0.5 * (self.correction(xp, u_prev) + self.correction(x, u_prev))[_DYN]
        self.z = self.z + dt_s * (-lg * self.z - lg * (lg * xp[_DYN] + f))
        self._x_prev = x.copy()
        self._u_last = np.asarray(u_prev, float).copy()
        self._d = np.clip(self.z + lg * x[_DYN], -self.config.limit, self.config.limit)
        return self._d.copy()

    def _xdot(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        return self._f(x, u, self._zero_wind, self._p)[0].ravel().copy()

    def hold(self, x: np.ndarray, u_prev: np.ndarray) -> np.ndarray:
        """Keep the estimate as it is while the vehicle may touch the ground, re-anchored
        at the state ``x``: when integration resumes (``update``) it goes on from this
        estimate, without a jump, instead of having integrated the ground's reaction."""
        x = np.asarray(x, float)
        if not self._initialised:
            return self._start(x, u_prev)
        self.z = self._d - self.config.gain_1_s * x[_DYN]
        self._x_prev = x.copy()
        self._u_last = np.asarray(u_prev, float).copy()
        return self._d.copy()

    def _start(self, x: np.ndarray, u_prev: np.ndarray) -> np.ndarray:
        self.z = -self.config.gain_1_s * x[_DYN]          # d_hat = 0 at start
        self._initialised = True
        self._x_prev = x.copy()
        self._u_last = np.asarray(u_prev, float).copy()
        self._d = np.zeros(6)
        return self._d.copy()

    def model_changed(self, old_correction: np.ndarray, new_correction: np.ndarray) -> None:
        """The model term changed (a learned model replaced, rolled back): bumpless.

        The observer integrated the old term; left alone, its estimate would need ~3/L to
        take up the difference, and meanwhile model + estimate, what the MPC predicts
        with, would be off by exactly that difference (a kick at every model update).
        Shifting the estimate by old - new keeps model + estimate continuous."""
        if not self._initialised:
            return
        delta = (np.asarray(old_correction, float) - np.asarray(new_correction, float))[_DYN]
        if not np.all(np.isfinite(delta)):
            return
        self.z = self.z + delta
        self._d = np.clip(self._d + delta, -self.config.limit, self.config.limit)

    def operating_point(self) -> tuple[np.ndarray, np.ndarray] | None:
        """(state, input) of the newest update: where a model change is evaluated."""
        return (self._x_prev.copy(), self._u_last.copy()) if self._initialised else None

    def reset(self) -> None:
        self.z = np.zeros(6)
        self._initialised = False
