"""The learned discrepancy as the MPC sees it: the SINDy library behind ``Discrepancy``."""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

import casadi as ca

from dfav_fc.core.library import N_OUT, Library, discrepancy_xdot


@dataclass(frozen=True)
class LibraryDiscrepancy:
    """x_dot += discrepancy_xdot(x, u, coef) with coef = column-major (n_features, 6)."""

    library: Library

    @property
    def n_coef(self) -> int:
        return self.library.n_features * N_OUT

    @property
    def key(self) -> str:
        """Cache key: the feature set and the nominal constants it was built with."""
        text = "|".join(self.library.names) + repr(self.library.nominal)
        return "library:" + hashlib.sha256(text.encode()).hexdigest()[:16]

    def xdot_correction(self, x: ca.SX, u: ca.SX, coef: ca.SX) -> ca.SX:
        return discrepancy_xdot(x, u, coef, self.library)
