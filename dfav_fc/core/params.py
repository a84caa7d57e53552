"""Vehicle parameters: the one typed, documented place for every physical constant.

The paper (Sec. 4.1) gives only mass, inertia, vane lever arms and g. The rest comes from
public ducted-fan simulator models (SHC09 / ductedfan4 Gazebo models; docs/model.md,
"Parameters not in the paper"), or was chosen here so that hover and forward flight trim with
margin; each field's metadata says which. ``docs/model.md`` renders this table.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field, fields

import numpy as np

PAPER = "paper Sec. 4.1"
# Not in the paper: the coherent set of public ducted-fan simulator models, see docs/model.md.
SIMULATORS = "SHC09/ductedfan4 simulator models, see docs/model.md"
CHOSEN = "chosen here (not in the paper), see docs/model.md"


def _p(default: float, unit: str, lo: float, hi: float, source: str, doc: str,
       uncertain: bool = True) -> float:
    """A parameter field with its unit, admissible bounds, source and meaning."""
    return field(default=default, metadata={
        "unit": unit, "bounds": (lo, hi), "source": source, "doc": doc, "uncertain": uncertain})


@dataclass(frozen=True)
class VehicleParams:
    """Physical parameters of the DFAV, SI units. Field order is the CasADi parameter order."""

    mass_kg: float = _p(1.6, "kg", 0.5, 5.0, PAPER, "vehicle mass m")
    ixx_kg_m2: float = _p(0.025, "kg m^2", 1e-3, 1.0, PAPER, "roll inertia I_xx")
    iyy_kg_m2: float = _p(0.025, "kg m^2", 1e-3, 1.0, PAPER, "pitch inertia I_yy")
    izz_kg_m2: float = _p(0.005, "kg m^2", 1e-4, 1.0, PAPER, "yaw inertia I_zz")
    l1_m: float = _p(0.17, "m", 0.01, 1.0, PAPER, "vane lever arm, roll/pitch (l_1)", False)
    l2_m: float = _p(0.06, "m", 0.01, 1.0, PAPER, "vane lever arm, yaw (l_2)", False)
    g_m_s2: float = _p(9.8, "m/s^2", 9.0, 10.5, PAPER, "gravitational acceleration g", False)
    rho_kg_m3: float = _p(1.225, "kg/m^3", 0.5, 1.5, SIMULATORS, "air density rho", False)
    a_wt_n_s2: float = _p(2.8964e-5, "N/(rad/s)^2", 1e-6, 1e-3, SIMULATORS,
                          "thrust coefficient A_wT: T = A_wT omega_r^2")
    k_ws_nm_s2: float = _p(5.7792e-7, "N m/(rad/s)^2", 0.0, 1e-4, SIMULATORS,
                           "fan torque coefficient k_ws: Q = k_ws omega_r^2")
    a_fd_m2: float = _p(0.0408, "m^2", 1e-3, 1.0, SIMULATORS, "fan disk area A_fd", False)
    i_fan_kg_m2: float = _p(3.7e-5, "kg m^2", 0.0, 1e-2, SIMULATORS, "fan rotor inertia I_f")
    a_cs_kg_m: float = _p(0.02, "N m/((m/s)^2 m rad)", 0.0, 1.0, SIMULATORS,
                          "vane force coefficient A_cs: M_cs = A_cs V_af^2 u_s2")
    a_ar_kg_m: float = _p(0.001994506394144456, "N m/(m/s)^2", 0.0, 1.0, SIMULATORS,
                          "anti-rotation coefficient A_ar = 2 rho A_fd k_ws / A_wT "
                          "(cancels fan torque at every hover thrust)")
    a_ld_kg_m: float = _p(0.034, "N/(m/s)^2", 0.0, 1.0, SIMULATORS, "duct lift coefficient A_Ld")
    a_dd_kg_m: float = _p(0.010, "N/(m/s)^2", 0.0, 1.0, SIMULATORS, "duct drag coefficient A_Dd")
    eps_d_m: float = _p(0.02, "m", -0.5, 0.5, CHOSEN,
                        "height of the duct aerodynamic centre above the CG (epsilon_D)")
    eps_drag_m: float = _p(0.03, "m", -0.5, 0.5, CHOSEN,
                           "height of the momentum-drag line above the CG (epsilon_drag)")
    zeta_ratio: float = _p(0.5, "1", 0.0, 1.0, CHOSEN,
                           "momentum-drag ratio zeta = (V_sx - V'_sx)/V_sx (Eq. 8)")
    a_lw_kg_m: float = _p(0.054, "N/((m/s)^2 rad)", 0.0, 1.0, SIMULATORS,
                          "half-wing lift slope A_Lw (lift = A_Lw V^2 sin(a) cos(a))")
    a_dw_kg_m: float = _p(0.0025, "N/(m/s)^2", 0.0, 1.0, SIMULATORS, "half-wing drag A_Dw")
    a_m_kg: float = _p(-0.001, "N m/((m/s)^2 rad)", -1.0, 1.0, CHOSEN,
                       "half-wing pitching-moment slope A_M (negative: statically stable)")
    l_w_m: float = _p(0.2, "m", 0.0, 2.0, CHOSEN,
                      "lever arm from B_z to each wing's aerodynamic centre (l_w)", False)
    wing_left_eff: float = _p(1.0, "1", 0.0, 1.0, CHOSEN,
                              "left wing effectiveness (0 = wing aerodynamics lost, Case 3)", False)
    wing_right_eff: float = _p(1.0, "1", 0.0, 1.0, CHOSEN,
                               "right wing effectiveness (0 = wing aerodynamics lost)", False)

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            lo, hi = f.metadata["bounds"]
            if not (isinstance(v, int | float) and math.isfinite(v)):
                raise ValueError(f"VehicleParams.{f.name} must be a finite number, got {v!r}")
            if not lo <= v <= hi:
                raise ValueError(
                    f"VehicleParams.{f.name}={v} outside [{lo}, {hi}] {f.metadata['unit']}")

    @staticmethod
    def names() -> tuple[str, ...]:
        return tuple(f.name for f in fields(VehicleParams))

    def to_vector(self) -> np.ndarray:
        """The CasADi parameter vector, in field order."""
        return np.array([getattr(self, n) for n in self.names()], dtype=float)

    def replace(self, **changes: float) -> VehicleParams:
        return dataclasses.replace(self, **changes)

    def perturbed(self, fraction: float, rng: np.random.Generator) -> VehicleParams:
        """Each uncertain parameter scaled by an independent factor U(1-f, 1+f) (paper Case 1).

        Parameters that are geometry or environment (lever arms, rho, g) stay exact; the result
        is clipped to each parameter's bounds.
        """
        if not 0.0 <= fraction < 1.0:
            raise ValueError(f"uncertainty fraction must be in [0, 1), got {fraction}")
        changes = {}
        for f in fields(self):
            if f.metadata["uncertain"]:
                lo, hi = f.metadata["bounds"]
                factor = rng.uniform(1.0 - fraction, 1.0 + fraction)
                changes[f.name] = float(np.clip(getattr(self, f.name) * factor, lo, hi))
        return dataclasses.replace(self, **changes)


@dataclass(frozen=True)
class ActuatorLimits:
    """Actuator ranges and first-order lags of the fan and the four vanes."""

    omega_r_max_rad_s: float = 1040.0  # T_max ~ 2 m g (simulator models, docs/model.md)
    delta_max_rad: float = 0.35        # vane deflection limit (simulator models, docs/model.md)
    tau_fan_s: float = 0.05            # fan speed lag (chosen; typical small BLDC + prop)
    tau_vane_s: float = 0.02           # vane servo lag (chosen; typical micro servo)

    def __post_init__(self) -> None:
        for name in ("omega_r_max_rad_s", "delta_max_rad"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"ActuatorLimits.{name} must be finite and > 0, got {v}")
        for name in ("tau_fan_s", "tau_vane_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"ActuatorLimits.{name} must be finite and >= 0, got {v}")

    def thrust_max_n(self, params: VehicleParams) -> float:
        return params.a_wt_n_s2 * self.omega_r_max_rad_s**2


def parameter_table_markdown() -> str:
    """The parameter table for docs/model.md, generated from the dataclass metadata."""
    rows = ["| name | default | unit | bounds | uncertain | source | meaning |",
            "|---|---|---|---|---|---|---|"]
    for f in fields(VehicleParams):
        m = f.metadata
        rows.append(f"| `{f.name}` | {f.default:g} | {m['unit']} | [{m['bounds'][0]:g}, "
                    f"{m['bounds'][1]:g}] | {'yes' if m['uncertain'] else 'no'} | {m['source']} "
                    f"| {m['doc']} |")
    return "\n".join(rows)
