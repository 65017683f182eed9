"""Exactness of the block kernels (qcar_jax.kernels) against sample-by-sample definitions.

The independent reference is a plain per-sample numpy loop of eq 21 (LMS / NLMS / leakage)
and eq 23 (two-path FxLMS with the plant's D·u feed-through), written here; the kernels are
also compared with :mod:`qcar_jax.lms` / :mod:`qcar_jax.fxlms`. float64 (conftest enables x64),
tolerance 1e-9 relative on weights and errors.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from qcar_jax import plant as qplant
from qcar_jax.kernels import fxlms_sweep, lms_sweep

TOL = 1e-9


# ----------------------------------------------------------------------------- numpy loops


def np_lms(x, d, mu, L, *, leakage=0.0, normalized=False, eps=1e-6, n_active=None):
    """Eq 21, one sample at a time: X_k newest first, e_k = d_k − W_kᵀX_k, then the update."""
    n_act = L if n_active is None else int(n_active)
    W = np.zeros(L)
    X = np.zeros(L)
    e = np.zeros(len(x))
    for k in range(len(x)):
        X = np.roll(X, 1)
        X[0] = x[k]
        Xa = X.copy()
        Xa[n_act:] = 0.0
        e[k] = d[k] - W @ Xa
        mu_k = mu / (eps + Xa @ Xa) if normalized else mu
        W = (1.0 - mu_k * leakage) * W + mu_k * e[k] * Xa
    return W, e


def np_fxlms(r, desired, A, B, C, D, models, L, delay, mu, *, leakage=0.0, n_active=None):
    """Eq 23, one sample at a time (filtered references by np.convolve, plant by its state)."""
    n = len(r)
    n_act = L if n_active is None else int(n_active)
    f = np.stack([np.convolve(r, models[i])[:n] for i in range(2)])
    W = np.zeros(L)
    R = np.zeros(L)
    F = np.zeros((2, L))
    x = np.zeros(A.shape[0])
    E = np.zeros((n, 2))
    for k in range(n):
        R = np.roll(R, 1)
        R[0] = r[k]
        F = np.roll(F, 1, axis=1)
        F[:, 0] = f[:, k]
        R[n_act:] = 0.0
        F[:, n_act:] = 0.0
        u = W @ R
        y = C @ x + D[:, 0] * u
        x = A @ x + B[:, 0] * u
        dd = desired[k - delay] if k >= delay else np.zeros(2)
        E[k] = dd - y
        W = (1.0 - leakage * np.sum(mu)) * W + (mu * E[k]) @ F
    return W, E


def np_simulate(A, B, C, D, u):
    """y_k = C x_k + D u_k, x_{k+1} = A x_k + B u_k from x_0 = 0 (one input): (n, 2)."""
    x = np.zeros(A.shape[0])
    y = np.zeros((len(u), C.shape[0]))
    for k, uk in enumerate(u):
        y[k] = C @ x + D[:, 0] * uk
        x = A @ x + B[:, 0] * uk
    return y


def rel(a, b):
    a, b = np.asarray(a, float), np.asarray(b, float)
    return float(np.max(np.abs(a - b)) / max(np.max(np.abs(b)), 1e-300))


# ----------------------------------------------------------------------------- data


@pytest.fixture(scope="module")
def lms_data():
    rng = np.random.default_rng(0)
    n, L = 150, 12
    x = rng.standard_normal(n)
    d = np.convolve(x, rng.standard_normal(8))[:n] + 0.1 * rng.standard_normal(n)
    # raw steps around μ_n = 0.05 … 0.5 of 1/(L·P)
    mus = np.array([0.05, 0.15, 0.3, 0.5]) / (L * np.mean(x**2))
    return x, d, L, mus


@pytest.fixture(scope="module")
def fx_data():
    rng = np.random.default_rng(1)
    dss = qplant.discretize(qplant.continuous_ss(qplant.QuarterCarParams.thesis()), 1000.0)
    n, L = 160, 20
    road = np.convolve(rng.standard_normal(n + 50), np.ones(6) / 6)[50 : n + 50] * 0.05
    A, B, C, D = (np.asarray(m) for m in dss[:4])
    desired = np_simulate(A, B, C, D, road)  # (n, 2) G (the data: plant.simulate's recursion in numpy)
    models = np_simulate(A, B, C, D, np.eye(1, 10)[0]).T  # (2, 10): the impulse response
    r = desired[:, 1]
    f = np.stack([np.convolve(r, models[i])[:n] for i in range(2)])
    power = np.mean(f**2, axis=1)
    mu_n = np.array([[0.01, 0.2], [0.02, 0.3], [0.005, 0.1], [0.03, 0.5]])
    mus = mu_n / (L * power[None, :])
    return {
        "dss": dss,
        "desired": desired,
        "models": models,
        "r": r,
        "L": L,
        "mus": mus,
        "ABCD": (A, B, C, D),
    }


# ----------------------------------------------------------------------------- LMS


@pytest.mark.parametrize("block,sub", [(16, 4), (7, 3), (200, 8)])
def test_lms_equals_sample_loop_any_block(lms_data, block, sub):
    """Several block sizes, each with a partial last block (n = 150); T > n is one short block."""
    x, d, L, mus = lms_data
    W, E = lms_sweep(x, d, mus, L, block=block, sub=sub)
    for c, mu in enumerate(mus):
        Wr, Er = np_lms(x, d, mu, L)
        assert rel(W[c], Wr) < TOL and rel(E[c], Er) < TOL


@pytest.mark.parametrize(
    "kw",
    [
        {"normalized": True},
        {"leakage": np.array([0.0, 0.5, 1.0, 2.0])},
        {"normalized": True, "leakage": 0.2},
    ],
    ids=["nlms", "leak-per-config", "nlms-leak"],
)
def test_lms_nlms_and_leakage(lms_data, kw):
    x, d, L, mus = lms_data
    mu = np.array([0.1, 0.3, 0.6, 1.0]) if kw.get("normalized") else mus
    W, E = lms_sweep(x, d, mu, L, block=16, sub=4, **kw)
    leak = np.broadcast_to(kw.get("leakage", 0.0), (4,))
    for c in range(4):
        Wr, Er = np_lms(x, d, mu[c], L, leakage=leak[c], normalized=kw.get("normalized", False))
        assert rel(W[c], Wr) < TOL and rel(E[c], Er) < TOL


def test_lms_equals_reference_module(lms_data):
    lms = pytest.importorskip("qcar_jax.lms")
    x, d, L, mus = lms_data
    W, E = lms_sweep(x, d, mus, L, block=16, sub=4, leakage=0.3)
    for c, mu in enumerate(mus):
        res = lms.identify(x, d, mu, L, leakage=0.3)
        assert rel(W[c], res.weights) < TOL and rel(E[c], res.error) < TOL


@pytest.mark.parametrize("traced", [False, True], ids=["grouped", "traced-mask"])
def test_lms_masked_lengths_equal_exact_length_runs(lms_data, traced):
    """n_active masks taps beyond the active length: equal to an exact-length filter."""
    x, d, L, _ = lms_data
    n_act = np.array([12, 5, 9, 5])
    mu = np.array([0.2, 0.5, 0.8, 0.3])

    def run(x, d, mu, n_act):
        return lms_sweep(x, d, mu, L, n_active=n_act, normalized=True, block=16, sub=4)

    W, E = (jax.jit(run) if traced else run)(x, d, mu, n_act)
    for c in range(4):
        Wr, Er = np_lms(x, d, mu[c], int(n_act[c]), normalized=True)  # exact length
        assert rel(W[c, : n_act[c]], Wr) < TOL and rel(E[c], Er) < TOL
        assert np.all(np.asarray(W[c, n_act[c] :]) == 0.0)


# ----------------------------------------------------------------------------- FxLMS


@pytest.mark.parametrize("block,sub", [(16, 4), (13, 5)])
def test_fxlms_equals_sample_loop(fx_data, block, sub):
    """Per-configuration delays, steps and leakage; partial last block (n = 160)."""
    p = fx_data
    A, B, C, D = p["ABCD"]
    delays = np.array([0, 3, 7, 12])
    leak = np.array([0.0, 1e-3, 1e-2, 0.1])
    W, E = fxlms_sweep(
        p["r"],
        p["desired"],
        p["dss"],
        p["models"],
        p["L"],
        delays,
        p["mus"],
        leakage=leak,
        block=block,
        sub=sub,
    )
    for c in range(4):
        Wr, Er = np_fxlms(
            p["r"],
            p["desired"],
            A,
            B,
            C,
            D,
            p["models"],
            p["L"],
            delays[c],
            p["mus"][c],
            leakage=leak[c],
        )
        assert rel(W[c], Wr) < TOL and rel(E[c], Er) < TOL


def test_fxlms_shared_delay_equals_reference_module(fx_data):
    """The shared-delay fast path, against qcar_jax.fxlms.control and the numpy loop."""
    p = fx_data
    A, B, C, D = p["ABCD"]
    W, E = fxlms_sweep(
        p["r"], p["desired"], p["dss"], p["models"], p["L"], 5, p["mus"], block=32, sub=8
    )
    fxlms = pytest.importorskip("qcar_jax.fxlms")
    for c in range(4):
        Wr, Er = np_fxlms(p["r"], p["desired"], A, B, C, D, p["models"], p["L"], 5, p["mus"][c])
        assert rel(W[c], Wr) < TOL and rel(E[c], Er) < TOL
        res = fxlms.control(p["desired"], p["dss"], p["models"], p["L"], 5, p["mus"][c])
        assert rel(W[c], res.weights) < TOL and rel(E[c], res.error) < TOL


@pytest.mark.parametrize("traced", [False, True], ids=["grouped", "traced-mask"])
def test_fxlms_masked_lengths_equal_exact_length_runs(fx_data, traced):
    p = fx_data
    A, B, C, D = p["ABCD"]
    n_act = np.array([20, 8, 13, 8])

    def run(r, desired, mus, n_act):
        return fxlms_sweep(
            r, desired, p["dss"], p["models"], p["L"], 4, mus, n_active=n_act, block=16, sub=4
        )

    W, E = (jax.jit(run) if traced else run)(p["r"], p["desired"], p["mus"], n_act)
    for c in range(4):
        Wr, Er = np_fxlms(
            p["r"], p["desired"], A, B, C, D, p["models"], int(n_act[c]), 4, p["mus"][c]
        )
        assert rel(W[c, : n_act[c]], Wr) < TOL and rel(E[c], Er) < TOL
        assert np.all(np.asarray(W[c, n_act[c] :]) == 0.0)


# ----------------------------------------------------------------------------- divergence


def test_lms_divergence_inside_a_block_is_flagged_and_contained(lms_data):
    x, d, L, mus = lms_data
    mu = mus.copy()
    mu[2] = 2e4 * mus[2]  # blows up to inf / NaN within the run
    W, E, info = lms_sweep(x, d, mu, L, block=16, sub=4, return_info=True)
    with np.errstate(over="ignore", invalid="ignore"):
        _, Er_bad = np_lms(x, d, mu[2], L)
    first_bad = int(np.argmax(~np.isfinite(Er_bad)))
    assert not np.all(np.isfinite(Er_bad))  # the loop diverges too
    assert np.asarray(info.diverged).tolist() == [False, False, True, False]
    at = int(info.diverged_at[2])
    assert at // 16 == first_bad // 16  # flagged in the block where it happens
    assert at <= first_bad
    assert np.all(np.isfinite(np.asarray(E[2, :at]))) and np.all(np.isnan(np.asarray(E[2, at:])))
    assert np.all(np.isfinite(np.asarray(W[2])))  # frozen at the last finite block start
    for c in (0, 1, 3):  # the others are untouched
        Wr, Er = np_lms(x, d, mu[c], L)
        assert rel(W[c], Wr) < TOL and rel(E[c], Er) < TOL
        assert int(info.diverged_at[c]) == -1


def test_fxlms_divergence_is_flagged_and_contained(fx_data):
    p = fx_data
    A, B, C, D = p["ABCD"]
    mus = p["mus"].copy()
    mus[1] *= 1e5
    W, E, info = fxlms_sweep(
        p["r"],
        p["desired"],
        p["dss"],
        p["models"],
        p["L"],
        3,
        mus,
        block=16,
        sub=4,
        return_info=True,
    )
    assert np.asarray(info.diverged).tolist() == [False, True, False, False]
    at = int(info.diverged_at[1])
    assert 0 <= at < len(p["r"])
    assert np.all(np.isnan(np.asarray(E[1, at:])))
    for c in (0, 2, 3):
        Wr, Er = np_fxlms(p["r"], p["desired"], A, B, C, D, p["models"], p["L"], 3, mus[c])
        assert rel(W[c], Wr) < TOL and rel(E[c], Er) < TOL


# ----------------------------------------------------------------------------- accumulate


@dataclasses.dataclass(frozen=True)
class SumSq:
    """Per-config Σe², samples seen, and Σk0 (checks block starts), for any block length."""

    def __call__(self, acc, k0, err, aux):
        e = err if err.ndim == 3 else err[..., None]
        s, count, k0sum, out_sq = acc
        y = aux["output"]
        y = y if y.ndim == 3 else y[..., None]
        return (
            s + jnp.sum(jnp.square(e), axis=1),
            count + e.shape[1],
            k0sum + k0,
            out_sq + jnp.sum(jnp.square(y), axis=1),
        )


def test_accumulate_sees_every_block_including_the_partial_one(fx_data, lms_data):
    p = fx_data
    n = len(p["r"])
    acc0 = (
        jnp.zeros((4, 2)),
        jnp.zeros((), jnp.int32),
        jnp.zeros((), jnp.int32),
        jnp.zeros((4, 2)),
    )
    _, traces = fxlms_sweep(
        p["r"], p["desired"], p["dss"], p["models"], p["L"], 5, p["mus"], block=32, sub=8
    )
    _W, (s, count, k0sum, out_sq) = fxlms_sweep(
        p["r"],
        p["desired"],
        p["dss"],
        p["models"],
        p["L"],
        5,
        p["mus"],
        block=32,
        sub=8,
        accumulate=SumSq(),
        acc0=acc0,
    )
    assert int(count) == n  # 5 blocks of 32
    assert int(k0sum) == sum(range(0, n, 32))
    np.testing.assert_allclose(s, np.sum(np.asarray(traces) ** 2, axis=1), rtol=1e-12)
    d_del = np.concatenate([np.zeros((5, 2)), p["desired"][:-5]])
    np.testing.assert_allclose(
        out_sq, np.sum((d_del[None] - np.asarray(traces)) ** 2, axis=1), rtol=1e-10
    )
    x, d, L, mus = lms_data
    acc0 = (
        jnp.zeros((4, 1)),
        jnp.zeros((), jnp.int32),
        jnp.zeros((), jnp.int32),
        jnp.zeros((4, 1)),
    )
    _, (s, count, k0sum, _) = lms_sweep(
        x, d, mus, L, block=16, sub=4, accumulate=SumSq(), acc0=acc0
    )
    _, E = lms_sweep(x, d, mus, L, block=16, sub=4)
    assert int(count) == len(x) and int(k0sum) == sum(range(0, len(x), 16))  # 9 full blocks + 6
    np.testing.assert_allclose(s[:, 0], np.sum(np.asarray(E) ** 2, axis=1), rtol=1e-12)


# ----------------------------------------------------------------------------- grad


def test_grad_through_the_kernels_matches_finite_differences(lms_data, fx_data):
    x, d, L, mus = lms_data

    @jax.jit
    def loss_lms(mu):
        _, E = lms_sweep(x, d, mu, L, block=16, sub=4)
        return jnp.sum(E[:, -50:] ** 2)

    g = np.asarray(jax.jit(jax.grad(loss_lms))(mus))  # one compile (the FD points reuse loss_lms's)
    for c in (0, 3):
        h = 1e-6 * mus[c] * (np.arange(4) == c)
        fd = (float(loss_lms(mus + h)) - float(loss_lms(mus - h))) / (2 * h[c])
        np.testing.assert_allclose(g[c], fd, rtol=1e-5)

    p = fx_data

    @jax.jit
    def loss_fx(mu):
        _, E = fxlms_sweep(
            p["r"], p["desired"], p["dss"], p["models"], p["L"], 5, mu, block=16, sub=4
        )
        return jnp.sum(E[:, -40:] ** 2)

    mu = p["mus"]
    g = np.asarray(jax.jit(jax.grad(loss_fx))(mu))
    assert g.shape == (4, 2) and np.all(np.isfinite(g))
    dmu = np.zeros((4, 2))
    dmu[2, 1] = 1e-6 * p["mus"][2, 1]
    fd = (float(loss_fx(mu + dmu)) - float(loss_fx(mu - dmu))) / (2 * dmu[2, 1])
    np.testing.assert_allclose(g[2, 1], fd, rtol=1e-5)


# ----------------------------------------------------------------------------- float32


def test_float32_metrics_agree_with_float64_loop():
    """float32 inputs run in float32; the final-window RMS error matches float64 to 1e-3."""
    rng = np.random.default_rng(3)
    n, L = 3000, 32
    x = np.convolve(rng.standard_normal(n), np.ones(3) / 3)[:n]
    d = np.convolve(x, rng.standard_normal(20) * np.exp(-np.arange(20) / 5))[:n]
    mus = np.array([0.05, 0.2]) / (L * np.mean(x**2))
    W, E = lms_sweep(x.astype(np.float32), d.astype(np.float32), mus.astype(np.float32), L)
    assert E.dtype == jnp.float32 and W.dtype == jnp.float32
    for c in range(2):
        _, Er = np_lms(x, d, mus[c], L)
        got = np.sqrt(np.mean(np.asarray(E[c], float)[-1000:] ** 2) / np.mean(d[-1000:] ** 2))
        want = np.sqrt(np.mean(Er[-1000:] ** 2) / np.mean(d[-1000:] ** 2))
        assert abs(got - want) / want < 1e-3


# ----------------------------------------------------------------------------- bad input


@pytest.mark.parametrize(
    "kwargs,match",
    [
        ({"n_taps": 0}, "n_taps"),
        ({"mu": np.array([0.1, -1.0])}, "mu"),
        ({"mu": np.ones((2, 2))}, "mu"),
        ({"d": np.zeros(10)}, "same length"),
        ({"leakage": -1.0}, "leakage"),
        ({"n_active": np.array([3, 40])}, "n_active"),
        ({"block": 0}, "block"),
        ({"accumulate": SumSq()}, "acc0"),
    ],
)
def test_lms_bad_input_names_the_argument(kwargs, match):
    args = {"x": np.zeros(20), "d": np.zeros(20), "mu": np.array([0.1, 0.2]), "n_taps": 8}
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        lms_sweep(args.pop("x"), args.pop("d"), args.pop("mu"), args.pop("n_taps"), **args)


def test_fxlms_bad_input_names_the_argument(fx_data):
    p = fx_data
    good = {
        "reference": p["r"],
        "desired": p["desired"],
        "plant": p["dss"],
        "models": p["models"],
        "n_taps": 8,
        "delay": 3,
        "mu": p["mus"],
    }
    cases = [
        ({"desired": p["desired"][:, :1]}, "desired"),
        ({"models": p["models"][:1]}, "models"),
        ({"delay": np.array([1, 2])}, "delay"),
        ({"delay": -1}, "delay"),
        ({"mu": p["mus"][:, :1]}, "mu"),
        ({"plant": qplant.continuous_ss(qplant.QuarterCarParams.thesis())}, "discrete"),
    ]
    for change, match in cases:
        args = {**good, **change}
        with pytest.raises(ValueError, match=match):
            fxlms_sweep(**args)


@pytest.mark.parametrize("n, K", [(1, 1), (5, 3), (37, 16), (100, 150), (1000, 17), (2401, 256), (2000, 257), (3000, 700)])
def test_filtered_references_equal_numpy_convolution(n, K):
    """The GEMM form of f_i = P̂_i ∗ r (banded Toeplitz blocks) against np.convolve, float64:
    models longer than the signal, one tap, and block-boundary lengths included."""
    from qcar_jax.kernels.fxlms_block import filtered_references

    rng = np.random.default_rng(n + K)
    r = rng.standard_normal(n)
    h = rng.standard_normal((2, K))
    want = np.stack([np.convolve(r, h[i])[:n] for i in range(2)])
    got = np.asarray(jax.jit(filtered_references)(r, h))  # as the kernels run it: inside a jit (one compile a shape)
    assert got.shape == (2, n)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-13 * np.max(np.abs(want)))
