"""Adaptive SINDy: baseline recovery of a planted discrepancy, pysindy equivalence,
divergence detection latency and recovery sample efficiency.

Data: smooth random flight (sums of sinusoids, 0.05-3 Hz) at 100 Hz; a planted sparse,
physically motivated discrepancy on the library features (drag, thrust coefficient, vane
effectiveness, rate damping). Sensor noise: accelerometer white 0.05 m/s^2; gyro white
0.01 rad/s (vibration-dominated, ~5x a MEMS datasheet) differentiated by the real
``AngularAccelEstimator`` (15 Hz), which gives ~0.43 rad/s^2 of coloured angular-acceleration
noise; measured state noise 0.03 m/s, 0.003 rad, 0.01 rad/s enters the features.

Excitation: thrust spans ~1-30 N (climbs and descents). Over a hover-only thrust band the
library's rate*omega_r, rate and rate*T columns (and V_af*vb, vb, vb*T) agree to ~1 %, and no
sparse regression can tell them apart at this noise: with T = 15.7 +- 3 N RMS 0/4 seeds gave
the exact support, with +- 4.5 N 6/8, with +- 6 N (used here) 8/8.
"""

import dataclasses
import warnings

import numpy as np
import pytest
from pysindy.optimizers import STLSQ

from dfav_fc.core.discrepancy import AngularAccelConfig, AngularAccelEstimator
from dfav_fc.core.library import (
    N_OUT,
    augmented_dynamics,
    default_library,
    flatten_coefficients,
    largest_real_eigenvalue_1_s,
)
from dfav_fc.core.params import VehicleParams
from dfav_fc.core.sindy import (
    DEFAULT_LAMBDAS,
    DivergenceConfig,
    DivergenceDetector,
    GramData,
    fit_baseline,
    modify,
    recover,
    stlsq_gram,
)
from dfav_fc.core.trim import trim_hover
from ground_tools import bench_learner

P = VehicleParams()
LIB = default_library(P)
DT_US = 10_000

PLANTED = {0: {"V_af*vb_x": -0.06, "|V_B|*vb_x": -0.01},
           1: {"V_af*vb_y": -0.06, "vb_y": 0.1},
           2: {"T": -0.1, "|V_B|*vb_z": -0.02, "1": 0.3},
           3: {"V_af^2*u11": 0.25, "p": -0.5},
           4: {"V_af^2*u12": 0.25, "q": -0.5, "vb_x": 0.1},
           5: {"V_af^2*u13": 0.3, "T": 0.2}}


def coef_of(terms: dict[int, dict[str, float]]) -> np.ndarray:
    c = np.zeros((LIB.n_features, N_OUT))
    for i, d in terms.items():
        for name, v in d.items():
            c[LIB.names.index(name), i] = v
    return c


C0 = coef_of(PLANTED)


def _smooth(rng: np.random.Generator, n: int, fmax: float = 1.5, k: int = 6) -> np.ndarray:
    t = np.arange(n) * DT_US * 1e-6
    f = rng.uniform(0.05, fmax, k)
    ph = rng.uniform(0, 2 * np.pi, k)
    a = rng.normal(size=k)
    s = (a[:, None] * np.sin(2 * np.pi * f[:, None] * t + ph[:, None])).sum(0)
    return s / np.sqrt(np.mean(s**2))


def flight(n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    x = np.zeros((n, 12))
    for i, amp in zip(range(3, 6), (4.0, 3.0, 1.5), strict=True):
        x[:, i] = amp * _smooth(rng, n)
    x[:, 6] = 0.15 * _smooth(rng, n)
    x[:, 7] = 0.15 * _smooth(rng, n)
    x[:, 8] = np.cumsum(0.2 * _smooth(rng, n)) * DT_US * 1e-6
    for i in range(9, 12):
        x[:, i] = 0.6 * _smooth(rng, n, fmax=3.0)
    u = np.zeros((n, 4))
    u[:, 0] = 15.68 + 6.0 * _smooth(rng, n)
    for i in range(1, 4):
        u[:, i] = 0.03 * _smooth(rng, n, fmax=3.0)
    return x, u


def angular_noise(rng: np.random.Generator, n: int, sigma_gyro: float = 0.01) -> np.ndarray:
    """Gyro white noise through the real differentiator: what the targets really carry."""
    est = AngularAccelEstimator(AngularAccelConfig(cutoff_hz=15.0))
    out = [est.update(k * DT_US, g) for k, g in enumerate(rng.normal(0, sigma_gyro, (n + 2, 3)))]
    return np.array([o[1] for o in out if o is not None])[:n]


def dataset(n: int, seed: int, coef: np.ndarray, noisy: bool = True):
    x, u = flight(n, seed)
    y = LIB.evaluate(x, u) @ coef
    if not noisy:
        return LIB.evaluate(x, u), y
    rng = np.random.default_rng(1000 + seed)
    y = y + np.column_stack([rng.normal(0, 0.05, (n, 3)), angular_noise(rng, n)])
    xm = x.copy()
    xm[:, 3:6] += rng.normal(0, 0.03, (n, 3))
    xm[:, 6:9] += rng.normal(0, 0.003, (n, 3))
    xm[:, 9:12] += rng.normal(0, 0.01, (n, 3))
    return LIB.evaluate(xm, u), y


def accurate(coef: np.ndarray, truth: np.ndarray, rel: float) -> bool:
    sup = truth != 0
    return bool(np.array_equal(coef != 0, sup)
                and np.all(np.abs(coef[sup] - truth[sup]) <= rel * np.abs(truth[sup])))


@pytest.fixture(scope="module")
def baseline():
    theta, y = dataset(3000, 0, C0)
    return fit_baseline(theta, y, feature_names=LIB.names)


def test_clean_data_exact_support_within_1_percent():
    theta, y = dataset(2000, 0, C0, noisy=False)
    model = fit_baseline(theta, y, feature_names=LIB.names)
    assert np.array_equal(model.support, C0 != 0)
    assert accurate(model.coef, C0, 0.01)
    np.testing.assert_allclose(model.coef, C0, atol=1e-8)


def test_noisy_data_support_recovered_within_10_percent(baseline):
    rng = np.random.default_rng(5)
    noise = angular_noise(rng, 4000)
    assert 0.3 < float(np.std(noise)) < 0.7          # the ~0.5 rad/s^2 of the brief
    assert np.array_equal(baseline.support, C0 != 0), baseline.active_terms()
    assert accurate(baseline.coef, C0, 0.10)
    # Noise levels are estimated honestly (residual RMS ~ sensor noise).
    np.testing.assert_allclose(baseline.noise_rms[:3], 0.05, rtol=0.15)
    np.testing.assert_allclose(baseline.noise_rms[3:], np.std(noise), rtol=0.15)


def test_grid_search_picks_lambdas_from_the_grid(baseline):
    assert all(lam in DEFAULT_LAMBDAS for lam in baseline.lambdas)
    theta, y = dataset(600, 2, C0)
    grid = (0.03, 0.07)
    model = fit_baseline(theta, y, lambdas_grid=grid, n_folds=3, feature_names=LIB.names)
    assert len(model.lambdas) == N_OUT and set(model.lambdas) <= set(grid)


@pytest.mark.parametrize(("threshold", "alpha", "normalize"),
                         [(0.01, 1e-3, False), (0.05, 0.05, False), (0.002, 0.0, False),
                          (0.2, 0.05, True)])
def test_stlsq_gram_equals_pysindy(threshold, alpha, normalize):
    theta, y = dataset(1500, 4, C0)
    ours = stlsq_gram(theta.T @ theta, theta.T @ y, threshold, alpha, 20, normalize)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ref = STLSQ(threshold=threshold, alpha=alpha, max_iter=20,
                    normalize_columns=normalize).fit(theta, y).coef_.T
    assert np.array_equal(ours != 0, ref != 0)
    assert 0 < np.count_nonzero(ours) < ours.size          # thresholding did something
    np.testing.assert_allclose(ours, ref, rtol=0, atol=1e-8)
    # One output at a time gives the same answer (the iteration is per output).
    np.testing.assert_allclose(stlsq_gram(theta.T @ theta, theta.T @ y[:, 3], threshold,
                                          alpha, 20, normalize), ours[:, 3], atol=1e-12)


CHANGES = {
    # kind: (output, term, new coefficient): vane damage, drag term gone, lost-wing roll
    "modification": (3, "V_af^2*u11", -0.35),
    "deletion": (0, "|V_B|*vb_x", 0.0),
    "addition": (3, "vb_x^2", 0.1),
}


def changed(kind: str) -> tuple[np.ndarray, int]:
    out, term, value = CHANGES[kind]
    c = C0.copy()
    c[LIB.names.index(term), out] = value
    return c, out


def post_change_stream(kind: str, baseline, n: int = 5000, seed: int = 7):
    """Post-change data, starting where the change is visible (|effect| > 4 sigma).

    A change to a term that is momentarily near zero is invisible to any detector until
    the term is excited again, so the change is switched on at such an instant.
    """
    c_new, out = changed(kind)
    theta, y = dataset(n, seed, c_new)
    effect = (theta @ (c_new - C0))[:, out]
    start = int(np.argmax(np.abs(effect) > 4 * baseline.noise_rms[out]))
    return theta[start:], y[start:], c_new


def lambda_max_at_hover(model) -> float:
    tr = trim_hover(P)
    dyn = augmented_dynamics(LIB)
    return largest_real_eigenvalue_1_s(np.asarray(dyn.jac(
        tr.x, tr.u, P.to_vector(), flatten_coefficients(model.coef))))


@pytest.mark.parametrize("kind", list(CHANGES))
def test_abrupt_change_detected_within_5_samples(kind, baseline):
    lam = lambda_max_at_hover(baseline)
    assert 0 < lam < 5
    det = DivergenceDetector(baseline.noise_rms)
    theta, y = dataset(2000, 1, C0)                 # valid model: no alarm
    for k in range(2000):
        st = det.update(k * DT_US, y[k] - theta[k] @ baseline.coef, lam)
        assert not st.diverged, f"false alarm at sample {k}"
    theta, y, _ = post_change_stream(kind, baseline)
    t_change = 2000 * DT_US
    for k in range(50):
        st = det.update(t_change + k * DT_US, y[k] - theta[k] @ baseline.coef, lam)
        if st.event == "on":
            break
    latency = (st.detection_t_us - t_change) // DT_US + 1  # samples incl. the first
    assert st.diverged and latency <= 5
    assert t_change <= st.onset_t_us <= st.detection_t_us
    assert st.growth_rate_1_s > st.lambda_max_1_s       # faster than the model explains


def test_divergence_bound_scales_with_model_instability():
    cfg = DivergenceConfig(window=4, k_on=2, m_off=3)
    sigma = np.ones(N_OUT)
    resid = np.full(N_OUT, 4.0)                     # 4 sigma: log 4 > log 3
    for lam, expect in ((0.0, True), (50.0, False)):  # 50/s x 40 ms explains a factor e^2
        det = DivergenceDetector(sigma, cfg)
        states = [det.update(k * DT_US, resid, lam).diverged for k in range(10)]
        assert any(states) is expect
    det = DivergenceDetector(sigma, cfg)
    seq = [resid] * 8 + [np.zeros(N_OUT)] * 10
    events = [det.update(k * DT_US, r, 0.0).event for k, r in enumerate(seq)]
    on, off = events.index("on"), events.index("off")
    assert on == cfg.window + cfg.k_on - 1          # hysteresis: k_on samples over
    # Off only after m_off consecutive samples under the bound (window must clear first).
    assert off > 8 + cfg.m_off - 1
    assert det.update(99 * DT_US, np.full(N_OUT, np.nan), 0.0).event is None
    assert det.n_ignored == 1


def _minimal(ok, schedule) -> int | None:
    """Smallest n of a descending schedule from which every larger n succeeds."""
    best = None
    for n in schedule:
        if not ok(n):
            break
        best = n
    return best


def _schedule(lo: int, hi: int, ratio: float = 1.1) -> list[int]:
    out, n = [], float(hi)
    while n >= lo:
        out.append(int(n))
        n /= ratio
    return out


@pytest.mark.parametrize("kind", list(CHANGES))
def test_recovery_needs_a_tenth_of_the_samples_of_a_full_refit(kind, baseline):
    """Accuracy = exact support and every coefficient within 10 % (the noisy baseline's).

    Post-change seeds 7-16 (this test uses 7) gave full-refit/recover sample ratios:
    modification 12-71x, deletion 116-330x, addition 9-20x (9 of 10 seeds >= 10x); on 1, 1
    and 2 of those seeds the full refit did not reach the accuracy within 4000 samples at
    all. Addition is the hard case: over one or two seconds of flight many inactive
    columns look alike, so it needs ~110-240 samples where modification needs ~30-180.
    """
    theta, y, c_new = post_change_stream(kind, baseline)
    n_rec = _minimal(lambda n: accurate(recover(baseline, theta[:n], y[:n])[0].coef, c_new,
                                        0.10), _schedule(10, 1000))
    n_full = _minimal(lambda n: accurate(fit_baseline(theta[:n], y[:n],
                                                      feature_names=LIB.names).coef,
                                         c_new, 0.10), _schedule(100, 4000))
    assert n_rec is not None
    assert n_full is None or n_full >= 10 * n_rec, (n_rec, n_full)
    model, report = recover(baseline, theta[:n_rec], y[:n_rec])
    assert accurate(model.coef, c_new, 0.10)
    out, term, _ = CHANGES[kind]
    assert report.outputs == (baseline.output_names[out],)   # only the changed output
    assert kind in report.steps
    if kind == "deletion":
        assert report.deleted == {baseline.output_names[out]: (term,)}
    if kind == "addition":
        assert report.added == {baseline.output_names[out]: (term,)}
        assert report.deleted == {}


def test_modify_refits_only_active_terms(baseline):
    theta, y, c_new = post_change_stream("modification", baseline)
    m = modify(baseline, theta[:200], y[:200])
    assert np.array_equal(m.support, baseline.support)
    j = LIB.names.index("V_af^2*u11")
    assert m.coef[j, 3] == pytest.approx(-0.35, rel=0.05)
    gd = GramData.from_data(theta[:50], y[:50]) + GramData.from_data(theta[50:200], y[50:200])
    full = GramData.from_data(theta[:200], y[:200])
    np.testing.assert_allclose(gd.G, full.G, rtol=1e-12)
    sse = gd.sse(m.coef)
    np.testing.assert_allclose(sse, np.sum((y[:200] - theta[:200] @ m.coef) ** 2, axis=0),
                               rtol=1e-8)


def test_bench_reports_finite_positive_figures(capsys):
    res = bench_learner.run(json_out=True, n_samples=600, repeats=1)
    printed = capsys.readouterr().out
    assert '"modify_ms"' in printed
    for key in ("modify_ms", "update_ms", "grid_search_s", "ours_fit_ms", "pysindy_fit_ms",
                "baseline_tiers_s", "update_composed_ms"):
        assert np.isfinite(res[key]) and res[key] > 0


def test_the_learners_instability_check_gives_the_jacobians_eigenvalue_bit_for_bit(baseline):
    """``default_instability`` evaluates the augmented Jacobian on numpy buffers (its nonzeros
    scattered into the dense matrix): the same number as through CasADi's DM, to the bit,
    for two models (its coefficient cache) and states around hover."""
    from dfav_fc.learner import default_instability

    fn = default_instability(LIB, P)
    dyn = augmented_dynamics(LIB)
    tr = trim_hover(P)
    rng = np.random.default_rng(7)
    doubled = dataclasses.replace(baseline, coef=2.0 * baseline.coef)
    for model in (baseline, doubled, baseline):
        for _ in range(5):
            x = tr.x + rng.normal(0.0, [0.1] * 3 + [0.5] * 3 + [0.1] * 3 + [0.3] * 3)
            u = tr.u + rng.normal(0.0, [1.0, 0.02, 0.02, 0.02])
            want = largest_real_eigenvalue_1_s(np.asarray(dyn.jac(
                x, u, P.to_vector(), flatten_coefficients(model.coef))))
            assert fn(x, u, model) == want
