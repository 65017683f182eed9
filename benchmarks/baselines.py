"""Baselines the kernels are measured against: per-sample loops in numpy and numba, padasip,
and the straightforward vmapped ``lax.scan`` of :mod:`qcar_jax.lms` / :mod:`qcar_jax.fxlms`.

Every loop computes exactly the sample-by-sample definitions (eq 21 LMS, eq 23 FxLMS with the
plant's D·u feed-through, errors against the delayed desired signal) so that the speed
comparison is like for like; ``check_baselines`` verifies that before anything is timed.
"""

from __future__ import annotations

import numpy as np

try:  # optional extra "bench"
    import numba
except ImportError:  # pragma: no cover - reported in results.json
    numba = None

try:
    import padasip
except ImportError:  # pragma: no cover
    padasip = None


# ----------------------------------------------------------------------------- numpy loops


def lms_numpy(x, d, mu, n_taps):
    """Plain per-sample LMS (eq 21); returns (weights (L,), errors (n,))."""
    W = np.zeros(n_taps, x.dtype)
    X = np.zeros(n_taps, x.dtype)
    e = np.zeros(len(x), x.dtype)
    for k in range(len(x)):
        X[1:] = X[:-1]
        X[0] = x[k]
        e[k] = d[k] - W @ X
        W += mu * e[k] * X
    return W, e


def fxlms_numpy(r, f, dd, A, B, C, D, n_taps, mu):
    """Plain per-sample FxLMS (eq 23). ``f (2, n)`` filtered references, ``dd (n, 2)`` the
    delayed desired signal, ``mu (2,)``. Returns (weights (N,), errors (n, 2))."""
    n = len(r)
    W = np.zeros(n_taps, r.dtype)
    R = np.zeros(n_taps, r.dtype)
    F = np.zeros((2, n_taps), r.dtype)
    x = np.zeros(A.shape[0], r.dtype)
    E = np.zeros((n, 2), r.dtype)
    b, dv = B[:, 0], D[:, 0]
    for k in range(n):
        R[1:] = R[:-1]
        R[0] = r[k]
        F[:, 1:] = F[:, :-1]
        F[:, 0] = f[:, k]
        u = W @ R
        y = C @ x + dv * u
        x = A @ x + b * u
        E[k] = dd[k] - y
        W += (mu * E[k]) @ F
    return W, E


# ----------------------------------------------------------------------------- numba loops

if numba is not None:

    @numba.njit(fastmath=True, cache=False)
    def _lms_numba_one(x, d, mu, n_taps, e_out, zero):
        # doubled circular buffer: buf[h : h + L] is [x_k, x_{k-1}, ...] (newest first)
        L = n_taps
        W = np.zeros(L, x.dtype)
        buf = np.zeros(2 * L, x.dtype)
        h = 0
        for k in range(x.shape[0]):
            h = h - 1 if h > 0 else L - 1
            buf[h] = x[k]
            buf[h + L] = x[k]
            win = buf[h : h + L]  # a view: lets LLVM vectorise the loops below
            y = zero  # typed accumulator: float32 stays float32 (SIMD)
            for j in range(L):
                y += W[j] * win[j]
            e = d[k] - y
            e_out[k] = e
            g = mu * e
            for j in range(L):
                W[j] += g * win[j]
        return W

    @numba.njit(fastmath=True, cache=False)
    def _fxlms_numba_one(r, f, dd, A, B, C, D, n_taps, mu, e_out, zero):
        L = n_taps
        ns = A.shape[0]
        W = np.zeros(L, r.dtype)
        rb = np.zeros(2 * L, r.dtype)
        fb0 = np.zeros(2 * L, r.dtype)
        fb1 = np.zeros(2 * L, r.dtype)
        x = np.zeros(ns, r.dtype)
        xn = np.zeros(ns, r.dtype)
        h = 0
        for k in range(r.shape[0]):
            h = h - 1 if h > 0 else L - 1
            rb[h] = r[k]
            rb[h + L] = r[k]
            fb0[h] = f[0, k]
            fb0[h + L] = f[0, k]
            fb1[h] = f[1, k]
            fb1[h + L] = f[1, k]
            rw = rb[h : h + L]  # views: let LLVM vectorise the loops below
            w0 = fb0[h : h + L]
            w1 = fb1[h : h + L]
            u = zero
            for j in range(L):
                u += W[j] * rw[j]
            e0 = dd[k, 0] - D[0, 0] * u
            e1 = dd[k, 1] - D[1, 0] * u
            for m in range(ns):
                e0 -= C[0, m] * x[m]
                e1 -= C[1, m] * x[m]
            for m in range(ns):
                acc = B[m, 0] * u
                for q in range(ns):
                    acc += A[m, q] * x[q]
                xn[m] = acc
            for m in range(ns):
                x[m] = xn[m]
            e_out[k, 0] = e0
            e_out[k, 1] = e1
            g0 = mu[0] * e0
            g1 = mu[1] * e1
            for j in range(L):
                W[j] += g0 * w0[j] + g1 * w1[j]
        return W


    @numba.njit(fastmath=True, parallel=True, cache=False)
    def _lms_numba_prange(x, d, mus, n_taps, W, E, zero):
        # the serial loop's body, one configuration per prange iteration (all cores)
        for c in numba.prange(mus.shape[0]):
            W[c] = _lms_numba_one(x, d, mus[c], n_taps, E[c], zero)

    @numba.njit(fastmath=True, parallel=True, cache=False)
    def _fxlms_numba_prange(r, f, dd, A, B, C, D, n_taps, mus, W, E, zero):
        for c in numba.prange(mus.shape[0]):
            W[c] = _fxlms_numba_one(r, f, dd, A, B, C, D, n_taps, mus[c], E[c], zero)


def _need_numba():
    if numba is None:
        raise RuntimeError("numba is not installed (pip install 'qcar-jax[bench]')")


def numba_threads() -> int:
    """Threads numba's ``prange`` loops use (all cores unless NUMBA_NUM_THREADS says less)."""
    _need_numba()
    return int(numba.get_num_threads())


def lms_numba(x, d, mus, n_taps, *, parallel: bool = False):
    """numba (fastmath) LMS over configurations ``mus (C,)``: weights (C, L), errors (C, n).

    ``parallel=False``: one configuration after another on one core; ``parallel=True``: the
    same per-configuration loop under ``numba.prange`` (configurations spread over all
    cores) — the peer a user would write for a sweep.
    """
    _need_numba()
    W = np.zeros((len(mus), n_taps), x.dtype)
    E = np.zeros((len(mus), len(x)), x.dtype)
    if parallel:
        with numba.parallel_chunksize(1):  # dynamic scheduling: a busy core delays no batch
            _lms_numba_prange(x, d, np.asarray(mus, x.dtype), n_taps, W, E, x.dtype.type(0))
        return W, E
    for c, mu in enumerate(mus):
        W[c] = _lms_numba_one(x, d, x.dtype.type(mu), n_taps, E[c], x.dtype.type(0))
    return W, E


def fxlms_numba(r, f, dd, A, B, C, D, n_taps, mus, *, parallel: bool = False):
    """numba (fastmath) FxLMS over configurations ``mus (C, 2)`` (shared delay); serial, or
    with ``parallel=True`` the same loop under ``numba.prange`` over configurations."""
    _need_numba()
    W = np.zeros((len(mus), n_taps), r.dtype)
    E = np.zeros((len(mus), len(r), 2), r.dtype)
    if parallel:
        with numba.parallel_chunksize(1):
            _fxlms_numba_prange(
                r, f, dd, A, B, C, D, n_taps, np.ascontiguousarray(mus, r.dtype), W, E, r.dtype.type(0)
            )
        return W, E
    for c in range(len(mus)):
        W[c] = _fxlms_numba_one(
            r, f, dd, A, B, C, D, n_taps, mus[c].astype(r.dtype), E[c], r.dtype.type(0)
        )
    return W, E


# ----------------------------------------------------------------------------- padasip


def lms_padasip(x, d, mu, n_taps):
    """padasip's FilterLMS (its own per-sample Python loop); errors (n,).

    padasip's regressor rows are x[k−L+1 … k] (oldest first) from ``input_from_history``, and
    the first L−1 samples have no full history: we pad x with L−1 zeros in front so that its
    sample k sees exactly our X_k reversed, and the result equals eq 21.
    """
    if padasip is None:
        raise RuntimeError("padasip is not installed (pip install 'qcar-jax[bench]')")
    xp = np.concatenate([np.zeros(n_taps - 1, x.dtype), x])
    X = padasip.input_from_history(xp, n_taps)  # (n, L), oldest first
    filt = padasip.filters.FilterLMS(n=n_taps, mu=float(mu), w="zeros")
    _, e, _ = filt.run(d, X)
    return filt.w[::-1].copy(), e


# ----------------------------------------------------------------------------- vmapped scan


def lms_scan(x, d, mus, n_taps):
    """The straightforward vmapped ``lax.scan`` (:func:`qcar_jax.lms.run`, buffer shifting)."""
    import jax
    import jax.numpy as jnp

    from qcar_jax import lms

    dtype = jnp.asarray(x).dtype

    @jax.jit
    def run(x, d, mus):
        def one(mu):
            params = lms.make_params(mu, n_taps, dtype=dtype)
            state, out = lms.run(lms.init(n_taps, dtype), x, d, params)
            return state.weights, out.error

        return jax.vmap(one)(mus)

    return run


def fxlms_scan(r, f, dd, dss, models, n_taps, mus):
    """The straightforward vmapped ``lax.scan`` (:func:`qcar_jax.fxlms.run`) over ``mus (C, 2)``."""
    import jax
    import jax.numpy as jnp

    from qcar_jax import fxlms

    dtype = jnp.asarray(r).dtype
    inputs = fxlms.FxLMSInputs(
        jnp.asarray(r),
        jnp.asarray(f.T),
        jnp.asarray(dd),
        jnp.asarray(dd),
        jnp.ones_like(jnp.asarray(dd)),
    )

    @jax.jit
    def run(mus):
        def one(mu):
            params = fxlms.make_params(dss, models, mu, n_taps, dtype=dtype)
            state = fxlms.init(n_taps, dss, models, dtype=dtype)
            final, out = fxlms.run(state, inputs, params)
            return final.weights, out.error

        return jax.vmap(one)(mus)

    return run


# ----------------------------------------------------------------------------- check


def check_baselines(rng, tol=1e-9):
    """Assert that numba, padasip and the numpy loops agree (float64, short signals).

    Returns the max relative differences (errors and weights) per pair.
    """

    def rel(a, b):
        return float(np.max(np.abs(np.asarray(a) - b)) / np.max(np.abs(b)))

    n, L = 300, 16
    x = rng.standard_normal(n)
    d = np.convolve(x, rng.standard_normal(6))[:n]
    W_np, e_np = lms_numpy(x, d, 0.01, L)
    out = {}
    if numba is not None:
        W_nb, e_nb = lms_numba(x, d, np.array([0.01]), L)
        out["lms_numba_vs_numpy"] = max(rel(e_nb[0], e_np), rel(W_nb[0], W_np))
        # the prange loop over several configurations against the serial loop and numpy
        mus = np.array([0.002, 0.005, 0.01, 0.02, 0.03])
        W_s, e_s = lms_numba(x, d, mus, L)
        W_p, e_p = lms_numba(x, d, mus, L, parallel=True)
        out["lms_numba_parallel_vs_serial"] = max(rel(e_p, e_s), rel(W_p, W_s))
        out["lms_numba_parallel_vs_numpy"] = max(rel(e_p[2], e_np), rel(W_p[2], W_np))
    if padasip is not None:
        W_pa, e_pa = lms_padasip(x, d, 0.01, L)
        out["lms_padasip_vs_numpy"] = max(rel(e_pa, e_np), rel(W_pa, W_np))
    A = np.array([[0.9, 0.1], [-0.2, 0.8]])
    B = np.array([[0.5], [0.1]])
    C = np.array([[1.0, 0.3], [0.2, -0.4]])
    D = np.array([[0.1], [0.05]])
    f = rng.standard_normal((2, n))
    dd = rng.standard_normal((n, 2))
    mu = np.array([0.002, 0.004])
    W_np, E_np = fxlms_numpy(x, f, dd, A, B, C, D, L, mu)
    if numba is not None:
        W_nb, E_nb = fxlms_numba(x, f, dd, A, B, C, D, L, mu[None])
        out["fxlms_numba_vs_numpy"] = max(rel(E_nb[0], E_np), rel(W_nb[0], W_np))
        mus = np.array([[0.001, 0.002], [0.002, 0.004], [0.0005, 0.006], [0.003, 0.001]])
        W_s, E_s = fxlms_numba(x, f, dd, A, B, C, D, L, mus)
        W_p, E_p = fxlms_numba(x, f, dd, A, B, C, D, L, mus, parallel=True)
        out["fxlms_numba_parallel_vs_serial"] = max(rel(E_p, E_s), rel(W_p, W_s))
        out["fxlms_numba_parallel_vs_numpy"] = max(rel(E_p[1], E_np), rel(W_p[1], W_np))
    bad = {k: v for k, v in out.items() if not v < tol}
    if bad:
        raise AssertionError(f"baselines disagree with the numpy loops: {bad}")
    return out
