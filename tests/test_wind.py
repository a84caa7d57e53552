"""Tests for sim_bridge.wind: Dryden statistics and spectrum, determinism, Wind composition."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import integrate, signal

from sim_bridge import wind
from sim_bridge.wind import (
    DrydenConfig,
    DrydenTurbulence,
    Wind,
    WindConfig,
    dryden_parameters,
    dryden_psd,
    sinusoidal_wind_frd_m_s,
)

# h = 10 m, V = 50 m/s: T_u = T_v = 1.35 s, T_w = 0.2 s, so long runs are cheap.
SHORT_T = DrydenConfig(altitude_m=10.0, airspeed_m_s=50.0, wind20_m_s=7.7, dt_s=0.01)


def _integrated_rho2_s(cfg: DrydenConfig, i: int, sigma2: float) -> float:
    """int_{-inf}^{inf} rho(tau)^2 d tau = pi int_0^inf Phi^2 d omega / sigma^4 (Parseval)."""
    val, _ = integrate.quad(lambda w: dryden_psd(w, i, cfg) ** 2, 0.0, np.inf, limit=200)
    return math.pi * val / sigma2**2


# ----------------------------------------------------------------------------- parameters


def test_parameters_at_1000_ft_are_exact() -> None:
    # 0.177 + 0.000823 * 1000 = 1: all scale lengths are h and all sigmas are 0.1 W20.
    sigma, length = dryden_parameters(DrydenConfig(altitude_m=304.8, wind20_m_s=10.0))
    np.testing.assert_allclose(length, [304.8, 304.8, 304.8], rtol=1e-12)
    np.testing.assert_allclose(sigma, [1.0, 1.0, 1.0], rtol=1e-12)


def test_parameters_at_20_ft_in_feet() -> None:
    h_ft = 20.0
    k = 0.177 + 0.000823 * h_ft
    turb = DrydenTurbulence(DrydenConfig(altitude_m=h_ft * 0.3048, wind20_m_s=7.7), seed=0)
    np.testing.assert_allclose(turb.length_scale_m,
                               np.array([h_ft / k**1.2, h_ft / k**1.2, h_ft]) * 0.3048)
    np.testing.assert_allclose(turb.sigma_m_s, [0.77 / k**0.4, 0.77 / k**0.4, 0.77])


@pytest.mark.parametrize("cfg", [DrydenConfig(), SHORT_T, DrydenConfig(altitude_m=300.0)])
@pytest.mark.parametrize("component", ["u", "v", "w"])
def test_psd_integrates_to_variance(cfg: DrydenConfig, component: str) -> None:
    sigma, _ = dryden_parameters(cfg)
    i = "uvw".index(component)
    val, _ = integrate.quad(lambda w: dryden_psd(w, component, cfg), 0.0, np.inf, limit=200)
    assert val == pytest.approx(sigma[i] ** 2, rel=1e-6)


def test_hover_airspeed_is_clamped() -> None:
    a = DrydenTurbulence(DrydenConfig(airspeed_m_s=0.0), seed=5).sample(200)
    b = DrydenTurbulence(DrydenConfig(airspeed_m_s=1.0), seed=5).sample(200)
    c = DrydenTurbulence(DrydenConfig(airspeed_m_s=2.0), seed=5).sample(200)
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, c)


# ----------------------------------------------------------------------------- statistics


@pytest.mark.parametrize("dt_s, n", [(0.01, 1 << 21), (2.0, 1 << 16)])
def test_variance_matches_sigma_squared(dt_s: float, n: int) -> None:
    """Exact discretisation: variance is sigma^2 both for dt << T and for dt > T."""
    cfg = DrydenConfig(altitude_m=10.0, airspeed_m_s=50.0, dt_s=dt_s)
    turb = DrydenTurbulence(cfg, seed=11)
    x = turb.sample(n)
    sigma2 = turb.sigma_m_s**2
    for i in range(3):
        # Var(s^2)/sigma^4 = (2/N) sum_k rho_k^2; the sum is bounded by 1 + int rho^2 / dt.
        se = math.sqrt(2.0 / n * (1.0 + _integrated_rho2_s(cfg, i, sigma2[i]) / dt_s))
        assert 6.0 * se < 0.10, f"run too short for a sound test (se={se:.3f})"
        assert np.mean(x[:, i] ** 2) == pytest.approx(sigma2[i], rel=0.10)


def test_initial_state_is_stationary() -> None:
    # Across seeds, the very first value already has variance sigma^2 (no transient).
    turb = DrydenTurbulence(DrydenConfig(), seed=0)
    n = 6000  # se = sqrt(2 / n) = 1.8 %, so 10 % is > 5 se
    first = np.empty((n, 3))
    for s in range(n):
        turb.reset(seed=s)
        first[s] = turb.gust_m_s
    np.testing.assert_allclose(np.mean(first**2, axis=0), turb.sigma_m_s**2, rtol=0.10)


def test_spectrum_follows_dryden_shape() -> None:
    # h = 100 m, V = 100 m/s: T_u = T_v = 2.6 s, T_w = 1.0 s; fs = 100 Hz.
    cfg = DrydenConfig(altitude_m=100.0, airspeed_m_s=100.0, dt_s=0.01)
    turb = DrydenTurbulence(cfg, seed=3)
    x = turb.sample(1 << 21)
    fs = 1.0 / cfg.dt_s
    f, pxx = signal.welch(x, fs=fs, nperseg=1 << 14, detrend=False, axis=0)
    # Welch is one-sided per Hz; Phi(omega) d omega = P(f) df with omega = 2 pi f.
    phi_est = pxx / (2.0 * math.pi)
    for i in range(3):
        t = turb.length_scale_m[i] / cfg.airspeed_m_s
        f_corner = 1.0 / (2.0 * math.pi * t)
        analytic = turb.dryden_psd(2.0 * math.pi * f, i)
        for lo, hi in [(0.3, 0.6), (0.8, 1.25), (2.0, 4.0), (8.0, 16.0)]:
            band = (f >= lo * f_corner) & (f < hi * f_corner)
            assert band.sum() >= 3
            ratio = phi_est[band, i].mean() / analytic[band].mean()
            assert ratio == pytest.approx(1.0, abs=0.25), (i, lo, ratio)
        # Above the corner (and well below Nyquist, where aliasing flattens it) Phi ~ omega^-2.
        hf = (f >= 10.0 * f_corner) & (f <= fs / 20.0)
        slope = np.polyfit(np.log10(f[hf]), np.log10(phi_est[hf, i]), 1)[0]
        assert slope == pytest.approx(-2.0, abs=0.15), (i, slope)


# ----------------------------------------------------------------------------- determinism


def test_same_seed_same_wind_different_seed_different_wind() -> None:
    a = DrydenTurbulence(DrydenConfig(), seed=42).sample(500)
    b = DrydenTurbulence(DrydenConfig(), seed=42).sample(500)
    c = DrydenTurbulence(DrydenConfig(), seed=43).sample(500)
    np.testing.assert_array_equal(a, b)
    assert np.all(np.abs(a - c).max(axis=0) > 1e-3)


def test_step_and_sample_agree(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(wind, "_SAMPLE_CHUNK", 7)  # force many chunk boundaries
    by_step = DrydenTurbulence(DrydenConfig(), seed=9)
    by_sample = DrydenTurbulence(DrydenConfig(), seed=9)
    np.testing.assert_array_equal(by_step.gust_m_s, by_sample.gust_m_s)
    stepped = np.array([by_step.step() for _ in range(300)])
    sampled = np.concatenate([by_sample.sample(100), by_sample.sample(1),
                              by_sample.sample(0), by_sample.sample(199)])
    np.testing.assert_allclose(sampled, stepped, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(by_sample.advance(50), np.array(
        [by_step.step() for _ in range(50)])[-1], rtol=1e-12, atol=1e-12)


def test_reset_replays_the_stream() -> None:
    turb = DrydenTurbulence(DrydenConfig(), seed=1)
    first = turb.sample(50)
    turb.reset()
    np.testing.assert_array_equal(turb.sample(50), first)
    turb.reset(seed=2)
    np.testing.assert_array_equal(turb.sample(50), DrydenTurbulence(DrydenConfig(), 2).sample(50))


def test_sample_handles_long_runs_in_chunks() -> None:
    turb = DrydenTurbulence(DrydenConfig(), seed=0)
    x = turb.sample(2_000_000)
    assert x.shape == (2_000_000, 3) and np.all(np.isfinite(x))


# ----------------------------------------------------------------------------- sinusoid, Wind


def test_sinusoid_values() -> None:
    np.testing.assert_array_equal(sinusoidal_wind_frd_m_s(0.0), [0.0, 0.0, 0.0])
    assert sinusoidal_wind_frd_m_s(math.pi / 16.0)[0] == 1.0  # sin(pi/2)
    t = 0.37
    np.testing.assert_allclose(sinusoidal_wind_frd_m_s(t, (2.0, -1.0, 0.5)),
                               [2.0 * math.sin(8.0 * t), -math.sin(6.01 * t),
                                0.5 * math.sin(4.02 * t)], rtol=0, atol=1e-15)
    ts = np.array([[0.1, 0.2], [0.3, 0.4]])
    out = sinusoidal_wind_frd_m_s(ts)
    assert out.shape == (2, 2, 3)
    np.testing.assert_allclose(out[1, 0], sinusoidal_wind_frd_m_s(0.3), atol=1e-15)


def test_wind_none_is_calm() -> None:
    w = Wind.none()
    for t in (0.0, 0.1, 5.0, 1e4):
        np.testing.assert_array_equal(w.at(t), [0.0, 0.0, 0.0])


def test_wind_sums_steady_and_sinusoid() -> None:
    cfg = WindConfig(sinusoid=True, sinusoid_amplitude_m_s=(1.0, 2.0, 3.0),
                     steady_frd_m_s=(4.0, -1.0, 0.5))
    w = Wind(cfg, seed=0)
    for t in (0.0, 0.25, 1.7):
        expected = np.array([4.0 + math.sin(8.0 * t), -1.0 + 2.0 * math.sin(6.01 * t),
                             0.5 + 3.0 * math.sin(4.02 * t)])
        np.testing.assert_allclose(w.at(t), expected, rtol=0, atol=1e-14)


def test_wind_dryden_on_its_grid_with_zero_order_hold() -> None:
    dcfg = DrydenConfig(dt_s=0.01)
    ref = DrydenTurbulence(dcfg, seed=7)
    expected = np.vstack([ref.gust_m_s, ref.sample(100)])  # grid points k = 0..100
    w = Wind(WindConfig(dryden=dcfg, steady_frd_m_s=(1.0, 0.0, 0.0)), seed=7)
    for k in range(101):
        t = k * 0.01
        np.testing.assert_allclose(w.at(t), expected[k] + [1.0, 0.0, 0.0], atol=1e-12)
        if k < 100:  # held between grid points; repeated t is stable
            mid = w.at(t + 0.004)
            np.testing.assert_array_equal(w.at(t + 0.004), mid)
            np.testing.assert_allclose(mid, expected[k] + [1.0, 0.0, 0.0], atol=1e-12)


def test_wind_does_not_depend_on_query_pattern() -> None:
    cfg = WindConfig(dryden=DrydenConfig(), sinusoid=True)
    dense, sparse = Wind(cfg, seed=3), Wind(cfg, seed=3)
    for t in np.arange(0.0, 2.0, 0.0007):
        dense.at(float(t))
    t_end = 1.9999
    np.testing.assert_allclose(dense.at(t_end), sparse.at(t_end), rtol=1e-12, atol=1e-12)


def test_wind_time_does_not_go_backwards() -> None:
    w = Wind(WindConfig(dryden=DrydenConfig()), seed=0)
    w.at(1.0)
    w.at(1.0)  # equal time is fine
    with pytest.raises(ValueError, match="backwards"):
        w.at(0.999)
    with pytest.raises(ValueError):
        w.at(float("nan"))
    with pytest.raises(ValueError):
        Wind.none().at(-0.1)


# ----------------------------------------------------------------------------- validation


@pytest.mark.parametrize("kwargs", [
    {"altitude_m": 2.9}, {"altitude_m": 306.0}, {"altitude_m": float("nan")},
    {"airspeed_m_s": -1.0}, {"airspeed_m_s": float("inf")},
    {"wind20_m_s": 0.0}, {"wind20_m_s": -3.0}, {"wind20_m_s": float("nan")},
    {"dt_s": 0.0}, {"dt_s": -0.01}, {"dt_s": float("inf")}, {"dt_s": "fast"},
])
def test_invalid_dryden_config_raises(kwargs: dict) -> None:
    with pytest.raises(ValueError):
        DrydenConfig(**kwargs)


@pytest.mark.parametrize("kwargs", [
    {"sinusoid_amplitude_m_s": (1.0, 1.0)},
    {"sinusoid_amplitude_m_s": (1.0, float("nan"), 1.0)},
    {"steady_frd_m_s": (0.0, 0.0, 0.0, 0.0)},
    {"steady_frd_m_s": (0.0, float("inf"), 0.0)},
    {"dryden": {"altitude_m": 50.0}},
    {"sinusoid": "yes"},
])
def test_invalid_wind_config_raises(kwargs: dict) -> None:
    with pytest.raises(ValueError):
        WindConfig(**kwargs)


def test_invalid_arguments_raise() -> None:
    turb = DrydenTurbulence(DrydenConfig(), seed=0)
    with pytest.raises(ValueError):
        turb.sample(-1)
    with pytest.raises(ValueError):
        turb.dryden_psd(1.0, "x")
    with pytest.raises(ValueError):
        dryden_psd(-1.0, "u")
    with pytest.raises(ValueError):
        sinusoidal_wind_frd_m_s(0.0, (1.0, 1.0))
