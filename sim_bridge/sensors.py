"""Sensor models of the virtual vehicle: what HIGHRES_IMU, LOCAL_POSITION_NED and
ATTITUDE_QUATERNION carry, computed from the true plant state. Pure numpy, no I/O.

Conventions: body FRD, inertial NED, quaternion Hamilton (w, x, y, z) body->NED (MAVLink's
ATTITUDE_QUATERNION), times as integer microseconds of simulation time.

* gyro = body rates (p, q, r) + bias + white noise, rad/s.
* accel = the plant's specific force (non-gravitational force / mass, FRD) + bias + noise,
  m/s^2; about (0, 0, -g) in hover.
* mag = a fixed earth field (NED, gauss) rotated into the body + noise.
* abs_pressure from the altitude (home altitude AMSL - z) via the ISA troposphere, hPa;
  pressure_alt is the same altitude (with the baro noise converted to metres), temperature
  the ISA temperature. diff_pressure is not modelled (0, and its bit in fields_updated clear).
* position / velocity: true NED values + noise; attitude: Euler angles + noise -> quaternion.

Every draw comes from one ``numpy.random.Generator`` seeded by ``SensorConfig.seed``, so a
given sequence of calls is reproducible.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from dfav_fc.core.frames import quat_from_euler_zyx, rotation_from_euler_zyx

# HIGHRES_IMU_UPDATED_FLAGS bits.
UPDATED_ACC = 0x0007
UPDATED_GYRO = 0x0038
UPDATED_MAG = 0x01C0
UPDATED_ABS_PRESSURE = 0x0200
UPDATED_DIFF_PRESSURE = 0x0400
UPDATED_PRESSURE_ALT = 0x0800
UPDATED_TEMPERATURE = 0x1000
FIELDS_UPDATED = (UPDATED_ACC | UPDATED_GYRO | UPDATED_MAG | UPDATED_ABS_PRESSURE
                  | UPDATED_PRESSURE_ALT | UPDATED_TEMPERATURE)

# ISA troposphere.
P0_HPA = 1013.25
T0_K = 288.15
LAPSE_K_M = 0.0065
ISA_EXP = 5.255877   # g0 M / (R L)


def isa_pressure_hpa(altitude_amsl_m: float) -> float:
    """Static pressure of the standard atmosphere (troposphere, < 11 km), hPa."""
    return P0_HPA * (1.0 - LAPSE_K_M * altitude_amsl_m / T0_K) ** ISA_EXP


def isa_altitude_m(pressure_hpa: float) -> float:
    """Inverse of :func:`isa_pressure_hpa`."""
    return T0_K / LAPSE_K_M * (1.0 - (pressure_hpa / P0_HPA) ** (1.0 / ISA_EXP))


def isa_temperature_c(altitude_amsl_m: float) -> float:
    return T0_K - LAPSE_K_M * altitude_amsl_m - 273.15


def _vec3(name: str, v: tuple[float, float, float]) -> tuple[float, float, float]:
    a = np.asarray(v, dtype=float)
    if a.shape != (3,) or not np.isfinite(a).all():
        raise ValueError(f"SensorConfig.{name} must be 3 finite numbers, got {v!r}")
    return (float(a[0]), float(a[1]), float(a[2]))


@dataclass(frozen=True)
class SensorConfig:
    """Noise (1-sigma, white), constant biases and the environment of the sensor models."""

    gyro_noise_rad_s: float = 0.003
    accel_noise_m_s2: float = 0.03
    mag_noise_gauss: float = 0.002
    baro_noise_hpa: float = 0.01          # ~ 8 cm
    position_noise_m: float = 0.01
    velocity_noise_m_s: float = 0.01
    attitude_noise_rad: float = 0.002
    gyro_bias_rad_s: tuple[float, float, float] = (0.0, 0.0, 0.0)
    accel_bias_m_s2: tuple[float, float, float] = (0.0, 0.0, 0.0)
    mag_earth_ned_gauss: tuple[float, float, float] = (0.21, 0.0, 0.43)
    home_alt_amsl_m: float = 0.0
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("gyro_noise_rad_s", "accel_noise_m_s2", "mag_noise_gauss", "baro_noise_hpa",
                     "position_noise_m", "velocity_noise_m_s", "attitude_noise_rad"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v >= 0):
                raise ValueError(f"SensorConfig.{name} must be finite and >= 0, got {v!r}")
        for name in ("gyro_bias_rad_s", "accel_bias_m_s2", "mag_earth_ned_gauss"):
            object.__setattr__(self, name, _vec3(name, getattr(self, name)))
        if not (math.isfinite(self.home_alt_amsl_m) and -500 <= self.home_alt_amsl_m <= 9000):
            raise ValueError(f"SensorConfig.home_alt_amsl_m must be in [-500, 9000] m, "
                             f"got {self.home_alt_amsl_m}")
        if not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"SensorConfig.seed must be an int >= 0, got {self.seed!r}")

    @classmethod
    def noiseless(cls, **kw: object) -> SensorConfig:
        """Perfect sensors (biases zero unless given): handy for tests and debugging."""
        zero = dict.fromkeys(("gyro_noise_rad_s", "accel_noise_m_s2", "mag_noise_gauss",
                              "baro_noise_hpa", "position_noise_m", "velocity_noise_m_s",
                              "attitude_noise_rad"), 0.0)
        zero.update(kw)
        return cls(**zero)  # type: ignore[arg-type]


@dataclass(frozen=True)
class ImuSample:
    """HIGHRES_IMU fields (MAVLink names; units in the comments)."""

    time_usec: int
    xacc: float          # m/s^2, FRD specific force
    yacc: float
    zacc: float
    xgyro: float         # rad/s, FRD
    ygyro: float
    zgyro: float
    xmag: float          # gauss, FRD
    ymag: float
    zmag: float
    abs_pressure: float  # hPa
    diff_pressure: float  # hPa (not modelled: 0)
    pressure_alt: float  # m AMSL
    temperature: float   # degC
    fields_updated: int

    def as_mavlink(self) -> dict[str, float | int]:
        return dict(self.__dict__)


@dataclass(frozen=True)
class PositionSample:
    """LOCAL_POSITION_NED fields: NED position (m) and velocity (m/s)."""

    time_boot_ms: int
    x: float
    y: float
    z: float
    vx: float
    vy: float
    vz: float

    def as_mavlink(self) -> dict[str, float | int]:
        return dict(self.__dict__)


@dataclass(frozen=True)
class AttitudeSample:
    """ATTITUDE_QUATERNION fields: q1..q4 = (w, x, y, z) body->NED, FRD rates in rad/s."""

    time_boot_ms: int
    q1: float
    q2: float
    q3: float
    q4: float
    rollspeed: float
    pitchspeed: float
    yawspeed: float

    def as_mavlink(self) -> dict[str, float | int]:
        return dict(self.__dict__)


def _state(x: np.ndarray) -> np.ndarray:
    a = np.asarray(x, dtype=float)
    if a.shape != (12,):
        raise ValueError(f"state must have shape (12,), got {a.shape}")
    return a


class SensorModel:
    """Turns true plant quantities into sensor messages. Deterministic per seed."""

    def __init__(self, config: SensorConfig | None = None) -> None:
        self.config = cfg = config or SensorConfig()
        # The config's tuples as arrays, once (converted at every sample they were a
        # tenth of the simulator's sensor time).
        self._accel_bias = np.asarray(cfg.accel_bias_m_s2, dtype=float)
        self._gyro_bias = np.asarray(cfg.gyro_bias_rad_s, dtype=float)
        self._mag_earth = np.asarray(cfg.mag_earth_ned_gauss, dtype=float)
        self.reset()

    def reset(self) -> None:
        """Restart the noise sequence from the seed."""
        self._rng = np.random.default_rng(self.config.seed)

    def _noise(self, sigma: float, n: int = 3) -> np.ndarray:
        if sigma == 0.0:
            return np.zeros(n)
        return self._rng.normal(0.0, sigma, n)

    def altitude_amsl_m(self, x: np.ndarray) -> float:
        return self.config.home_alt_amsl_m - float(_state(x)[2])

    def highres_imu(self, time_usec: int, x: np.ndarray,
                    specific_force_frd_m_s2: np.ndarray) -> ImuSample:
        cfg = self.config
        x = _state(x)
        sf = np.asarray(specific_force_frd_m_s2, dtype=float).reshape(3)
        acc = sf + self._accel_bias + self._noise(cfg.accel_noise_m_s2)
        gyro = x[9:12] + self._gyro_bias + self._noise(cfg.gyro_noise_rad_s)
        r_nb = rotation_from_euler_zyx(x[6], x[7], x[8])
        mag = r_nb.T @ self._mag_earth + self._noise(cfg.mag_noise_gauss)
        alt = self.altitude_amsl_m(x)
        p_hpa = isa_pressure_hpa(alt) + float(self._noise(cfg.baro_noise_hpa, 1)[0])
        return ImuSample(
            time_usec=int(time_usec),
            xacc=float(acc[0]), yacc=float(acc[1]), zacc=float(acc[2]),
            xgyro=float(gyro[0]), ygyro=float(gyro[1]), zgyro=float(gyro[2]),
            xmag=float(mag[0]), ymag=float(mag[1]), zmag=float(mag[2]),
            abs_pressure=p_hpa, diff_pressure=0.0, pressure_alt=isa_altitude_m(p_hpa),
            temperature=isa_temperature_c(alt), fields_updated=FIELDS_UPDATED)

    def local_position_ned(self, time_usec: int, x: np.ndarray) -> PositionSample:
        cfg = self.config
        x = _state(x)
        pos = x[0:3] + self._noise(cfg.position_noise_m)
        vel = x[3:6] + self._noise(cfg.velocity_noise_m_s)
        return PositionSample(int(time_usec) // 1000, float(pos[0]), float(pos[1]),
                              float(pos[2]), float(vel[0]), float(vel[1]), float(vel[2]))

    def attitude_quaternion(self, time_usec: int, x: np.ndarray) -> AttitudeSample:
        cfg = self.config
        x = _state(x)
        eul = x[6:9] + self._noise(cfg.attitude_noise_rad)
        q = quat_from_euler_zyx(eul[0], eul[1], eul[2])
        if q[0] < 0:   # one hemisphere, so consumers see no sign flips
            q = -q
        rates = x[9:12] + self._gyro_bias + self._noise(cfg.gyro_noise_rad_s)
        return AttitudeSample(int(time_usec) // 1000, float(q[0]), float(q[1]), float(q[2]),
                              float(q[3]), float(rates[0]), float(rates[1]), float(rates[2]))
