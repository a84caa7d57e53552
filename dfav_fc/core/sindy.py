"""Adaptive SINDy on Gram matrices (paper Sec. 2.2): baseline, divergence, recovery.

* ``stlsq_gram``: sequentially thresholded ridge regression (STLSQ) from ``G = Theta^T Theta``
  and ``b = Theta^T y``; the same algorithm as ``pysindy.optimizers.STLSQ`` (ridge with
  ``alpha``, drop ``|coef| < threshold``, repeat until the support is unchanged or
  ``max_iter``, then an unregularised least-squares refit on the support), so the data
  enter only through ``G`` and ``b``: a window's cost is O(n n_f^2) once, then every fit,
  fold and grid point is O(k^3) in the active terms.
* ``fit_baseline`` (Eqs. 18-21): one lambda per output, chosen once by a grid search with
  forward-chaining (time-series) cross-validation.
* ``DivergenceDetector`` (Eqs. 22-24, Quade et al. 2018): flags when the discrepancy
  model's error grows faster than the model's own instability explains.
* ``recover`` (Sec. 2.2.3): modification, deletion, addition, then a debiasing refit.

Scaling: the learner fits in standardised coordinates, every library column divided by its
standard deviation (RMS for the constant) and every output by its RMS over the baseline
data (``SparseModel.column_scale`` and ``target_scale``, kept fixed afterwards). A threshold
lambda then means "drop a term whose typical variation is below lambda times the output's
typical size", which is unit-free (m/s^2 and rad/s^2 outputs share one grid) and
independent of the window length, and the ridge is given per sample. ``stlsq_gram`` itself
works in whatever coordinates it is given (pysindy semantics).

Our addition to the paper: after STLSQ, terms whose unique contribution is within noise are
pruned (``_prune``, backward elimination on the SSE increase); the library has near-collinear
groups (rate, rate*T, rate*omega_r; 1, cos(phi), cos(theta)) in which STLSQ alone keeps large,
mutually cancelling coefficients that fit noise and extrapolate badly.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from dfav_fc.core.library import N_OUT, OUTPUT_NAMES

DEFAULT_LAMBDAS = (0.02, 0.03, 0.04, 0.042, 0.05, 0.051, 0.06, 0.07, 0.08, 0.085, 0.09, 0.095)
_SUPPORT_EPS = 1e-14   # pysindy: ind_ = |coef| > 1e-14 before unbiasing


# --------------------------------------------------------------------------- linear algebra


def _solve_sym(a: np.ndarray, rhs: np.ndarray) -> np.ndarray:
    """Solve a symmetric PSD system, Jacobi-scaled (the same solution, far better conditioned).

    Falls back to the minimum-norm least-squares solution when the system is singular.
    """
    d = np.sqrt(np.clip(np.diag(a), 0.0, None))
    ok = d > 0
    x = np.zeros_like(rhs, dtype=float)
    if not np.any(ok):
        return x
    if not np.all(ok):
        x[ok] = _solve_sym(a[np.ix_(ok, ok)], rhs[ok])
        return x
    scaled = a / np.outer(d, d)
    r = rhs / d if rhs.ndim == 1 else rhs / d[:, None]
    try:
        z = np.linalg.solve(scaled, r)
        if not np.all(np.isfinite(z)):
            raise np.linalg.LinAlgError("non-finite solution")
    except np.linalg.LinAlgError:
        z = np.linalg.lstsq(scaled, r, rcond=1e-13)[0]
    return z / d if rhs.ndim == 1 else z / d[:, None]


def _support_solve(g: np.ndarray, b: np.ndarray, idx: np.ndarray, ridge: float,
                   memo: dict | None) -> np.ndarray:
    """The ridge solve on support ``idx``; with ``memo`` (one output's, on one (G, b))
    each support is solved once: a lambda grid revisits the same supports many times."""
    key = None if memo is None else (ridge, idx.tobytes())
    if key is not None and key in memo:
        return memo[key]
    x = _solve_sym(g[np.ix_(idx, idx)] + ridge * np.eye(idx.size), b[idx])
    if key is not None:
        memo[key] = x
    return x


def _stlsq_vec(g: np.ndarray, b: np.ndarray, threshold: float, ridge: float, max_iter: int,
               candidates: np.ndarray, unbias: bool = True,
               unbias_ridge: float = 0.0, memo: dict | None = None) -> np.ndarray:
    """pysindy's STLSQ for one output, on (G, b), restricted to ``candidates``.

    ``unbias_ridge`` = 0 is pysindy's unregularised final refit; the learner keeps its ridge
    there too, since on near-collinear closed-loop data the unregularised refit explodes.
    ``memo``: see :func:`_support_solve` (the same results, bit for bit).
    """
    n = b.shape[0]
    ind = candidates.copy()
    coef = np.zeros(n)
    for _ in range(max_iter):
        idx = np.flatnonzero(ind)
        if idx.size == 0:
            coef = np.zeros(n)
            break
        full = np.zeros(n)
        full[idx] = _support_solve(g, b, idx, ridge, memo)
        big = ind & (np.abs(full) >= threshold)
        full[~big] = 0.0
        coef = full
        changed = not np.array_equal(big, ind)
        ind = big
        if not changed:
            break
    if unbias:
        sup = np.abs(coef) > _SUPPORT_EPS
        coef = np.zeros(n)
        if np.any(sup):
            coef[sup] = _support_solve(g, b, np.flatnonzero(sup), unbias_ridge, memo)
    return coef


def _prune(g: np.ndarray, b: np.ndarray, coef: np.ndarray, sigma2: float,
           kappa: float, ridge: float) -> np.ndarray:
    """Drop terms whose unique contribution is within noise (our addition to STLSQ).

    For a least-squares fit on support F, removing term j raises the SSE by
    c_j^2 / (G_FF^-1)_jj. Near-collinear groups of the library (rate, rate*T, rate*omega_r;
    1, cos(phi), cos(theta)) let STLSQ keep large, mutually cancelling coefficients that
    only fit noise and extrapolate badly; each member's unique contribution is tiny, so
    backward elimination while that increase is below ``kappa * sigma2`` removes them.
    The small ``ridge`` keeps the inverse defined when a short window is rank deficient.
    """
    if kappa <= 0 or sigma2 <= 0:
        return coef
    keep = coef != 0
    idx = np.flatnonzero(keep)
    if idx.size == 0:
        return coef
    reg = max(ridge, 1e-12 * float(np.max(np.diag(g))))
    try:
        inv = np.linalg.inv(g[np.ix_(idx, idx)] + reg * np.eye(idx.size))
    except np.linalg.LinAlgError:
        inv = np.linalg.pinv(g[np.ix_(idx, idx)] + reg * np.eye(idx.size))
    rhs = b[idx]
    limit = kappa * sigma2
    alive = np.ones(idx.size, bool)
    for _ in range(idx.size):
        c = inv @ rhs
        d = np.diag(inv)
        dsse = np.divide(c * c, np.abs(d), out=np.full_like(c, np.inf),
                         where=alive & (d != 0))
        j = int(np.argmin(dsse))
        if not dsse[j] < limit:
            break
        # Rank-one downdate of the inverse in place (row/column j become zero): the
        # inverse of the system without term j, O(k^2) per removed term.
        col = inv[:, j].copy()
        inv -= np.outer(col, col) / d[j]
        inv[j, :] = 0.0
        inv[:, j] = 0.0
        alive[j] = False
        keep[idx[j]] = False
    if np.array_equal(keep, coef != 0):
        return coef
    out = np.zeros_like(coef)         # refit on the pruned support (with the fit's ridge)
    idx = np.flatnonzero(keep)
    if idx.size:
        out[idx] = _solve_sym(g[np.ix_(idx, idx)] + ridge * np.eye(idx.size), b[idx])
    return out


def stlsq_gram(G: np.ndarray, b: np.ndarray, threshold: float | Sequence[float],
               ridge: float, max_iter: int = 20, normalize_columns: bool = False,
               candidates: np.ndarray | None = None) -> np.ndarray:
    """Sequentially thresholded ridge regression on ``G = Theta^T Theta``, ``b = Theta^T Y``.

    Identical semantics to ``pysindy.optimizers.STLSQ(threshold, alpha=ridge, max_iter,
    normalize_columns, unbias=True)`` fitted on Theta, Y: ridge solve on the support,
    zero every ``|coef| < threshold``, repeat until the support stops changing (or
    ``max_iter``), then an unregularised refit on the final support. ``normalize_columns``
    divides each column by its L2 norm (``sqrt(G_jj)``) first, as pysindy does; thresholds
    then apply to the normalised coefficients. ``b`` is (n_f,) or (n_f, n_out); thresholds
    may be given per output; ``candidates`` (n_f,) bool restricts the terms considered.
    Returns coefficients with the shape of ``b``.
    """
    g = np.asarray(G, dtype=float)
    bb = np.asarray(b, dtype=float)
    vec = bb.ndim == 1
    bb = bb[:, None] if vec else bb
    n_f, n_out = bb.shape
    if g.shape != (n_f, n_f):
        raise ValueError(f"G must be ({n_f}, {n_f}), got {g.shape}")
    if ridge < 0 or max_iter < 1:
        raise ValueError("ridge must be >= 0 and max_iter >= 1")
    thr = np.broadcast_to(np.asarray(threshold, dtype=float), (n_out,))
    if np.any(thr < 0):
        raise ValueError("threshold cannot be negative")
    cand = np.ones(n_f, bool) if candidates is None else np.asarray(candidates, bool)
    scale = np.ones(n_f)
    if normalize_columns:
        scale = np.sqrt(np.clip(np.diag(g), 0.0, None))
        scale[scale == 0] = 1.0
        g = g / np.outer(scale, scale)
        bb = bb / scale[:, None]
    coef = np.column_stack([_stlsq_vec(g, bb[:, i], thr[i], ridge, max_iter, cand)
                            for i in range(n_out)]) / scale[:, None]
    return coef[:, 0] if vec else coef


# --------------------------------------------------------------------------- Gram data


@dataclass(frozen=True, eq=False)
class GramData:
    """Sufficient statistics of a window: Theta^T Theta, Theta^T Y, diag(Y^T Y), n."""

    G: np.ndarray
    b: np.ndarray
    yy: np.ndarray
    n: int

    @staticmethod
    def from_data(theta: np.ndarray, y: np.ndarray) -> GramData:
        theta = np.asarray(theta, dtype=float)
        y = np.asarray(y, dtype=float)
        if theta.ndim != 2 or y.ndim != 2 or theta.shape[0] != y.shape[0]:
            raise ValueError(f"Theta (n, n_f) and Y (n, n_out) expected, got {theta.shape}, "
                             f"{y.shape}")
        return GramData(theta.T @ theta, theta.T @ y, np.einsum("ij,ij->j", y, y),
                        theta.shape[0])

    def __add__(self, other: GramData) -> GramData:
        return GramData(self.G + other.G, self.b + other.b, self.yy + other.yy,
                        self.n + other.n)

    def scaled(self, column_scale: np.ndarray, target_scale: np.ndarray) -> GramData:
        s, t = column_scale, target_scale
        return GramData(self.G / np.outer(s, s), self.b / np.outer(s, t), self.yy / t**2,
                        self.n)

    def sse(self, coef: np.ndarray) -> np.ndarray:
        """Sum of squared residuals per output of Theta @ coef, from the statistics alone."""
        return np.maximum(
            self.yy - 2 * np.einsum("ij,ij->j", coef, self.b)
            + np.einsum("ij,ik,kj->j", coef, self.G, coef), 0.0)


# --------------------------------------------------------------------------- baseline


@dataclass(frozen=True, eq=False)
class SparseModel:
    """A learned discrepancy model: Y ~ Theta @ coef, coef (n_features, 6)."""

    coef: np.ndarray
    feature_names: tuple[str, ...]
    lambdas: tuple[float, ...]            # threshold per output (standardised units)
    column_scale: np.ndarray              # RMS of each library column (baseline data)
    target_scale: np.ndarray              # RMS of each output (baseline data)
    noise_rms: np.ndarray                 # residual RMS per output (output units)
    n_samples: int
    output_names: tuple[str, ...] = OUTPUT_NAMES

    def __post_init__(self) -> None:
        for name in ("coef", "column_scale", "target_scale", "noise_rms"):
            arr = np.array(getattr(self, name), dtype=float)
            arr.flags.writeable = False
            object.__setattr__(self, name, arr)
        n_f, n_out = len(self.feature_names), len(self.output_names)
        if self.coef.shape != (n_f, n_out):
            raise ValueError(f"coef must be ({n_f}, {n_out}), got {self.coef.shape}")
        if self.column_scale.shape != (n_f,) or self.target_scale.shape != (n_out,) \
                or self.noise_rms.shape != (n_out,) or len(self.lambdas) != n_out:
            raise ValueError("scales, noise and lambdas must match features and outputs")
        object.__setattr__(self, "lambdas", tuple(float(v) for v in self.lambdas))
        object.__setattr__(self, "feature_names", tuple(self.feature_names))
        object.__setattr__(self, "output_names", tuple(self.output_names))

    @property
    def support(self) -> np.ndarray:
        """(n_features, 6) bool: the active terms of each output."""
        return self.coef != 0.0

    def predict(self, theta: np.ndarray) -> np.ndarray:
        return np.asarray(theta, dtype=float) @ self.coef

    def active_terms(self) -> dict[str, tuple[str, ...]]:
        return {o: tuple(n for n, s in zip(self.feature_names, self.support[:, i],
                                           strict=True) if s)
                for i, o in enumerate(self.output_names)}

    def to_dict(self) -> dict[str, Any]:
        return {"feature_names": list(self.feature_names),
                "output_names": list(self.output_names),
                "coef": self.coef.tolist(), "lambdas": list(self.lambdas),
                "column_scale": self.column_scale.tolist(),
                "target_scale": self.target_scale.tolist(),
                "noise_rms": self.noise_rms.tolist(), "n_samples": int(self.n_samples)}

    @staticmethod
    def from_dict(d: dict[str, Any]) -> SparseModel:
        return SparseModel(np.asarray(d["coef"], dtype=float), tuple(d["feature_names"]),
                           tuple(d["lambdas"]), np.asarray(d["column_scale"], dtype=float),
                           np.asarray(d["target_scale"], dtype=float),
                           np.asarray(d["noise_rms"], dtype=float), int(d["n_samples"]),
                           tuple(d["output_names"]))


@dataclass(frozen=True)
class FitConfig:
    """Baseline fit settings (standardised coordinates)."""

    ridge_per_sample: float = 1e-5   # ridge = this * n: stabilises, barely biases
    max_iter: int = 20
    prune_kappa: float = 25.0        # keep a term only if it explains > kappa sigma^2 (0: off)
    tie_rtol: float = 0.02           # prefer the sparser lambda within 2 % of the best CV error
    # Lower bound of each column's scale (its spread over the flight envelope): closed-loop
    # data barely vary many columns, and a data-only scale then lets the fit buy a tiny
    # gain with a huge coefficient that blows up off the data. None: data scales only.
    column_floor: tuple[float, ...] | None = None


def _scales(theta: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Column scale = standard deviation (RMS for constant columns), output scale = RMS.

    Centred column scales make a threshold act on the part of a term that varies: a
    near-constant column such as cos(theta) at small angles cannot hide a large spurious
    coefficient behind the constant term. Dead columns get scale 1 and are never selected.
    """
    rms = np.sqrt(np.mean(theta**2, axis=0))
    std = np.std(theta, axis=0)
    s = np.where(std > 1e-9 * rms, std, rms)
    s = np.where(s > 1e-12 * max(float(np.max(s)), 1e-300), s, 1.0)
    t = np.sqrt(np.mean(y**2, axis=0))
    t = np.where(t > 0, t, 1.0)
    return s, t


def _live_columns(theta: np.ndarray) -> np.ndarray:
    s = np.sqrt(np.mean(theta**2, axis=0))
    return s > 1e-12 * max(float(np.max(s)), 1e-300)


def _fit_scaled(gs: GramData, thresholds: np.ndarray, cfg: FitConfig,
                candidates: np.ndarray, memos: list[dict] | None = None) -> np.ndarray:
    """STLSQ per output, then significance pruning with the fit's own noise estimate.

    ``memos`` (one dict per output, for this ``gs`` and ``candidates`` only): solves and
    prunes already done on it, reused (a lambda grid on one fold: the same result, ~3x
    faster, since most lambdas end on supports another one reached)."""
    ridge = cfg.ridge_per_sample * gs.n
    out = np.zeros((gs.G.shape[0], gs.b.shape[1]))
    for i in range(gs.b.shape[1]):
        memo = None if memos is None else memos[i]
        c = _stlsq_vec(gs.G, gs.b[:, i], thresholds[i], ridge, cfg.max_iter, candidates,
                       unbias_ridge=ridge if cfg.column_floor is not None else 0.0,
                       memo=memo)
        key = None if memo is None else ("prune", c.tobytes())
        if key is not None and key in memo:
            out[:, i] = memo[key]
            continue
        k = np.count_nonzero(c)
        sse = max(float(gs.yy[i] - 2 * c @ gs.b[:, i] + c @ gs.G @ c), 0.0)
        out[:, i] = _prune(gs.G, gs.b[:, i], c, sse / max(gs.n - k, 1), cfg.prune_kappa,
                           ridge)
        if key is not None:
            memo[key] = out[:, i].copy()
    return out


def _unscale(coef_s: np.ndarray, s: np.ndarray, t: np.ndarray) -> np.ndarray:
    return coef_s * t[None, :] / s[:, None]


def fit_baseline(Theta: np.ndarray, Y: np.ndarray,
                 lambdas_grid: Sequence[float] = DEFAULT_LAMBDAS, n_folds: int = 5,
                 feature_names: Sequence[str] | None = None,
                 config: FitConfig | None = None) -> SparseModel:
    """Baseline model (Eqs. 18-21), lambda per output chosen once by time-series CV.

    The data are cut into ``n_folds + 1`` consecutive blocks; fold k trains on blocks
    0..k-1 and validates on block k (forward chaining: never trains on the future). The
    per-block Gram matrices are computed once, so each fold and grid point costs only the
    small STLSQ solves. Per output, the largest lambda whose mean validation MSE is within
    ``tie_rtol`` of the best is chosen (sparser among equals), then the model is refit on
    all data.
    """
    cfg = config or FitConfig()
    theta = np.asarray(Theta, dtype=float)
    y = np.asarray(Y, dtype=float)
    n, n_f = theta.shape
    if y.shape != (n, N_OUT):
        raise ValueError(f"Y must be ({n}, {N_OUT}), got {y.shape}")
    if not (np.all(np.isfinite(theta)) and np.all(np.isfinite(y))):
        raise ValueError("Theta and Y must be finite")
    grid = np.array(sorted(set(float(v) for v in lambdas_grid)))
    if grid.size == 0 or np.any(grid < 0):
        raise ValueError("lambda grid must be non-empty and >= 0")
    if n_folds < 1 or n < 2 * (n_folds + 1):
        raise ValueError(f"need n_folds >= 1 and at least {2 * (n_folds + 1)} samples")
    names = tuple(feature_names) if feature_names is not None else tuple(
        f"theta_{j}" for j in range(n_f))
    s, t = _scales(theta, y)
    if cfg.column_floor is not None:
        if len(cfg.column_floor) != n_f:
            raise ValueError(f"column_floor needs {n_f} values, got {len(cfg.column_floor)}")
        s = np.maximum(s, np.asarray(cfg.column_floor, dtype=float))
    live = _live_columns(theta)
    edges = np.linspace(0, n, n_folds + 2).astype(int)
    blocks = [GramData.from_data(theta[a:b], y[a:b]).scaled(s, t)
              for a, b in zip(edges[:-1], edges[1:], strict=True)]
    cv_mse = np.zeros((grid.size, N_OUT))
    train = blocks[0]
    for k in range(1, n_folds + 1):
        val = blocks[k]
        memos: list[dict] = [{} for _ in range(N_OUT)]      # this fold's training set
        for li, lam in enumerate(grid):
            coef_s = _fit_scaled(train, np.full(N_OUT, lam), cfg, live, memos)
            cv_mse[li] += val.sse(coef_s) / val.n / n_folds
        train = train + val
    lambdas = np.empty(N_OUT)
    for i in range(N_OUT):
        best = float(np.min(cv_mse[:, i]))
        ok = np.flatnonzero(cv_mse[:, i] <= best * (1 + cfg.tie_rtol) + 1e-300)
        lambdas[i] = grid[int(np.max(ok))]
    full = train
    coef = _unscale(_fit_scaled(full, lambdas, cfg, live), s, t)
    noise = _noise_rms(full, coef / t[None, :] * s[:, None], t)
    return SparseModel(coef, names, tuple(lambdas), s, t, noise, n)


def _noise_rms(gs: GramData, coef_s: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Residual RMS per output (output units), corrected for the fitted degrees of freedom."""
    k = np.count_nonzero(coef_s, axis=0)
    dof = np.maximum(gs.n - k, 1)
    return np.sqrt(gs.sse(coef_s) / dof) * t


# --------------------------------------------------------------------------- divergence


@dataclass(frozen=True)
class DivergenceConfig:
    """Divergence test: error may exceed its baseline by exp(log_tolerance + lambda_max T_w).

    ``window`` samples are averaged (T_w is their time span); ``k_on`` consecutive samples
    over the bound switch divergence on, ``m_off`` consecutive samples under switch it off.
    """

    window: int = 4
    log_tolerance: float = math.log(3.0)
    k_on: int = 2
    m_off: int = 10

    def __post_init__(self) -> None:
        if self.window < 1 or self.k_on < 1 or self.m_off < 1 or self.log_tolerance <= 0:
            raise ValueError("window, k_on, m_off must be >= 1 and log_tolerance > 0")


@dataclass(frozen=True)
class DivergenceStatus:
    t_us: int
    diverged: bool
    event: str | None              # 'on' | 'off' | None (edge at this sample)
    log_error_ratio: float         # log(windowed normalised RMS error / baseline)
    log_bound: float               # log_tolerance + max(lambda_max, 0) * T_w
    growth_rate_1_s: float         # log_error_ratio / T_w, compare with lambda_max (Eq. 24)
    lambda_max_1_s: float
    onset_t_us: int | None         # first over-bound sample of the run that switched it on
    detection_t_us: int | None     # sample at which it switched on


class DivergenceDetector:
    """Quade et al. (2018) divergence test on the discrepancy model's one-step residuals.

    Per sample: e_i = (y_i - Theta psi_i) / sigma_i with sigma_i the baseline noise RMS;
    E = max_i sqrt(mean over the last ``window`` samples of e_i^2) is the error relative
    to its baseline (E ~ 1 while the model is valid). The model's own instability lambda_max
    (largest real Jacobian eigenvalue of physics + learned dynamics, from the caller) lets
    errors grow like exp(lambda_max t); divergence is declared when
    ``log E > log_tolerance + max(lambda_max, 0) T_w`` (Eq. 24 rearranged), with k_on/m_off
    hysteresis. Running sums make every update O(1).
    """

    def __init__(self, noise_rms: np.ndarray, config: DivergenceConfig | None = None) -> None:
        self.config = config or DivergenceConfig()
        self.reset(noise_rms)

    def reset(self, noise_rms: np.ndarray | None = None) -> None:
        if noise_rms is not None:
            sigma = np.asarray(noise_rms, dtype=float)
            if sigma.ndim != 1 or not np.all(np.isfinite(sigma)) or np.any(sigma <= 0):
                raise ValueError("noise_rms must be a finite positive vector")
            self._inv_sigma = 1.0 / sigma
        w = self.config.window
        self._e2 = np.zeros((w, self._inv_sigma.size))
        self._sum = np.zeros(self._inv_sigma.size)
        self._t = np.zeros(w + 1, dtype=np.int64)
        self._count = 0
        self._over = self._under = 0
        self._run_start: int | None = None
        self.diverged = False
        self.onset_t_us: int | None = None
        self.detection_t_us: int | None = None
        self.n_ignored = 0

    def update(self, t_us: int, residual: np.ndarray, lambda_max_1_s: float) -> DivergenceStatus:
        cfg = self.config
        r = np.asarray(residual, dtype=float)
        lam = float(lambda_max_1_s) if math.isfinite(lambda_max_1_s) else 0.0
        if r.shape != self._inv_sigma.shape or not np.all(np.isfinite(r)):
            self.n_ignored += 1
            return self._status(int(t_us), None, math.nan, math.nan, math.nan, lam)
        e2 = (r * self._inv_sigma) ** 2
        slot = self._count % cfg.window
        self._sum += e2 - self._e2[slot]
        self._e2[slot] = e2
        self._t[self._count % (cfg.window + 1)] = int(t_us)
        self._count += 1
        if self._count % 4096 == 0:           # refresh the running sum against rounding drift
            self._sum = self._e2.sum(axis=0)
        if self._count <= cfg.window:
            return self._status(int(t_us), None, math.nan, math.nan, math.nan, lam)
        oldest = self._t[self._count % (cfg.window + 1)]
        span_s = max((int(t_us) - int(oldest)) * 1e-6, 1e-9)
        log_ratio = 0.5 * math.log(max(float(np.max(self._sum)) / cfg.window, 1e-300))
        bound = cfg.log_tolerance + max(lam, 0.0) * span_s
        event = None
        if log_ratio > bound:
            self._under = 0
            if self._over == 0:
                self._run_start = int(t_us)
            self._over += 1
            if not self.diverged and self._over >= cfg.k_on:
                self.diverged, event = True, "on"
                self.onset_t_us, self.detection_t_us = self._run_start, int(t_us)
        else:
            self._over = 0
            self._under += 1
            if self.diverged and self._under >= cfg.m_off:
                self.diverged, event = False, "off"
        return self._status(int(t_us), event, log_ratio, bound, log_ratio / span_s, lam)

    def _status(self, t_us: int, event: str | None, log_ratio: float, bound: float,
                rate: float, lam: float) -> DivergenceStatus:
        return DivergenceStatus(t_us, self.diverged, event, log_ratio, bound, rate, lam,
                                self.onset_t_us, self.detection_t_us)


# --------------------------------------------------------------------------- recovery


@dataclass(frozen=True)
class RecoveryConfig:
    """Recovery settings (standardised coordinates, ridges per sample)."""

    modification_ridge_per_sample: float = 1e-4   # small: short windows, few active terms
    addition_ridge_per_sample: float = 1e-2       # larger: many inactive, collinear columns
    addition_residual_factor: float = 1.5         # try addition only if residual RMS > f sigma
    change_residual_factor: float = 1.5           # refit an output only if its RMS > f sigma
    prune_kappa: float = 25.0                     # as FitConfig.prune_kappa, baseline sigma
    max_iter: int = 20


@dataclass(frozen=True, eq=False)
class RecoveryReport:
    """What each step of ``recover`` changed, per output name."""

    steps: tuple[str, ...]                           # steps that changed the model
    outputs: tuple[str, ...] = ()                    # outputs that were refit
    modified: dict[str, float] = field(default_factory=dict)   # max relative coef change
    deleted: dict[str, tuple[str, ...]] = field(default_factory=dict)
    added: dict[str, tuple[str, ...]] = field(default_factory=dict)
    residual_rms: dict[str, float] = field(default_factory=dict)  # after modification
    n_samples: int = 0


def _check_window(model: SparseModel, theta: np.ndarray, y: np.ndarray) -> None:
    n_f = len(model.feature_names)
    if theta.ndim != 2 or theta.shape[1] != n_f or y.shape != (theta.shape[0], N_OUT):
        raise ValueError(f"Theta (n, {n_f}) and Y (n, {N_OUT}) expected, got {theta.shape}, "
                         f"{y.shape}")
    if theta.shape[0] < 1 or not (np.all(np.isfinite(theta)) and np.all(np.isfinite(y))):
        raise ValueError("recovery window must be non-empty and finite")


def modify(model: SparseModel, Theta_new: np.ndarray, Y_new: np.ndarray,
           ridge_per_sample: float = RecoveryConfig.modification_ridge_per_sample
           ) -> SparseModel:
    """Step 1 alone: least-squares refit of the active terms only, O(n k^2 + k^3)."""
    theta = np.asarray(Theta_new, dtype=float)
    y = np.asarray(Y_new, dtype=float)
    _check_window(model, theta, y)
    s, t = model.column_scale, model.target_scale
    active = np.flatnonzero(np.any(model.support, axis=1))
    coef = np.zeros_like(model.coef)
    if active.size:
        ta = theta[:, active] / s[active]
        ga = ta.T @ ta
        ba = ta.T @ (y / t)
        ridge = ridge_per_sample * theta.shape[0]
        for i in range(N_OUT):
            loc = np.flatnonzero(model.support[active, i])
            if loc.size:
                c = _solve_sym(ga[np.ix_(loc, loc)] + ridge * np.eye(loc.size), ba[loc, i])
                coef[active[loc], i] = c * t[i] / s[active[loc]]
    return _replace_coef(model, coef, theta.shape[0])


def offset_update(model: SparseModel, Theta_new: np.ndarray, Y_new: np.ndarray,
                  constant: str = "1") -> SparseModel:
    """The cheapest modification: re-fit only the constant term, every other term fixed.

    One coefficient per output, so a window of a few dozen samples after an abrupt change
    (a lost wing: a new moment and force at the flight condition) supports it even when the
    model has many terms, which a full modification could not refit from so few samples.
    The constant becomes the old one plus the mean residual of the window.
    """
    theta = np.asarray(Theta_new, dtype=float)
    y = np.asarray(Y_new, dtype=float)
    _check_window(model, theta, y)
    if constant not in model.feature_names:
        raise ValueError(f"the library has no constant term {constant!r}")
    j = model.feature_names.index(constant)
    coef = np.array(model.coef, dtype=float)
    resid = y - theta @ coef
    col = theta[:, j]
    coef[j, :] += (col @ resid) / max(float(col @ col), 1e-300)
    return _replace_coef(model, coef, theta.shape[0])


def _replace_coef(model: SparseModel, coef: np.ndarray, n: int) -> SparseModel:
    return SparseModel(coef, model.feature_names, model.lambdas, model.column_scale,
                       model.target_scale, model.noise_rms, n, model.output_names)


def recover(model: SparseModel, Theta_new: np.ndarray, Y_new: np.ndarray,
            config: RecoveryConfig | None = None,
            outputs: Sequence[int] | None = None) -> tuple[SparseModel, RecoveryReport]:
    """Adaptive recovery (Sec. 2.2.3) of ``model`` on a post-change window.

    Only outputs the current model no longer explains are refit (``outputs``, or by default
    those whose window residual RMS exceeds ``change_residual_factor`` x the baseline
    noise): refitting a valid output from a short window only adds estimation noise. Per
    refit output with active set S: (1) modification, ridge LSQ on S (coefficients c_S,
    residual r); (2) deletion, STLSQ restricted to S with the output's lambda; (3) addition,
    only if the RMS of r exceeds ``addition_residual_factor`` x the baseline noise: STLSQ of
    r on the inactive terms (right-hand side from the Gram matrix, b_I - G_IS c_S), giving
    A; if A is not empty, STLSQ on S u A re-decides the deletions with the new terms
    present. Every STLSQ ends with an unregularised refit on its support; significance
    pruning (``prune_kappa``, baseline noise) follows. One Gram matrix of the window serves
    all steps.
    """
    cfg = config or RecoveryConfig()
    theta = np.asarray(Theta_new, dtype=float)
    y = np.asarray(Y_new, dtype=float)
    _check_window(model, theta, y)
    s, t = model.column_scale, model.target_scale
    gs = GramData.from_data(theta, y).scaled(s, t)
    n = gs.n
    r_mod = cfg.modification_ridge_per_sample * n
    r_add = cfg.addition_ridge_per_sample * n
    live = _live_columns(theta)
    old_s = model.coef / t[None, :] * s[:, None]
    steps: set[str] = set()
    modified: dict[str, float] = {}
    deleted: dict[str, tuple[str, ...]] = {}
    added: dict[str, tuple[str, ...]] = {}
    resid: dict[str, float] = {}
    names = model.feature_names
    old_rms = np.sqrt(gs.sse(old_s) / n) * t
    if outputs is None:
        todo = [i for i in range(N_OUT)
                if old_rms[i] > cfg.change_residual_factor * model.noise_rms[i]]
    else:
        todo = sorted({int(i) for i in outputs})
    new_s = old_s.copy()
    for i in todo:
        out = model.output_names[i]
        lam = model.lambdas[i]
        act = model.support[:, i] & live
        idx = np.flatnonzero(act)
        c_mod = np.zeros(len(names))
        if idx.size:
            c_mod[idx] = _solve_sym(gs.G[np.ix_(idx, idx)] + r_mod * np.eye(idx.size),
                                    gs.b[idx, i])
            rel = np.abs(c_mod[idx] - old_s[idx, i]) / np.maximum(np.abs(old_s[idx, i]), 1e-12)
            modified[out] = float(np.max(rel))
            if modified[out] > 1e-3:
                steps.add("modification")
        c_del = _stlsq_vec(gs.G, gs.b[:, i], lam, r_mod, cfg.max_iter, act, unbias_ridge=r_mod)
        final = c_del
        # The residual of the modification fit (all active terms kept) drives the addition:
        # a term the deletion step dropped only because the change is not yet explained
        # would otherwise be replaced by collinear substitutes (rate*T for rate).
        sse = max(float(gs.yy[i] - 2 * c_mod @ gs.b[:, i] + c_mod @ gs.G @ c_mod), 0.0)
        rms = math.sqrt(sse / n) * t[i]
        resid[out] = rms
        new = np.zeros(len(names), bool)
        if rms > cfg.addition_residual_factor * model.noise_rms[i]:
            b_res = gs.b[:, i] - gs.G[:, act] @ c_mod[act]
            c_add = _stlsq_vec(gs.G, b_res, lam, r_add, cfg.max_iter, live & ~act,
                               unbias=False)
            new = c_add != 0
            if np.any(new):
                # Deletions are decided again with the added terms present.
                final = _stlsq_vec(gs.G, gs.b[:, i], lam, r_mod, cfg.max_iter, act | new,
                                   unbias_ridge=r_mod)
        final = _prune(gs.G, gs.b[:, i], final, (model.noise_rms[i] / t[i]) ** 2,
                       cfg.prune_kappa, r_mod)
        gone = tuple(names[j] for j in idx if final[j] == 0)
        if gone:
            deleted[out] = gone
            steps.add("deletion")
        new_terms = tuple(names[j] for j in np.flatnonzero(new & (final != 0)))
        if new_terms:
            added[out] = new_terms
            steps.add("addition")
        new_s[:, i] = final
    coef = _unscale(new_s, s, t)
    order = ("modification", "deletion", "addition")
    report = RecoveryReport(tuple(k for k in order if k in steps),
                            tuple(model.output_names[i] for i in todo), modified, deleted,
                            added, resid, n)
    return _replace_coef(model, coef, n), report
