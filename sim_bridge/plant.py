"""The true plant: the shared CasADi model with its own parameters, wind, faults and actuators.

It integrates with fixed-step RK4 at ``dt_s`` (500 Hz by default) and sub-steps under any
slower control period, so results do not depend on how often the controller talks to it.
Commands are actuator-level (fan speed, four vane deflections), as on the real vehicle; they
pass a first-order lag and the actuator limits. Garbage in raises ``PlantInputError`` before
anything is integrated.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from dfav_fc.core.actuators import ForwardMap
from dfav_fc.core.codegen import BufferedFunction
from dfav_fc.core.model import NX, model_functions
from dfav_fc.core.params import ActuatorLimits, VehicleParams
from sim_bridge.wind import Wind, WindConfig


class PlantInputError(ValueError):
    """An actuator command or state the plant refuses to integrate."""


@dataclass(frozen=True)
class FaultConfig:
    """Case 3: one wing's aerodynamics lost from ``time_s`` on."""

    time_s: float = 3.0
    wing: str = "right"   # 'left' | 'right'

    def __post_init__(self) -> None:
        if self.wing not in ("left", "right"):
            raise ValueError(f"fault wing must be 'left' or 'right', got {self.wing!r}")
        if not (math.isfinite(self.time_s) and self.time_s >= 0):
            raise ValueError(f"fault time must be finite and >= 0 s, got {self.time_s}")


@dataclass(frozen=True)
class PlantConfig:
    """Everything that makes the true plant differ from the controller's nominal model."""

    params: VehicleParams = field(default_factory=VehicleParams)
    limits: ActuatorLimits = field(default_factory=ActuatorLimits)
    wind: WindConfig = field(default_factory=lambda: WindConfig(dryden=None, sinusoid=False))
    fault: FaultConfig | None = None
    dt_s: float = 0.002
    seed: int = 0
    ground_z_ned_m: float | None = None   # None: no ground; else a flat floor at this NED z

    def __post_init__(self) -> None:
        if not (math.isfinite(self.dt_s) and 0 < self.dt_s <= 0.002 + 1e-12):
            raise ValueError(f"plant step must be in (0, 0.002] s (>= 500 Hz), got {self.dt_s}")


@dataclass(frozen=True)
class ActuatorCommand:
    omega_r_rad_s: float
    delta_rad: tuple[float, float, float, float]


def _finite_vector(name: str, v: np.ndarray, n: int) -> np.ndarray:
    a = np.asarray(v, dtype=float)
    if a.shape != (n,):
        raise PlantInputError(f"{name} must have shape ({n},), got {a.shape}")
    if not np.isfinite(a).all():
        raise PlantInputError(f"{name} contains NaN or Inf: {a}")
    return a


_ZERO_STATE = np.zeros(NX)


class Plant:
    """The virtual vehicle's physics. Deterministic for a given config (and seed)."""

    def __init__(self, config: PlantConfig) -> None:
        self.config = config
        # Called on numpy buffers of their own: through CasADi's DM conversions one RK4
        # step cost ~10x its evaluation (the plant was most of a lockstep flight's time).
        self._rk4 = BufferedFunction(model_functions().rk4)
        self._forces = BufferedFunction(model_functions().forces)
        self._forward = ForwardMap(config.params)
        self._valid: tuple[ActuatorCommand, float, np.ndarray] | None = None
        self._p_healthy = config.params.to_vector()
        if config.fault is not None:
            eff = "wing_right_eff" if config.fault.wing == "right" else "wing_left_eff"
            self._p_fault = config.params.replace(**{eff: 0.0}).to_vector()
        else:
            self._p_fault = self._p_healthy
        self.reset(np.zeros(NX))

    def reset(self, x0: np.ndarray, omega_r_rad_s: float = 0.0,
              delta_rad: np.ndarray | None = None) -> None:
        """Set state and actuator positions; time back to zero; wind restarted (same seed)."""
        self.x = _finite_vector("initial state", x0, NX).copy()
        self.omega_r_rad_s = float(omega_r_rad_s)
        self.delta_rad = np.zeros(4) if delta_rad is None else _finite_vector(
            "initial delta", delta_rad, 4).copy()
        self.t_s = 0.0
        self._steps = 0
        self.wind = Wind(self.config.wind, self.config.seed)
        self._wind_now = self.wind.at(0.0)

    @property
    def faulted(self) -> bool:
        f = self.config.fault
        return f is not None and self.t_s >= f.time_s

    @property
    def params_vector(self) -> np.ndarray:
        return self._p_fault if self.faulted else self._p_healthy

    def validate(self, cmd: ActuatorCommand) -> tuple[float, np.ndarray]:
        # A command is immutable and held for many steps (5 a control period): checked once.
        if self._valid is not None and self._valid[0] is cmd:
            return self._valid[1], self._valid[2]
        lim = self.config.limits
        w = float(cmd.omega_r_rad_s)
        d = _finite_vector("vane deflections", np.asarray(cmd.delta_rad, dtype=float), 4)
        if not math.isfinite(w):
            raise PlantInputError(f"fan speed is not finite: {w}")
        if not 0.0 <= w <= lim.omega_r_max_rad_s:
            raise PlantInputError(
                f"fan speed {w:.3f} rad/s outside [0, {lim.omega_r_max_rad_s}] rad/s")
        if (np.abs(d) > lim.delta_max_rad + 1e-12).any():
            raise PlantInputError(
                f"vane deflection {d} outside +-{lim.delta_max_rad} rad")
        d.setflags(write=False)
        self._valid = (cmd, w, d)
        return w, d

    def inputs(self) -> np.ndarray:
        """Model input produced by the current actuator positions (true parameters)."""
        return self._forward(np.empty(4), self.omega_r_rad_s, self.delta_rad)

    def step(self, cmd: ActuatorCommand, duration_s: float) -> np.ndarray:
        """Hold ``cmd`` for ``duration_s`` (a multiple of dt_s), return the new state."""
        w_cmd, d_cmd = self.validate(cmd)
        dt = self.config.dt_s
        if not (math.isfinite(duration_s) and duration_s > 0):
            raise PlantInputError(f"step duration must be finite and > 0, got {duration_s}")
        n_sub = max(1, round(duration_s / dt))
        if abs(n_sub * dt - duration_s) > 1e-9:
            raise PlantInputError(f"step {duration_s} s is not a multiple of dt {dt} s")
        lim = self.config.limits
        a_fan = 1.0 - math.exp(-dt / lim.tau_fan_s) if lim.tau_fan_s > 0 else 1.0
        a_vane = 1.0 - math.exp(-dt / lim.tau_vane_s) if lim.tau_vane_s > 0 else 1.0
        # The RK4's own input buffers, written in place (the same evaluation as calling it).
        x_in, u_in, wind_in, p_in, dt_in = self._rk4.args
        dt_in[0] = dt
        with np.errstate(invalid="ignore"):
            for _ in range(n_sub):
                self.omega_r_rad_s += a_fan * (w_cmd - self.omega_r_rad_s)
                self.delta_rad = self.delta_rad + a_vane * (d_cmd - self.delta_rad)
                self._forward(u_in, self.omega_r_rad_s, self.delta_rad)
                self._wind_now = self.wind.at(self.t_s)
                wind_in[:] = self._wind_now
                p_in[:] = self.params_vector
                x_in[:] = self.x
                x_next = self._rk4.evaluate()[0].ravel().copy()
                # x . 0 is NaN exactly when some x_i is NaN or Inf: np.isfinite(x).all() in
                # a fifth of its time (this runs 25 times a control period); the errstate
                # keeps that NaN from warning
                if not math.isfinite(x_next @ _ZERO_STATE):
                    raise FloatingPointError(f"plant state became non-finite at t={self.t_s:.3f} s")
                self.x = self._ground_contact(x_next)
                self._steps += 1
                self.t_s = self._steps * dt
        return self.x.copy()

    def _ground_contact(self, x: np.ndarray) -> np.ndarray:
        """A flat, inelastic floor: the vehicle sits on it level unless thrust lifts it."""
        gz = self.config.ground_z_ned_m
        if gz is None or x[2] < gz:
            return x
        x = x.copy()
        x[2] = gz
        x[3:6] = 0.0
        x[6:8] = 0.0
        x[9:12] = 0.0
        return x

    @property
    def wind_frd_m_s(self) -> np.ndarray:
        return np.asarray(self._wind_now, dtype=float).copy()

    def specific_force_frd_m_s2(self) -> np.ndarray:
        """What an ideal accelerometer reads: non-gravitational force / mass, body axes."""
        force = self._forces(self.x, self.inputs(), self._wind_now, self.params_vector)[0]
        sf = force.ravel() / self.config.params.mass_kg
        gz = self.config.ground_z_ned_m
        if gz is not None and self.x[2] >= gz and sf[2] > -self.config.params.g_m_s2:
            sf = np.array([0.0, 0.0, -self.config.params.g_m_s2])  # floor reaction
        return sf
