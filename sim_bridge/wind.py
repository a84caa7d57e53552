"""Wind disturbances for the simulator: Dryden turbulence, the paper's sinusoid, steady wind.

Every vector is a wind velocity in the body FRD frame (forward, right, down) in m/s, the
``wind_frd`` input of ``dfav_fc.core.model`` (airspeed = v_body - wind).

Dryden model (MIL-F-8785C / MIL-HDBK-1797, low altitude, "frozen" turbulence)
---------------------------------------------------------------------------
Scale lengths and intensities with h in ft (sigma has the unit of W20, here m/s):
``L_w = h``, ``L_u = L_v = h / (0.177 + 0.000823 h)^1.2``, ``sigma_w = 0.1 W20``,
``sigma_u = sigma_v = sigma_w / (0.177 + 0.000823 h)^0.4``. With ``T = L / V``
the one-sided PSDs in omega (rad/s), ``sigma^2 = int_0^inf Phi d omega``, are::

    Phi_u(w) = sigma_u^2 (2 T_u / pi) / (1 + (T_u w)^2)
    Phi_v(w) = sigma_v^2 (T_v / pi) (1 + 3 (T_v w)^2) / (1 + (T_v w)^2)^2      (same for w)

MIL-HDBK-1797 writes v and w as ``sigma sqrt(2L'/(pi V)) (1 + 2 sqrt3 L'/V s) / (1 + 2L'/V s)^2``
but pairs that form with HALF the lengths above (``L'_v = L_u / 2``, ``L'_w = h / 2``); with
``2 L' = L`` it is identically the MIL-F-8785C form used here. Putting the full lengths into
the 2L' form would double the v/w correlation times, which neither standard specifies.

Normalisation (derived, x = T w): ``int_0^inf dx / (1 + x^2) = pi/2`` gives
``int Phi_u = sigma_u^2 (2T/pi)(pi/(2T)) = sigma_u^2``; ``int_0^inf (1 + 3x^2)/(1 + x^2)^2 dx =
pi/4 + 3 pi/4 = pi`` gives ``int Phi_v = sigma_v^2 (T/pi)(pi/T) = sigma_v^2``.
A filter G driven by unit-intensity white noise (E xi(t) xi(t+tau) = delta(tau)) has variance
``(1/pi) int_0^inf |G|^2 d omega``, so G = sqrt(pi) H, i.e. the realised filters are
``G_u = sigma sqrt(2T) / (1 + T s)`` and ``G_v = sigma sqrt(T) (1 + sqrt3 T s) / (1 + T s)^2``.
Check with the Lyapunov equation: for G_u, ``P = b^2 T / 2 = sigma^2``; for
``(b1 s + b0)/(s^2 + a1 s + a0)`` the variance is ``(b1^2 a0 + b0^2)/(2 a0 a1)``, with
``a1 = 2/T, a0 = 1/T^2, b1 = sqrt3 K/T, b0 = K/T^2`` that is ``K^2 / T = sigma^2``.

The filters are realised in state space and discretised exactly (``Phi = expm(A dt)``, noise
covariance by Van Loan, Cholesky factor), so the samples have variance sigma^2 for any dt.
"""

from __future__ import annotations

import math
import operator
from dataclasses import dataclass

import numpy as np
from scipy import linalg, signal

M_PER_FT = 0.3048
ALTITUDE_MIN_M = 3.0     # 10 ft: lower limit of the low-altitude model
ALTITUDE_MAX_M = 305.0   # 1000 ft: upper limit of the low-altitude model
AIRSPEED_MIN_M_S = 1.0   # T = L / V diverges at hover; below this V is clamped
COMPONENTS = ("u", "v", "w")

# Samples generated per vectorised block in DrydenTurbulence.sample: bounds memory (the
# noise for one block is _SAMPLE_CHUNK x 5 doubles) without changing the random stream.
_SAMPLE_CHUNK = 1 << 16

# Paper, Case 2: angular frequencies (rad/s) of the sinusoidal wind on the F, R, D axes.
SINUSOID_RAD_S = (8.0, 6.01, 4.02)


def _finite_float(owner: str, name: str, value: object) -> float:
    try:
        v = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{owner}.{name} must be a real number, got {value!r}") from exc
    if not math.isfinite(v):
        raise ValueError(f"{owner}.{name} must be finite, got {value!r}")
    return v


def _vec3(owner: str, name: str, value: object) -> tuple[float, float, float]:
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{owner}.{name} must be 3 real numbers, got {value!r}") from exc
    if arr.shape != (3,):
        raise ValueError(f"{owner}.{name} must have exactly 3 elements, got {value!r}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{owner}.{name} must be finite, got {value!r}")
    return (float(arr[0]), float(arr[1]), float(arr[2]))


@dataclass(frozen=True)
class DrydenConfig:
    """Low-altitude Dryden settings.

    ``airspeed_m_s`` is the mean airspeed V of the frozen-turbulence hypothesis (spatial
    turbulence swept past at V). It may be 0 (hover) but is clamped to ``AIRSPEED_MIN_M_S``
    when building the filters because the correlation time L/V diverges as V -> 0.
    ``wind20_m_s`` is the mean wind at 6 m (20 ft); 7.7 m/s = 15 kn is "light" turbulence.
    """

    altitude_m: float = 50.0
    airspeed_m_s: float = 10.0
    wind20_m_s: float = 7.7
    dt_s: float = 0.002

    def __post_init__(self) -> None:
        for name in ("altitude_m", "airspeed_m_s", "wind20_m_s", "dt_s"):
            object.__setattr__(self, name, _finite_float("DrydenConfig", name,
                                                         getattr(self, name)))
        if not ALTITUDE_MIN_M <= self.altitude_m <= ALTITUDE_MAX_M:
            raise ValueError(f"DrydenConfig.altitude_m={self.altitude_m} is outside the "
                             f"low-altitude model range [{ALTITUDE_MIN_M}, {ALTITUDE_MAX_M}] m")
        if self.airspeed_m_s < 0.0:
            raise ValueError(f"DrydenConfig.airspeed_m_s must be >= 0, got {self.airspeed_m_s}")
        if self.wind20_m_s <= 0.0:
            raise ValueError(f"DrydenConfig.wind20_m_s must be > 0 (use WindConfig(dryden=None) "
                             f"for calm air), got {self.wind20_m_s}")
        if self.dt_s <= 0.0:
            raise ValueError(f"DrydenConfig.dt_s must be > 0, got {self.dt_s}")

    @property
    def effective_airspeed_m_s(self) -> float:
        """Airspeed actually used in the filters (clamped below at ``AIRSPEED_MIN_M_S``)."""
        return max(self.airspeed_m_s, AIRSPEED_MIN_M_S)


def dryden_parameters(config: DrydenConfig) -> tuple[np.ndarray, np.ndarray]:
    """(sigma_m_s, length_scale_m), each ordered u, v, w; formulas in ft, returned in SI."""
    h_ft = config.altitude_m / M_PER_FT
    k = 0.177 + 0.000823 * h_ft
    sigma_w = 0.1 * config.wind20_m_s
    sigma_uv = sigma_w / k**0.4
    l_uv_m = config.altitude_m / k**1.2  # h / k^1.2 is linear in h, so ft -> m is exact
    sigma = np.array([sigma_uv, sigma_uv, sigma_w])
    length = np.array([l_uv_m, l_uv_m, config.altitude_m])
    return sigma, length


def _component_index(component: int | str) -> int:
    if isinstance(component, str) and component in COMPONENTS:
        return COMPONENTS.index(component)
    if isinstance(component, int | np.integer) and 0 <= int(component) < 3:
        return int(component)
    raise ValueError(f"component must be 0, 1, 2 or one of {COMPONENTS}, got {component!r}")


def dryden_psd(omega_rad_s: float | np.ndarray, component: int | str,
               config: DrydenConfig | None = None) -> np.ndarray:
    """Analytic one-sided PSD ((m/s)^2 per rad/s) of one component; integrates to sigma^2."""
    cfg = DrydenConfig() if config is None else config
    i = _component_index(component)
    w = np.asarray(omega_rad_s, dtype=float)
    if np.any(w < 0.0) or not np.all(np.isfinite(w)):
        raise ValueError("omega_rad_s must be finite and >= 0 (one-sided PSD)")
    sigma, length = dryden_parameters(cfg)
    t = length[i] / cfg.effective_airspeed_m_s
    x2 = (t * w) ** 2
    if i == 0:
        return sigma[0] ** 2 * (2.0 * t / math.pi) / (1.0 + x2)
    return sigma[i] ** 2 * (t / math.pi) * (1.0 + 3.0 * x2) / (1.0 + x2) ** 2


def _continuous_model(sigma: float, t: float, first_order: bool
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(A, B, C) of G driven by unit-intensity white noise; A lower triangular by design.

    The second-order filter is a cascade x1 = xi / (1 + T s), x2 = x1 / (1 + T s), so
    ``T s x2 = x1 - x2`` and ``y = K (x2 + sqrt3 (x1 - x2))``: each state is a first-order
    recursion in discrete time, which keeps the vectorised sampler well conditioned.
    """
    if first_order:
        return (np.array([[-1.0 / t]]), np.array([[1.0 / t]]),
                np.array([[sigma * math.sqrt(2.0 * t)]]))
    s3 = math.sqrt(3.0)
    a = np.array([[-1.0 / t, 0.0], [1.0 / t, -1.0 / t]])
    b = np.array([[1.0 / t], [0.0]])
    c = sigma * math.sqrt(t) * np.array([[s3, 1.0 - s3]])
    return a, b, c


def _psd_factor(q: np.ndarray) -> np.ndarray:
    """Square-root factor of a covariance: Cholesky, eigen-fallback if rounding broke PD."""
    q = 0.5 * (q + q.T)
    try:
        return np.linalg.cholesky(q)
    except np.linalg.LinAlgError:
        vals, vecs = np.linalg.eigh(q)
        return vecs * np.sqrt(np.clip(vals, 0.0, None))


def _discretise(a: np.ndarray, b: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact discretisation of the SDE dx = A x dt + B dW: (Phi, Qd).

    Van Loan (1978) on a sub-step h = dt / 2^k with |A| h <= 1 (for large dt/T the direct
    exponential multiplies e^{+dt/T} by e^{-dt/T} and loses all precision), then doubling:
    ``Phi(2h) = Phi(h)^2``, ``Qd(2h) = Phi(h) Qd(h) Phi(h)^T + Qd(h)``, a sum of PSD terms.
    """
    n = a.shape[0]
    k = max(0, math.ceil(math.log2(max(np.abs(a).sum(axis=1).max() * dt, 1e-300))))
    m = np.zeros((2 * n, 2 * n))
    m[:n, :n] = -a
    m[:n, n:] = b @ b.T
    m[n:, n:] = a.T
    e = linalg.expm(m * (dt / 2**k))
    phi = np.tril(e[n:, n:].T)  # exp of a lower-triangular matrix is lower triangular
    qd = phi @ e[:n, n:]
    for _ in range(k):
        qd = phi @ qd @ phi.T + qd
        phi = phi @ phi
    return phi, 0.5 * (qd + qd.T)


class DrydenTurbulence:
    """Dryden gust generator (u, v, w body FRD, m/s) on a fixed dt grid.

    The initial state is drawn from the stationary distribution, so there is no start-up
    transient. ``step`` and ``sample`` consume the same random stream (5 normals per step),
    so any interleaving of them yields the same sequence for a given seed.
    """

    def __init__(self, config: DrydenConfig, seed: int) -> None:
        self.config = config
        sigma, length = dryden_parameters(config)
        self._sigma = sigma
        self._length = length
        v = config.effective_airspeed_m_s
        blocks = [_continuous_model(float(sigma[i]), float(length[i] / v), i == 0)
                  for i in range(3)]
        phis, factors, p_factors = [], [], []
        for a, b, _ in blocks:
            phi, qd = _discretise(a, b, config.dt_s)
            phis.append(phi)
            factors.append(_psd_factor(qd))
            p_factors.append(_psd_factor(linalg.solve_continuous_lyapunov(a, -b @ b.T)))
        self._phi = linalg.block_diag(*phis)
        self._noise_factor = linalg.block_diag(*factors)
        self._p_factor = linalg.block_diag(*p_factors)
        self._c = linalg.block_diag(*(c for _, _, c in blocks))
        self._nx = self._phi.shape[0]
        self.reset(seed)

    @property
    def sigma_m_s(self) -> np.ndarray:
        """Standard deviations (u, v, w), m/s."""
        return self._sigma.copy()

    @property
    def length_scale_m(self) -> np.ndarray:
        """MIL-F-8785C scale lengths (L_u, L_v, L_w), m."""
        return self._length.copy()

    @property
    def gust_m_s(self) -> np.ndarray:
        """Gust at the current grid point, without advancing."""
        return self._c @ self._x

    def reset(self, seed: int | None = None) -> None:
        """Restart the stream (same seed unless one is given) from a stationary draw."""
        if seed is not None:
            self._seed = operator.index(seed)
        self._rng = np.random.Generator(np.random.PCG64(self._seed))
        self._x = self._p_factor @ self._rng.standard_normal(self._nx)

    def step(self) -> np.ndarray:
        """Advance one dt and return the new gust (3,), m/s."""
        self._x = self._phi @ self._x + self._noise_factor @ self._rng.standard_normal(self._nx)
        return self._c @ self._x

    def sample(self, n: int) -> np.ndarray:
        """The next ``n`` gusts (n, 3), identical to ``n`` calls of ``step``."""
        n = operator.index(n)
        if n < 0:
            raise ValueError(f"n must be >= 0, got {n}")
        out = np.empty((n, 3))
        self._run(n, out)
        return out

    def advance(self, n: int) -> np.ndarray:
        """Advance ``n`` steps without storing them; return the final gust (3,)."""
        n = operator.index(n)
        if n < 0:
            raise ValueError(f"n must be >= 0, got {n}")
        if 0 < n <= 16:  # the per-step simulator case: the matrix step is ~20x cheaper
            for _ in range(n):
                gust = self.step()
            return gust
        if n:
            self._run(n, None)
        return self.gust_m_s

    def _run(self, n: int, out: np.ndarray | None) -> None:
        phi = self._phi
        diag = np.diag(phi)
        for start in range(0, n, _SAMPLE_CHUNK):
            m = min(_SAMPLE_CHUNK, n - start)
            drive = self._rng.standard_normal((m, self._nx)) @ self._noise_factor.T
            x = np.empty((m, self._nx))
            for i in range(self._nx):
                # x_i[k+1] = Phi_ii x_i[k] + sum_{j<i} Phi_ij x_j[k] + w_i[k]  (Phi lower tri.)
                for j in range(i):
                    if phi[i, j] != 0.0:
                        prev_j = np.concatenate(([self._x[j]], x[:-1, j]))
                        drive[:, i] += phi[i, j] * prev_j
                x[:, i] = signal.lfilter([1.0], [1.0, -diag[i]], drive[:, i],
                                         zi=[diag[i] * self._x[i]])[0]
            self._x = x[-1].copy()
            if out is not None:
                out[start:start + m] = x @ self._c.T

    def dryden_psd(self, omega_rad_s: float | np.ndarray, component: int | str) -> np.ndarray:
        """Analytic one-sided PSD of this generator's configuration (see ``dryden_psd``)."""
        return dryden_psd(omega_rad_s, component, self.config)


def sinusoidal_wind_frd_m_s(
    t_s: float | np.ndarray,
    amplitude_m_s: tuple[float, float, float] | np.ndarray = (1.0, 1.0, 1.0),
) -> np.ndarray:
    """Paper Case 2 wind ``a * [sin 8t, sin 6.01t, sin 4.02t]`` (FRD, m/s); shape t.shape + (3,).

    The incommensurate frequencies excite all three axes without a common period.
    """
    amp = np.asarray(_vec3("sinusoidal_wind_frd_m_s", "amplitude_m_s", amplitude_m_s))
    t = np.asarray(t_s, dtype=float)
    return amp * np.sin(np.multiply.outer(t, np.asarray(SINUSOID_RAD_S)))


@dataclass(frozen=True)
class WindConfig:
    """Which wind terms to sum; the default is calm air."""

    dryden: DrydenConfig | None = None
    sinusoid: bool = False
    sinusoid_amplitude_m_s: tuple[float, float, float] = (1.0, 1.0, 1.0)
    steady_frd_m_s: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        if self.dryden is not None and not isinstance(self.dryden, DrydenConfig):
            raise ValueError(f"WindConfig.dryden must be a DrydenConfig or None, "
                             f"got {self.dryden!r}")
        if not isinstance(self.sinusoid, bool | np.bool_):
            raise ValueError(f"WindConfig.sinusoid must be a bool, got {self.sinusoid!r}")
        object.__setattr__(self, "sinusoid", bool(self.sinusoid))
        for name in ("sinusoid_amplitude_m_s", "steady_frd_m_s"):
            object.__setattr__(self, name, _vec3("WindConfig", name, getattr(self, name)))


class Wind:
    """Total body-frame wind as a function of simulation time (t >= 0, non-decreasing).

    Dryden turbulence is held constant between its grid points k * dt (zero-order hold) and
    advanced lazily as t grows; the stream therefore does not depend on how often ``at`` is
    called, only on the seed.
    """

    def __init__(self, config: WindConfig, seed: int = 0) -> None:
        self.config = config
        self.turbulence = (DrydenTurbulence(config.dryden, seed)
                           if config.dryden is not None else None)
        self._steady = np.asarray(config.steady_frd_m_s, dtype=float)
        self._amplitude = np.asarray(config.sinusoid_amplitude_m_s, dtype=float)
        self._sinusoid_rad_s = np.asarray(SINUSOID_RAD_S)
        self._t_last = -math.inf
        self._k = 0
        self._gust = (self.turbulence.gust_m_s if self.turbulence is not None
                      else np.zeros(3))

    @classmethod
    def none(cls) -> Wind:
        """Calm air: ``at`` is always zero."""
        return cls(WindConfig())

    def at(self, t_s: float) -> np.ndarray:
        """Wind (3,) FRD m/s at time ``t_s``; raises ValueError if time goes backwards."""
        t = _finite_float("Wind.at", "t_s", t_s)
        if t < 0.0:
            raise ValueError(f"simulation time starts at 0, got t_s={t}")
        if t < self._t_last:
            raise ValueError(f"time does not go backwards: t_s={t} < previous {self._t_last}")
        self._t_last = t
        total = self._steady.copy()
        if self.turbulence is not None:
            # Tolerance so that t = k * dt computed in floating point lands on grid point k.
            k = math.floor(t / self.turbulence.config.dt_s + 1e-9)
            if k > self._k:
                self._gust = self.turbulence.advance(k - self._k)
                self._k = k
            total += self._gust
        if self.config.sinusoid:
            total += self._amplitude * np.sin(t * self._sinusoid_rad_s)
        return total
