"""The learned discrepancy as the MPC sees it: the SINDy library behind ``Discrepancy``."""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

import casadi as ca

from dfav_fc.core.library import N_OUT, Library
from dfav_fc.core.model import rotation_body_to_ned

# Soft bound of the correction the MPC will believe (m/s^2 x3, rad/s^2 x3): c tanh(g / c)
# is g within a few per cent below c/3 and can never exceed c, so a learned model that
# extrapolates badly between two updates cannot take over the physics. Same values as the
# learner gate's probe limits.
CORRECTION_BOUND = (6.0, 6.0, 6.0, 30.0, 30.0, 30.0)


@dataclass(frozen=True)
class LibraryDiscrepancy:
    """x_dot += bounded discrepancy_xdot(x, u, coef); coef = column-major (n_features, 6)."""

    library: Library
    bound: tuple[float, ...] = CORRECTION_BOUND

    @property
    def n_coef(self) -> int:
        return self.library.n_features * N_OUT

    @property
    def key(self) -> str:
        """Cache key: the feature set and the nominal constants it was built with."""
        text = "|".join(self.library.names) + repr(self.library.nominal) + repr(self.bound)
        return "library:" + hashlib.sha256(text.encode()).hexdigest()[:16]

    def xdot_correction(self, x: ca.SX, u: ca.SX, coef: ca.SX) -> ca.SX:
        n_f = self.library.n_features
        out = ca.reshape(coef, n_f, N_OUT).T @ self.library.casadi(x, u)
        c = ca.DM(self.bound)
        out = c * ca.tanh(out / c)
        r_nb = rotation_body_to_ned(x[6], x[7], x[8])
        return ca.vertcat(ca.SX.zeros(3), r_nb @ out[0:3], ca.SX.zeros(3), out[3:6])
