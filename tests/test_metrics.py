"""Metrics against analytic answers, scipy, and explicit least squares."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.signal
from numpy.lib.stride_tricks import sliding_window_view

from qcar_jax import fxlms, lms, metrics, plant

from _scipy_refs import impulse, thesis_plants


def test_rms_error_pct_known_ratio():
    t = np.arange(20000) / 1000.0
    s = np.sin(2 * np.pi * 5 * t)
    e = np.r_[np.ones(10000), 0.1 * np.sin(2 * np.pi * 7 * t[10000:])]  # large early, 10 % late
    np.testing.assert_allclose(metrics.rms_error_pct(e, s), 10.0, rtol=1e-9)
    both = metrics.rms_error_pct(np.stack([e, 2 * e], 1), np.stack([s, s], 1))
    np.testing.assert_allclose(both, [10.0, 20.0], rtol=1e-9)
    assert float(metrics.rms_error_pct(e, s, window=None)) > 50


def test_db_reduction_matches_scipy_envelopes():
    rng = np.random.default_rng(0)
    s = rng.standard_normal(30000)
    e = 0.03 * rng.standard_normal(30000)
    sos = scipy.signal.butter(2, 0.3, fs=1000.0, output="sos")
    want = 10 * np.log10(
        np.mean(scipy.signal.sosfilt(sos, s**2)[-10000:])
        / np.mean(scipy.signal.sosfilt(sos, e**2)[-10000:])
    )
    got = float(metrics.db_reduction(e, s, 1000.0))
    np.testing.assert_allclose(got, want, rtol=1e-9)
    assert abs(got - (-20 * np.log10(0.03))) < 0.5  # ≈ 30.5 dB for a 3 % error


# the windowed-power metrics as one compiled program per shape (eager, every small op compiles: CI time)
_convergence_time_s = jax.jit(metrics.convergence_time_s, static_argnums=1, static_argnames="window_s")
_time_to_reduction_s = jax.jit(metrics.time_to_reduction_s, static_argnums=(2, 3))


def test_convergence_time_analytic():
    fs, tau, amp = 1000.0, 4.0, 30.0
    t = np.arange(60000) / fs
    noise = np.random.default_rng(1).standard_normal(t.size)
    e = noise * (1 + amp * np.exp(-t / tau))
    # error power σ²(1 + A e^{−t/τ})² is within 3 dB of σ² once (1 + A e^{−t/τ})² ≤ 10^0.3
    want = tau * np.log(amp / (10**0.15 - 1))
    got = float(_convergence_time_s(e, fs, window_s=2.0))
    assert abs(got - want) < 0.5, (got, want)
    two = np.asarray(_convergence_time_s(np.stack([e, noise], 1), fs, window_s=2.0))
    assert abs(two[0] - want) < 0.5 and two[1] < 0.5
    # default 5 s window on a slower decay (the smoothing bias is negligible for τ ≫ 5 s)
    slow = noise * (1 + amp * np.exp(-t / 8.0))
    assert (
        abs(float(_convergence_time_s(slow, fs)) - 8.0 * np.log(amp / (10**0.15 - 1))) < 1.0
    )


def test_time_to_reduction_analytic():
    fs, tau, amp = 1000.0, 4.0, 300.0
    t = np.arange(40000) / fs
    rng = np.random.default_rng(9)
    s = rng.standard_normal(t.size)
    e = 0.01 * rng.standard_normal(t.size) * (1 + amp * np.exp(-t / tau))
    # reduction ≥ 20 dB once 0.01·(1 + A e^{−t/τ}) ≤ 0.1
    got = np.asarray(
        _time_to_reduction_s(np.stack([e, e], 1), np.stack([s, s], 1), fs, 20.0)
    )
    np.testing.assert_allclose(got, tau * np.log(amp / 9.0), atol=0.5)
    assert np.isnan(float(_time_to_reduction_s(e, s, fs, 60.0)))


def test_diverged_flags():
    s = np.ones(100)
    assert not bool(metrics.diverged(0.1 * s, s))
    assert bool(metrics.diverged(np.r_[0.1 * s[:-1], np.nan], s))
    assert bool(metrics.diverged(np.r_[0.1 * s[:50], 3 * s[50:]], s))
    assert bool(metrics.diverged(np.full(100, np.inf), s))
    np.testing.assert_array_equal(
        metrics.diverged(np.stack([0.1 * s, 2 * s], 1), np.stack([s, s], 1)), [False, True]
    )
    # usable under jit
    assert bool(jax.jit(metrics.diverged)(jnp.full(100, jnp.nan), jnp.ones(100)))


def test_fir_frequency_response_matches_freqz():
    w = np.random.default_rng(2).standard_normal((2, 20))
    f = np.linspace(0, 500, 77)
    h = metrics.fir_frequency_response(w, f, 1000.0)
    for i in range(2):
        _, ref = scipy.signal.freqz(w[i], worN=f, fs=1000.0)
        np.testing.assert_allclose(h[:, i], ref, rtol=1e-12, atol=1e-12)


def test_inverse_quality_band_of_a_butterworth():
    """Controller = pure delay, plant = digital Butterworth low-pass: the ±1 dB band ends where
    |H|² = 1/(1 + (tan(πf/fs)/tan(πf_c/fs))^{2n}) falls to −1 dB."""
    fs, fc, order, delay = 1000.0, 40.0, 4, 7
    A, B, C, D = scipy.signal.tf2ss(*scipy.signal.butter(order, fc, fs=fs))
    ss = plant.StateSpace(A, B, np.vstack([C, C]), np.vstack([D, D]), 1 / fs)
    w = np.zeros(20)
    w[delay] = 1.0
    f = np.geomspace(0.5, 450, 4000)
    q = metrics.inverse_quality(w, ss, delay, fs, freqs_hz=f)
    f_edge = fs / np.pi * np.arctan(np.tan(np.pi * fc / fs) * (10**0.1 - 1) ** (1 / (2 * order)))
    assert q.band_hz[0] == pytest.approx(0.5)
    assert q.band_hz[1] == pytest.approx(f_edge, rel=3e-3)
    # the delay was divided out; the Butterworth's own phase remains
    _, hb = scipy.signal.freqz(*scipy.signal.butter(order, fc, fs=fs), worN=f, fs=fs)
    np.testing.assert_allclose(q.response, hb, rtol=1e-9, atol=1e-12)


def _lstsq_floor(x, d, L, start):
    X = sliding_window_view(np.r_[np.zeros(L - 1), x], L)[:, ::-1]
    w, *_ = np.linalg.lstsq(X[start:], d[start:], rcond=None)
    e = d - X @ w
    return w, 100 * np.sqrt(np.mean(e[start:] ** 2) / np.mean(d[start:] ** 2))


@pytest.fixture(scope="module")
def colored():
    rng = np.random.default_rng(3)
    n = 4000
    x = scipy.signal.lfilter(*scipy.signal.butter(4, 0.15), rng.standard_normal(n))
    h = np.exp(-np.arange(60) / 15.0) * np.sin(0.4 * np.arange(60))  # longer than the filter
    d = scipy.signal.lfilter(h, [1.0], x) + 0.02 * rng.standard_normal(n)
    return x, d


def test_wiener_bound_equals_explicit_least_squares(colored):
    x, d = colored
    L = 24
    for window in (None, 1500):
        res = metrics.wiener_bound(x, d, L, window=window)
        _, pct = _lstsq_floor(x, d, L, 0 if window is None else len(x) - window)
        np.testing.assert_allclose(res.rms_error_pct, pct, rtol=1e-7)
        np.testing.assert_allclose(res.db_reduction, -20 * np.log10(pct / 100), rtol=1e-6)
    # well-conditioned (mildly coloured) input: the weights themselves agree
    xm = scipy.signal.lfilter([1.0, 0.5], [1.0], np.random.default_rng(7).standard_normal(len(x)))
    res = metrics.wiener_bound(xm, d, L, window=2000)
    w, _ = _lstsq_floor(xm, d, L, len(x) - 2000)
    np.testing.assert_allclose(res.weights, w, rtol=1e-8, atol=1e-10)


def test_wiener_bound_recovers_exact_fir():
    x = np.random.default_rng(4).standard_normal(3000)
    h = np.array([0.3, -0.2, 0.1, 0.05])
    res = metrics.wiener_bound(x, scipy.signal.lfilter(h, [1.0], x), 6, window=1000)
    np.testing.assert_allclose(res.weights, np.r_[h, 0, 0], atol=1e-12)
    assert res.rms_error_pct < 1e-9


def test_wiener_bound_never_beaten_by_lms(colored):
    """No LMS tuning beats the floor: the frozen final weights (any fixed filter) on the window,
    and the running a-priori error where the floor is set by measurement noise."""
    x, d = colored
    L, window = 24, 1500
    floor = metrics.wiener_bound(x, d, L, window=window)
    mus = jnp.array([0.01, 0.05, 0.2, 0.5, 1.0]) / (L * np.mean(x**2))  # mu_n -> mu
    res = jax.vmap(lambda m: lms.identify(x, d, m, L))(mus)
    X = sliding_window_view(np.r_[np.zeros(L - 1), x], L)[:, ::-1]
    for w in np.asarray(res.weights):
        frozen = 100 * np.sqrt(np.mean((d - X @ w)[-window:] ** 2) / np.mean(d[-window:] ** 2))
        assert frozen >= floor.rms_error_pct * (1 - 1e-9)
    # noise-limited case: d is an exact 8-tap FIR of x plus white noise
    rng = np.random.default_rng(5)
    d2 = scipy.signal.lfilter(
        np.array([0.5, 0.3, -0.2, 0.1, 0.05, -0.02, 0.01, 0.005]), [1.0], x
    ) + 0.01 * rng.standard_normal(len(x))
    floor2 = metrics.wiener_bound(x, d2, L, window=window)
    run = jax.vmap(lambda m: lms.identify(x, d2, m, L))(mus)
    pct = np.asarray(
        metrics.rms_error_pct(run.error.T, np.repeat(d2[:, None], len(mus), 1), window=window)
    )
    assert np.all(pct >= floor2.rms_error_pct), (pct, floor2.rms_error_pct)


def test_wiener_control_floor_and_fxlms():
    fs = 1000.0
    dss, zss = thesis_plants(fs)
    rng = np.random.default_rng(6)
    n, N, delay = 3000, 30, 8
    u = 0.01 * scipy.signal.lfilter(*scipy.signal.butter(4, 50, fs=fs), rng.standard_normal(n))
    desired = np.asarray(plant.simulate(zss, u))
    models = impulse(dss, 60).T
    wc = metrics.wiener_control(desired, dss, N, delay, window=1000, path_weights=[2.0, 1.0])
    # the regressor is the true plant's response to the reference
    np.testing.assert_allclose(
        wc.regressor, plant.simulate(dss, desired[:, 1]), rtol=1e-7, atol=1e-12
    )
    d_del = np.r_[np.zeros((delay, 2)), desired[:-delay]]
    for i in range(2):
        _, pct = _lstsq_floor(wc.regressor[:, i], d_del[:, i], N, n - 1000)
        np.testing.assert_allclose(wc.per_path.rms_error_pct[i], pct, rtol=1e-7)
    assert np.all(wc.joint.rms_error_pct >= wc.per_path.rms_error_pct * (1 - 1e-9))
    f = fxlms.filtered_reference(desired[:, 1], models)
    mu_u = 0.1 / (N * float(np.mean(np.asarray(f[:, 1]) ** 2)))
    res = fxlms.control(
        desired, dss, models, N, delay, np.array([2 * mu_u, mu_u]), variant="modified"
    )
    got = np.asarray(metrics.rms_error_pct(res.error, res.error + res.response, window=1000))
    assert np.all(got >= wc.per_path.rms_error_pct), (got, wc.per_path.rms_error_pct)


@pytest.mark.parametrize(
    "call, match",
    [
        (lambda: metrics.rms_error_pct(np.ones(5), np.ones(6)), "same shape"),
        (lambda: metrics.rms_error_pct(np.ones(5), np.ones(5), window=0), "window"),
        (lambda: metrics.convergence_time_s(np.ones(100), 1000.0), "too short"),
        (lambda: metrics.fir_frequency_response(np.ones((2, 2, 2)), [1.0]), "weights"),
        (lambda: metrics.inverse_quality(np.ones(3), np.ones((2, 4)), 1, path="wheel"), "path"),
        (lambda: metrics.wiener_bound(np.ones(10), np.ones(9), 3), "same n"),
        (lambda: metrics.wiener_bound(np.ones(10), np.ones(10), 0), "n_taps"),
    ],
)
def test_bad_input_names_argument(call, match):
    with pytest.raises(ValueError, match=match):
        call()


def test_normal_equation_path_matches_explicit(monkeypatch):
    """Long windows use the exact lagged Gram matrix instead of an explicit regression matrix."""
    rng = np.random.default_rng(8)
    x = scipy.signal.lfilter([1.0, 0.6], [1.0], rng.standard_normal(3000))
    d = scipy.signal.lfilter([0.2, -0.1, 0.3], [1.0], x) + 0.05 * rng.standard_normal(3000)
    X = sliding_window_view(np.r_[np.zeros(9), x], 10)[:, ::-1]
    np.testing.assert_allclose(
        metrics._lagged_gram(x, 10, 1000, 3000), X[1000:].T @ X[1000:], rtol=1e-11, atol=1e-9
    )
    explicit = metrics.wiener_bound(x, d, 10, window=2000)
    monkeypatch.setattr(metrics, "_EXPLICIT_MAX", 0)
    gram = metrics.wiener_bound(x, d, 10, window=2000)
    np.testing.assert_allclose(gram.weights, explicit.weights, rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(gram.rms_error_pct, explicit.rms_error_pct, rtol=1e-10)
