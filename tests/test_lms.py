"""LMS / NLMS identification against a plain per-sample numpy loop of eq 21 and known plants."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.signal

from qcar_jax import lms


def numpy_lms(x, d, mu, n_taps, normalized=False, eps=1e-6, leakage=0.0, w0=None):
    """Eq 21, one sample at a time: X_k newest first, e_k = d_k − W_kᵀX_k,
    W_{k+1} = (1 − μ_k·leakage) W_k + μ_k e_k X_k, μ_k = μ or μ/(eps + X_kᵀX_k)."""
    w = np.zeros(n_taps) if w0 is None else np.array(w0, float)
    X = np.zeros(n_taps)
    err = np.zeros(len(x))
    out = np.zeros(len(x))
    for k in range(len(x)):
        X[1:] = X[:-1].copy()
        X[0] = x[k]
        out[k] = w @ X
        err[k] = d[k] - out[k]
        m = mu / (eps + X @ X) if normalized else mu
        w = (1.0 - m * leakage) * w + m * err[k] * X
    return w, err, out


@pytest.fixture(scope="module")
def data():
    rng = np.random.default_rng(0)
    n = 1500
    b, a = scipy.signal.butter(4, 0.12)
    x = scipy.signal.lfilter(b, a, rng.standard_normal(n))
    h = np.exp(-np.arange(30) / 6.0) * np.cos(0.5 * np.arange(30))
    d = scipy.signal.lfilter(h, [1.0], x) + 0.01 * rng.standard_normal(n)
    return x, d


@pytest.mark.parametrize(
    "kw",
    [
        dict(normalized=False, leakage=0.0),
        dict(normalized=True, leakage=0.0, eps=1e-3),
        dict(normalized=False, leakage=0.5),
        dict(normalized=True, leakage=0.2, eps=1e-2),
    ],
    ids=["lms", "nlms", "lms-leak", "nlms-leak"],
)
def test_matches_numpy_eq21(data, kw):
    x, d = data
    n_taps = 16
    power = np.mean(x**2)
    mu = 0.3 if kw["normalized"] else 0.2 / (n_taps * power)
    w0 = np.linspace(-0.1, 0.1, n_taps)
    w_ref, e_ref, y_ref = numpy_lms(x, d, mu, n_taps, w0=w0, **kw)
    res = lms.identify(x, d, mu, n_taps, w0=w0, **kw)
    np.testing.assert_allclose(res.weights, w_ref, rtol=0, atol=1e-9)
    np.testing.assert_allclose(res.error, e_ref, rtol=0, atol=1e-9)
    np.testing.assert_allclose(res.output, y_ref, rtol=0, atol=1e-9)
    assert res.weights.dtype == jnp.float64
    np.testing.assert_allclose(res.input_power, power, rtol=1e-12)
    want_mu_n = mu if kw["normalized"] else mu * n_taps * power
    np.testing.assert_allclose(res.mu_normalized, want_mu_n, rtol=1e-12)


def test_known_fir_plant_recovered():
    rng = np.random.default_rng(1)
    x = rng.standard_normal(4000)
    h = np.array([0.5, -0.3, 0.2, 0.1, -0.05, 0.02, 0.0, 0.01])
    d = scipy.signal.lfilter(h, [1.0], x)
    n_taps = 12
    mu = 0.2 / (n_taps * np.mean(x**2))  # mu_n = 0.2
    res = lms.identify(x, d, mu, n_taps)
    np.testing.assert_allclose(res.weights, np.r_[h, np.zeros(n_taps - len(h))], atol=1e-9)
    assert abs(float(res.error[-1])) < 1e-9
    assert not bool(res.diverged)


def test_n_active_equals_exact_length(data):
    x, d = data
    mu = 0.02
    short = lms.identify(x, d, mu, 9)
    masked = lms.identify(x, d, mu, 20, n_active=9)
    np.testing.assert_allclose(masked.weights[:9], short.weights, atol=1e-12)
    np.testing.assert_array_equal(np.asarray(masked.weights[9:]), 0.0)
    np.testing.assert_allclose(masked.error, short.error, atol=1e-12)
    # traced n_active under vmap
    ws = jax.vmap(lambda na: lms.identify(x, d, mu, 20, n_active=na).weights)(jnp.array([9, 20]))
    np.testing.assert_allclose(ws[0, :9], short.weights, atol=1e-12)
    np.testing.assert_allclose(ws[1], lms.identify(x, d, mu, 20).weights, atol=1e-12)


def test_block_by_block_equals_one_shot(data):
    x, d = data
    params = lms.make_params(0.03, 10, leakage=0.1, dtype=jnp.float64)
    s0 = lms.init(10, jnp.float64)
    s_full, out_full = lms.run(s0, x, d, params)
    s1, out1 = lms.run(s0, x[:700], d[:700], params)
    s2, out2 = lms.run(s1, x[700:], d[700:], params)
    np.testing.assert_allclose(s2.weights, s_full.weights, atol=1e-13)
    np.testing.assert_allclose(np.r_[out1.error, out2.error], out_full.error, atol=1e-13)


def test_vmap_over_mu_equals_loop(data):
    x, d = data
    mus = jnp.array([0.005, 0.02, 0.05])
    batched = jax.jit(jax.vmap(lambda m: lms.identify(x, d, m, 16, leakage=0.01)))(mus)
    for i, m in enumerate(np.asarray(mus)):
        one = lms.identify(x, d, float(m), 16, leakage=0.01)
        np.testing.assert_allclose(batched.weights[i], one.weights, atol=1e-12)
        np.testing.assert_allclose(batched.error[i], one.error, atol=1e-12)


def test_identify_plant_matches_single_paths(data):
    x, d = data
    y = np.stack([d, scipy.signal.lfilter([0.3, 0.2], [1.0], x)], axis=1)
    mu = np.array([0.03, 0.01])
    res = lms.identify_plant(x, y, mu, 12)
    assert res.weights.shape == (2, 12) and res.error.shape == (len(x), 2)
    for i in range(2):
        one = lms.identify(x, y[:, i], mu[i], 12)
        np.testing.assert_allclose(res.weights[i], one.weights, atol=1e-12)
        np.testing.assert_allclose(res.error[:, i], one.error, atol=1e-12)
        np.testing.assert_allclose(res.output[:, i], one.output, atol=1e-12)
    np.testing.assert_allclose(res.mu_normalized, mu * 12 * np.mean(x**2), rtol=1e-12)


def test_huge_mu_diverges_flagged_not_raised(data):
    x, d = data
    res = lms.identify(x, d, 1e3, 16)
    assert bool(res.diverged)
    ok = lms.identify(x, d, 0.01, 16)
    assert not bool(ok.diverged)


def test_float32_inputs_give_float32():
    x = np.random.default_rng(2).standard_normal(300).astype(np.float32)
    res = lms.identify(x, 0.5 * x, 0.01, 4)
    assert res.weights.dtype == jnp.float32 and res.error.dtype == jnp.float32


def test_result_mu_normalized_is_the_conversion_of_the_raw_step():
    """``LMSResult.mu_normalized`` = μ · L · P_x (qcar_jax.spec.stepsize); NLMS: the step itself."""
    x = np.random.default_rng(4).standard_normal(500) * 0.05
    p_x = float(np.mean(x**2))
    res = lms.identify(x, 0.5 * x, 0.2 / (16 * p_x), 16)
    np.testing.assert_allclose(float(res.mu_normalized), 0.2, rtol=1e-5)
    assert float(lms.identify(x, 0.5 * x, 0.3, 16, normalized=True).mu_normalized) == pytest.approx(0.3)


@pytest.mark.parametrize(
    "call, match",
    [
        (lambda x: lms.identify(x, x, 0.1, 0), "n_taps"),
        (lambda x: lms.identify(x, x, 0.1, 2.5), "n_taps"),
        (lambda x: lms.identify(x, x, 0.0, 4), "mu"),
        (lambda x: lms.identify(x, x, -1.0, 4), "mu"),
        (lambda x: lms.identify(x, x[:-1], 0.1, 4), "same length"),
        (lambda x: lms.identify(x[:, None], x, 0.1, 4), "x must be 1-D"),
        (lambda x: lms.identify(x, x, 0.1, 4, leakage=-0.1), "leakage"),
        (lambda x: lms.identify(x, x, 0.1, 4, w0=np.zeros(3)), "w0"),
        (lambda x: lms.identify(x, x, 0.1, 4, n_active=5), "n_active"),
        (lambda x: lms.identify_plant(x, x, 0.1, 4), r"y must have shape \(n, 2\)"),
        (lambda x: lms.identify_plant(x, np.stack([x, x], 1), np.ones(3), 4), "mu"),
    ],
)
def test_bad_input_names_argument(call, match):
    x = np.ones(10)
    with pytest.raises(ValueError, match=match):
        call(x)
