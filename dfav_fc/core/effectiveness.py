"""Control effectiveness of a learned model: does each input still act as physics says?

Why: closed-loop data confound an input with the state the feedback makes it follow. In
hover the thrust command barely varies, so the constant and the ``T`` column of the
library are nearly collinear, and a fit may split a small offset into a large pair
(``-9.8 + 0.625 T`` on the vertical acceleration at 15.7 N of thrust). The prediction on
the data is fine; the slope is not: 0.625 per N is more than the 1/m = 0.617 the physics
gives, so the model believes that more thrust no longer lifts the vehicle, and the MPC
flies that belief into the ground (realtime flights with ``--learned-models apply``,
docs/learner.md). A learned sign flip of a control effectiveness is the one model error
feedback cannot survive (why the vane inputs are excluded from the library by default).

The check: at probe states around hover, for each input, on the outputs it mainly drives
(at least 30 % of its largest effect in physics), the effectiveness of physics + learned
correction must stay within ``[lo, hi]`` times physics'. The study's parametric
uncertainty (30 %) moves it within about 0.54-1.86; the default band is [0.5, 2].
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from dfav_fc.core.codegen import DenseBuffered
from dfav_fc.core.library import OUTPUT_NAMES, Library, discrepancy_xdot
from dfav_fc.core.model import INPUT_NAMES, NU, NX, model_functions
from dfav_fc.core.mpc import DYN_ROWS
from dfav_fc.core.params import ActuatorLimits, VehicleParams
from dfav_fc.core.trim import trim_hover


@dataclass(frozen=True)
class EffectivenessBand:
    lo: float = 0.5
    hi: float = 2.0
    main_share: float = 0.3            # rows with >= this share of an input's largest effect

    def __post_init__(self) -> None:
        if not (0.0 < self.lo < 1.0 < self.hi < 100.0):
            raise ValueError(f"need 0 < lo < 1 < hi < 100, got {self.lo}, {self.hi}")
        if not 0.0 < self.main_share <= 1.0:
            raise ValueError(f"main_share must be in (0, 1], got {self.main_share}")


def probe_points(params: VehicleParams, limits: ActuatorLimits | None = None
                 ) -> list[tuple[np.ndarray, np.ndarray]]:
    """Hover trim, tilted +-0.2 rad, moving +-2 m/s, thrust +-20 %: where a model flies."""
    tr = trim_hover(params, limits)
    pts = [(tr.x.copy(), tr.u.copy())]
    for i, v in ((6, 0.2), (6, -0.2), (7, 0.2), (7, -0.2), (3, 2.0), (4, -2.0), (5, 1.0)):
        x = tr.x.copy()
        x[i] += v
        pts.append((x, tr.u.copy()))
    for f in (0.8, 1.2):
        u = tr.u.copy()
        u[0] *= f
        pts.append((tr.x.copy(), u))
    return pts


class EffectivenessCheck:
    """``violation(coef)``: why a model's control effectiveness is implausible, or None."""

    def __init__(self, library: Library, params: VehicleParams,
                 limits: ActuatorLimits | None = None,
                 band: EffectivenessBand | None = None) -> None:
        self.band = band or EffectivenessBand()
        x = ca.SX.sym("x", NX)
        u = ca.SX.sym("u", NU)
        c = ca.SX.sym("coef", library.n_features * len(OUTPUT_NAMES))
        pv = ca.DM(params.to_vector())
        phys = model_functions().f(x, u, ca.SX.zeros(3), pv)
        corr = discrepancy_xdot(x, u, c, library)
        rows = list(DYN_ROWS)
        self._b_corr = ca.Function("effectiveness_corr", [x, u, c],
                                   [ca.jacobian(corr, u)[rows, :]])
        b_phys = ca.Function("effectiveness_phys", [x, u], [ca.jacobian(phys, u)[rows, :]])
        self._points = probe_points(params, limits)
        self._phys = [np.asarray(b_phys(xp, up)) for xp, up in self._points]
        # On numpy buffers: through CasADi's DM conversions each of the ten probes took
        # ~0.24 ms, a sixth of a learner's recovery.
        self._b_corr_dense = DenseBuffered(self._b_corr)

    def correction_at(self, k: int, coef_flat: np.ndarray) -> np.ndarray:
        """The learned correction's input Jacobian (dynamic rows) at probe point ``k``;
        valid until the next call."""
        xp, up = self._points[k]
        return self._b_corr_dense(xp, up, coef_flat)

    def violation(self, coef_flat: np.ndarray) -> str | None:
        b = self.band
        for k, bp in enumerate(self._phys):
            bc = self.correction_at(k, coef_flat)
            for j in range(bp.shape[1]):
                col = np.abs(bp[:, j])
                top = float(col.max())
                if top <= 0.0:
                    continue
                for i in np.flatnonzero(col >= b.main_share * top):
                    ratio = float((bp[i, j] + bc[i, j]) / bp[i, j])
                    if not b.lo <= ratio <= b.hi:
                        return (f"{INPUT_NAMES[j]}'s effect on {OUTPUT_NAMES[i]} would be "
                                f"{ratio:.2f} x physics' (allowed {b.lo:g}-{b.hi:g}; probe "
                                f"state {k})")
        return None
