"""Exact block reformulation of sample-by-sample (Fx)LMS, shared by both kernels.

The sample-by-sample recursion for configuration c (one FIR W, P error paths):

    u_k     = W_kᵀ R_k                                 (drive / filter output)
    e_{i,k} = b_{i,k} − Σ_{m≤k} h_i[k−m] u_m          (b: desired minus free plant response)
    W_{k+1} = a_k W_k + Σ_i μ_i ν_k e_{i,k} F_{i,k}     (a_k = 1 − leak rate, ν_k NLMS scale)

For LMS the "plant" is the identity (h = δ, P = 1, F = R = X). Inside a block of T samples
the weights are W_{k0} plus the block's own rank-1 updates, so

    u_t = (Π_{m<t} a_m) W_{k0}ᵀR_t + Σ_{s<t} (Π_{m=s+1}^{t−1} a_m) Σ_i μ_i ν_s K_i[t, s] e_{i,s},
    K_i[t, s] = F_{i,s}ᵀ R_t   (a T×T Gram matrix of the block's tap vectors).

That is a unit lower-triangular system in (u, e). It is solved exactly, block by block:
with no leakage and a shared K, e is eliminated, (I + Σ_i μ_i K̃_i H_i) u = rhs (H the plant's
Toeplitz impulse response), and a scan over sub-blocks of ``sub`` samples solves it — one GEMM
for the effect of all earlier samples, then a ``sub``-sample forward substitution vectorised
over configurations. K itself comes from a sliding-window recursion (no T×T×L matmul). One
more matmul updates W. With leakage or per-configuration masks the (u, e) system is solved
directly with per-configuration decay factors. Nothing here approximates: it is the same
arithmetic, reassociated.

Internal layout: configurations last (``W`` is ``(L, C)``, drives ``(T, C)``, errors
``(P, T, C)``) so that every matmul is a plain GEMM against a shared matrix.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

__all__ = ["KernelInfo", "PlantMatrices", "run_blocks"]


class KernelInfo(NamedTuple):
    """Divergence report of a sweep.

    Attributes:
      diverged: ``(C,)`` bool — a non-finite error, weight or plant state appeared.
      diverged_at: ``(C,)`` int — first sample index whose error was non-finite (or the last
        sample of the block whose weights became non-finite); −1 when not diverged.
    """

    diverged: jax.Array
    diverged_at: jax.Array


class PlantMatrices(NamedTuple):
    """Discrete state space x_{k+1} = A x_k + B u_k, y_k = C x_k + D u_k (P outputs)."""

    A: jax.Array  # (ns, ns)
    B: jax.Array  # (ns, 1)
    C: jax.Array  # (P, ns)
    D: jax.Array  # (P, 1)


# ----------------------------------------------------------------------------- tables


def _rows(sig: jax.Array, starts: jax.Array, width: int, out_axis: int = -2) -> jax.Array:
    """Stacked contiguous slices ``sig[..., s : s + width]`` for each start (one fused gather);
    the slice index is axis ``out_axis`` of the result."""
    return jax.vmap(
        lambda s: lax.dynamic_slice_in_dim(sig, s, width, axis=-1), out_axes=out_axis
    )(starts)


def _sliding_gram(wr: jax.Array, wf: jax.Array, base: jax.Array, T: int, L: int) -> jax.Array:
    """Gram matrices ``K[i, t, s] = R_tᵀF_{i,s}`` (t ≥ s) of one block without a T×T×L matmul.

    Along a diagonal (lag l = t − s) consecutive entries differ by one new and one dropped
    product: c_l(s) = c_l(s−1) + r[s+l] f[s] − r[s+l−L] f[s−L] (window indices shifted by
    L−1), so K = base (the first column, ``base (P, T)`` = R_l·F_{i,0}) plus a cumulative sum
    of T×T differences. ``wr (N,)``, ``wf (P, N)`` windows of length N = T + L − 1.
    Entries with t < s are not valid (not used).
    """
    l = np.arange(T)[:, None]
    m = np.arange(T)[None, :]
    ok = (m >= 1) & (l + m <= T - 1)
    i_new = np.where(ok, m + l + L - 1, 0)
    i_old = np.where(ok, m + l - 1, 0)
    f_new = np.where(m[0] >= 1, m[0] + L - 1, 0)
    f_old = np.where(m[0] >= 1, m[0] - 1, 0)
    delta = wr[i_new][None] * wf[:, f_new][:, None, :] - wr[i_old][None] * wf[:, f_old][:, None, :]
    delta = jnp.where(ok[None], delta, 0.0)  # (P, l, m)
    upper = np.triu(np.ones((T, T)), 0)  # [m, s] = 1 for m ≤ s
    P = wf.shape[0]
    cum = (delta.reshape(P * T, T) @ upper.astype(delta.dtype)).reshape(P, T, T)  # Σ_{m ≤ s}
    kls = base[:, :, None] + cum  # (P, l, s): K[i, s + l, s]
    t, s_ = np.arange(T)[:, None], np.arange(T)[None, :]
    lag = np.where(t >= s_, t - s_, 0)
    return kls[:, lag, np.broadcast_to(s_, (T, T))]


def _plant_tables(pm: PlantMatrices, T: int):
    """Impulse response and block propagators of the plant for a block of T samples.

    Returns h ``(T, P)`` (h[0] = D, h[m] = C A^{m−1} B), Gam ``(T, P, ns)`` = C A^t,
    AT ``(ns, ns)`` = A^T and Phi ``(T, ns)`` with Phi[s] = (A^{T−1−s} B)ᵀ.
    """
    A, B, Cm, D = pm
    ns = A.shape[0]
    eye = jnp.eye(ns, dtype=A.dtype)
    _, pows = lax.scan(lambda M, _: (A @ M, M), eye, None, length=T + 1)
    P_ = pows  # (T+1, ns, ns): A^0 … A^T
    Gam = jnp.einsum("in,tnm->tim", Cm, P_[:T])  # C A^t
    AB = jnp.einsum("tnm,m->tn", P_[:T], B[:, 0])  # A^t B, t < T
    h = jnp.concatenate([D[:, 0][None, :], jnp.einsum("in,tn->ti", Cm, AB[: T - 1])], axis=0)
    Phi = AB[::-1]  # Phi[s] = A^{T-1-s} B
    return h, Gam, P_[T], Phi


def _toeplitz_lower(h: jax.Array, rows: np.ndarray, cols: np.ndarray) -> jax.Array:
    """``out[a, b, i] = h[rows[a] − cols[b], i]`` for rows ≥ cols, else 0."""
    lag = rows[:, None] - cols[None, :]
    valid = lag >= 0
    out = h[np.where(valid, lag, 0)]
    return jnp.where(valid[..., None], out, 0.0)


def _thin_matmul(a: jax.Array, b: jax.Array) -> jax.Array:
    """``a @ b`` for a tiny inner dimension (≤ 16), as an unrolled sum of outer products.

    XLA's CPU dot path is very slow for inner dimensions of 2–8 (hundreds of µs for a
    (32×8)·(8×256) product); an explicit elementwise sum fuses into one cheap loop.
    """
    out = a[:, 0:1] * b[0:1, :]
    for k in range(1, a.shape[1]):
        out = out + a[:, k : k + 1] * b[k : k + 1, :]
    return out


def _excl_cumprod(a: jax.Array, axis: int = 0) -> jax.Array:
    """Exclusive cumulative product along ``axis``: out[0] = 1, out[t] = Π_{m<t} a[m] (length+1)."""
    shape = list(a.shape)
    shape[axis] = 1
    ones = jnp.ones(shape, a.dtype)
    return jnp.concatenate([ones, jnp.cumprod(a, axis=axis)], axis=axis)


def _rev_excl_cumprod(a: jax.Array) -> jax.Array:
    """out[s] = Π_{m=s+1}^{n−1} a[m] along axis 0 (out[n−1] = 1)."""
    n = a.shape[0]
    if n == 1:
        return jnp.ones_like(a)
    tail = jnp.cumprod(a[1:][::-1], axis=0)[::-1]
    return jnp.concatenate([tail, jnp.ones_like(a[:1])], axis=0)


def _decay_matrix(a: jax.Array) -> jax.Array:
    """``D[t, s] = Π_{m=s+1}^{t−1} a[m]`` for s < t (0 elsewhere); ``a`` is ``(n, ...)``."""
    n = a.shape[0]
    m = np.arange(n)
    t, s = m[:, None, None], m[None, :, None]
    inside = (m[None, None, :] > s) & (m[None, None, :] < t)  # (n, n, n)
    inside = inside.reshape(inside.shape + (1,) * (a.ndim - 1))
    prod = jnp.prod(jnp.where(inside, a[None, None], 1.0), axis=2)
    lower = (np.arange(n)[:, None] > np.arange(n)[None, :]).reshape((n, n) + (1,) * (a.ndim - 1))
    return jnp.where(lower, prod, 0.0)


# ----------------------------------------------------------------------------- solve


def _forward_substitution(N: jax.Array, rhs: jax.Array) -> jax.Array:
    """Solve (I + N) x = rhs per configuration; N ``(n, n, C)`` strictly lower in (t, s).

    ``N`` is given as ``Nt[s, t, c] = N[t, s, c]`` so that column s is contiguous. One fused
    update per sample (a ``fori_loop``, so XLA cannot fuse — and recompute — across steps).
    """
    n = rhs.shape[0]
    if n == 1:
        return rhs

    def step(s, x):
        return x - lax.dynamic_index_in_dim(N, s, 0, keepdims=False) * lax.dynamic_index_in_dim(
            x, s, 0
        )

    return lax.fori_loop(0, n - 1, step, rhs)


class Group(NamedTuple):
    """Static description of one set of configurations sharing a filter length."""

    length: int  # active taps L_g
    start: int  # first configuration (in the internal, group-sorted order)
    stop: int


def _solve_block(rho_u, b, K, mu, nu, decay, h, sub):
    """Exact (u, e) of one block for one group of configurations.

    Args:
      rho_u: ``(T, C)`` decayed free drive (Π_{m<t} a_m) W_{k0}ᵀR_t.
      b: ``(P, T, C)`` desired minus free plant response.
      K: ``(P, T, T)`` shared, or ``(P, T, T, C)`` per configuration: K[i, t, s] = F_{i,s}ᵀR_t
        (only s < t is read).
      mu: ``(P, C)`` step sizes.
      nu: ``None``, ``(T,)`` shared or ``(T, C)`` per-configuration NLMS scale of sample s.
      decay: ``None`` or ``(T, C)`` leakage factors a_t (W_{t+1} = a_t W_t + …).
      h: ``None`` (identity plant: e = b − u) or ``(T, P)`` impulse response, h[0] = D.
      sub: sub-block size.

    Returns:
      u ``(T, C)``, e ``(P, T, C)``.
    """
    _P, T, _C = b.shape
    per_cfg = K.ndim == 4 or (nu is not None and nu.ndim == 2) or decay is not None
    # Column-scaled Gram: Kn[i, t, s] = K[i, t, s] ν_s.
    if nu is None:
        Kn = K
    elif nu.ndim == 1:
        Kn = K * (nu[None, None, :, None] if K.ndim == 4 else nu[None, None, :])
    else:
        Kn = (K if K.ndim == 4 else K[..., None]) * nu[None, None, :, :]
    bounds = [(p, min(p + sub, T)) for p in range(0, T, sub)]
    us, es = [], []
    rho_e = b
    for p, q in bounds:
        n = q - p
        ru = rho_u[p:q]  # (n, C)
        re = rho_e[:, p:q]  # (P, n, C)
        Kd = Kn[:, p:q, p:q]  # (P, n, n[, C])
        lower = np.tril(np.ones((n, n)), -1).astype(b.dtype)
        Hloc = None if h is None else _toeplitz_lower(h, np.arange(n), np.arange(n))  # (n, n, P)
        if not per_cfg:
            # Shared matrices: Ǩ_i = μ_i Kd_i (strictly lower); N = Σ_i μ_i Kd_i H_i.
            Kl = Kd * lower[None]
            G = Kl if h is None else jnp.einsum("itm,msi->its", Kl, Hloc)
            Nt = jnp.einsum("its,ic->stc", G, mu)  # (s, t, C)
            rhs = ru + jnp.einsum("its,isc->tc", Kl, mu[:, None, :] * re)
        else:
            Kl = (Kd if Kd.ndim == 4 else Kd[..., None]) * lower[None, :, :, None]
            if decay is not None:
                Kl = Kl * _decay_matrix(decay[p:q])[None]
            Kl = Kl * mu[:, None, None, :]  # Ǩ[i, t, s, c]
            G = Kl if h is None else jnp.einsum("itmc,msi->itsc", Kl, Hloc)
            Nt = jnp.transpose(jnp.sum(G, axis=0), (1, 0, 2))
            rhs = ru + jnp.einsum("itsc,isc->tc", Kl, re)
        u_J = _forward_substitution(Nt, rhs)
        e_J = re - (u_J[None] if h is None else jnp.einsum("tsi,sc->itc", Hloc, u_J))
        us.append(u_J)
        es.append(e_J)
        if q < T:
            # Effect of this sub-block on the rest of the block: through the weights (K) on
            # the drives, and through the plant (h) on the errors.
            eh = mu[:, None, :] * e_J  # (P, n, C); ν_s is already in Kn
            if decay is not None:
                eh = eh * _rev_excl_cumprod(decay[p:q])[None]
            Koff = Kn[:, q:, p:q]  # (P, T−q, n[, C])
            if Koff.ndim == 3:
                du = jnp.einsum("its,isc->tc", Koff, eh)
            else:
                du = jnp.einsum("itsc,isc->tc", Koff, eh)
            if decay is not None:
                du = du * _excl_cumprod(decay[q : T - 1])
            rho_u = rho_u.at[q:].add(du)
            if h is not None:
                Hoff = _toeplitz_lower(h, np.arange(q, T), np.arange(p, q))  # (T−q, n, P)
                rho_e = rho_e.at[:, q:].add(-jnp.einsum("tsi,sc->itc", Hoff, u_J))
    return jnp.concatenate(us, axis=0), jnp.concatenate(es, axis=1)


def _staged_substitution(G: jax.Array, mu: jax.Array, rhs: jax.Array, sub: int) -> jax.Array:
    """Solve (I + Σ_i μ_i G_i) u = rhs per configuration, G ``(P, T, T)`` shared strictly lower.

    A ``lax.scan`` over sub-blocks of ``sub`` samples: sub-block J first subtracts the effect
    of every solved sample (one GEMM against the zero-padded, μ-scaled solution so far), then
    solves its own ``sub``×``sub`` system by forward substitution. The scan's operands are
    real buffers, which keeps XLA from re-fusing (recomputing) rhs into every sub-block. T is
    padded with zero rows/columns to a multiple of ``sub`` (exact: the padded unknowns are 0).
    """
    P, T, _ = G.shape
    C = rhs.shape[1]
    nJ = -(-T // sub)
    Tp = nJ * sub
    if Tp != T:
        G = jnp.pad(G, ((0, 0), (0, Tp - T), (0, Tp - T)))
        rhs = jnp.pad(rhs, ((0, Tp - T), (0, 0)))
    # rows of sub-block J against all columns (s, i), sample-major: (nJ, sub, Tp·P)
    G_rows = jnp.transpose(G, (1, 2, 0)).reshape(nJ, sub, Tp * P)
    # diagonal blocks arranged for the μ-mixing: (nJ, s·t, P)
    diag = jnp.stack([G[:, J * sub : (J + 1) * sub, J * sub : (J + 1) * sub] for J in range(nJ)])
    diag = jnp.transpose(diag, (0, 3, 2, 1)).reshape(nJ, sub * sub, P)

    def stage(mu_u, xs):
        J, g_rows, d, r_J = xs
        r_J = r_J - g_rows @ mu_u
        Nt = _thin_matmul(d, mu).reshape(sub, sub, C)  # Nt[s, t, c] = Σ_i μ_i G_i[t, s]
        u_J = _forward_substitution(Nt, r_J)
        mu_u = lax.dynamic_update_slice_in_dim(
            mu_u, (u_J[:, None, :] * mu[None]).reshape(sub * P, C), J * sub * P, 0
        )
        return mu_u, u_J

    _, u = lax.scan(
        stage,
        jnp.zeros((Tp * P, C), rhs.dtype),
        (jnp.arange(nJ), G_rows, diag, rhs.reshape(nJ, sub, C)),
    )
    return u.reshape(Tp, C)[:T]


def _solve_block_shared(u0, dblk, free, K, mu, nu, h, sub):
    """Fast exact (u, e) when K is shared and there is no leakage (the common sweep).

    Eliminating e gives (I + Σ_i μ_i G_i) u = u0 + Σ_i μ_i K̃_i b_i with K̃_i = K_i ν
    (strictly lower), G_i = K̃_i H_i and b = d_Δ − (free plant response) — shared matrices,
    so the whole correction is 2-D GEMMs (configurations as the GEMM's N dimension) except a
    ``sub``-sample forward substitution per sub-block (left-looking: sub-block J gathers the
    effect of all earlier ones in one GEMM).

    Args:
      u0: ``(T, C)`` free drives W_{k0}ᵀR_t.
      dblk: ``(P, T, 1)`` desired block shared by all configurations (then K̃ d is a vector:
        no GEMM), or ``(P, T, C)`` per configuration (different delays).
      free: None (no plant state) or ``(Gam (T, P, ns), x0 (ns, C))``: free response Γ_t x0.
      K, mu, nu, h, sub: as :func:`_solve_block` (``nu`` None or ``(T,)``).

    Returns u ``(T, C)``, e ``(P, T, C)``.
    """
    T, C = u0.shape
    P = dblk.shape[0]
    Kt = K if nu is None else K * nu[None, None, :]
    Kt = Kt * np.tril(np.ones((T, T)), -1).astype(u0.dtype)[None]  # (P, T, T) strictly lower
    if h is None:
        G = Kt
        Hstack = None
    else:
        Hfull = _toeplitz_lower(h, np.arange(T), np.arange(T))  # (T, T, P)
        Hstack = jnp.moveaxis(Hfull, 2, 0)  # (P, T, T): H_i[t, s]
        G = jnp.stack([Kt[i] @ Hstack[i] for i in range(P)])  # (P, T, T)
    # rhs = u0 + Σ_i μ_i K̃_i (d_i − Γ_i x0)
    if dblk.shape[2] == 1:
        Kd = jnp.einsum("its,is->ti", Kt, dblk[:, :, 0])  # (T, P)
        rhs = u0 + _thin_matmul(Kd, mu)
    else:
        Kt2 = jnp.transpose(Kt, (1, 2, 0)).reshape(T, T * P)
        rhs = u0 + Kt2 @ (jnp.transpose(dblk, (1, 0, 2)) * mu[None]).reshape(T * P, C)
    if free is not None:
        Gam, x0 = free
        ns = x0.shape[0]
        KG = jnp.einsum("its,sin->tin", Kt, Gam).reshape(T, P * ns)  # K̃_i Γ_i
        rhs = rhs - _thin_matmul(KG, (mu[:, None, :] * x0[None]).reshape(P * ns, C))
        yfree = _thin_matmul(jnp.transpose(Gam, (1, 0, 2)).reshape(P * T, ns), x0).reshape(P, T, C)
    u = _staged_substitution(G, mu, rhs, sub)
    Hu = u[None] if h is None else (Hstack.reshape(P * T, T) @ u).reshape(P, T, C)
    e = dblk - Hu if free is None else dblk - yfree - Hu
    return u, e


# ----------------------------------------------------------------------------- masked Gram


def _masked_gram(wr, wf, n_active, L, T):
    """Per-configuration Gram ``K[i, t, s, c] = Σ_{j<n_c} F_{i,s}[j] R_t[j]`` and lag-0 norms.

    Built from prefix sums of the lagged products over the block's window (no per-config
    matmul): K[i, s+l, s] = Q_l[s+L] − Q_l[s+L−n_c], Q_l the prefix sum of wf[w]·wr[w+l].
    Returns K ``(P, T, T, C)`` (valid for s < t) and ``norm0`` ``(T, C)`` = Σ_{j<n_c} R_s[j]²
    (used by NLMS, where F = R).
    """
    _P, nw = wf.shape
    lags = np.arange(T)
    idx = np.arange(nw)[None, :] + lags[:, None]  # (T, nw) index of wr[w + l]
    ok = idx < nw
    wr_l = jnp.where(ok, wr[np.where(ok, idx, 0)], 0.0)  # (T, nw)
    prod = wf[:, None, :] * wr_l[None]  # (P, T_l, nw)
    Q = jnp.concatenate(
        [jnp.zeros(prod.shape[:2] + (1,), prod.dtype), jnp.cumsum(prod, axis=2)], axis=2
    )
    top = Q[:, :, L : L + T]  # Q_l[s+L], (P, T_l, T_s)

    def lower_end(n):
        return lax.dynamic_slice_in_dim(Q, L - n, T, axis=2)  # Q_l[s+L−n]

    Kls = top[..., None] - jnp.moveaxis(jax.vmap(lower_end)(n_active), 0, -1)  # (P, l, s, C)
    t, s = np.arange(T)[:, None], np.arange(T)[None, :]
    lag = np.where(t >= s, t - s, 0)
    K = Kls[:, lag, np.broadcast_to(s, (T, T))]  # (P, t, s, C)
    norm0 = Kls[0, 0]  # (T_s, C) lag 0 (meaningful when wf[0] is wr)
    return K, norm0


# ----------------------------------------------------------------------------- driver


def run_blocks(
    r: jax.Array,
    f: jax.Array,
    dsrc: jax.Array,
    delay: jax.Array | None,
    mu: jax.Array,
    leak_rate: jax.Array | None,
    plant: PlantMatrices | None,
    w0: jax.Array | None,
    n_active: jax.Array | None,
    acc0,
    *,
    n_taps: int,
    groups: tuple[Group, ...],
    block: int,
    sub: int,
    nlms: bool,
    eps: float,
    leak_nu: bool,
    accumulate: Callable | None,
    aux_fn: Callable,
):
    """Run the exact block recursion over a whole signal (configurations in group order).

    Args:
      r: ``(n,)`` drive tap input (u = WᵀR). f: ``(P, n)`` update tap inputs, or None
        when they are r itself (LMS, P = 1).
      dsrc: ``(n, P)`` desired signal; ``delay`` ``(C,)`` int samples or None (shared, no delay).
      mu: ``(C, P)``; leak_rate: ``(C,)`` (a = 1 − leak_rate·[ν if leak_nu]) or None.
      plant: None for LMS (identity), else PlantMatrices.
      w0: ``(C, n_taps)`` initial weights or None. n_active: ``(C,)`` traced lengths or None.
      groups: static groups of equal length (concrete lengths), in configuration order.
      accumulate: ``acc = accumulate(acc, k0, error_block, aux)`` or None (keep traces).
      aux_fn: ``(e (C,T,P), u (C,T), y (C,T,P), dblk, diverged) -> (error_block, aux)``.

    Returns:
      (weights ``(C, n_taps)``, acc or traces, KernelInfo).
    """
    n = r.shape[0]
    Cn = mu.shape[0]
    L = n_taps
    dt = r.dtype
    mu_t = mu.T  # (P, C)
    r_pad = jnp.concatenate([jnp.zeros((L - 1,), dt), r])
    r_rev = r_pad[::-1]
    shared_taps = f is None  # LMS: the update taps are the filter's own taps (F = R = X)
    P = 1 if shared_taps else f.shape[0]
    f_pad = None if shared_taps else jnp.concatenate([jnp.zeros((P, L - 1), dt), f], axis=1)
    ns = 0 if plant is None else plant.A.shape[0]

    if w0 is None:
        W_init = tuple(jnp.zeros((g.length, g.stop - g.start), dt) for g in groups)
    else:
        W_init = tuple(jnp.asarray(w0, dt)[g.start : g.stop, : g.length].T for g in groups)
    if n_active is not None:
        tapmask = (np.arange(L)[:, None] < n_active[None, :]).astype(dt)  # (L, C)
        W_init = (W_init[0] * tapmask,)
    xp0 = jnp.zeros((ns, Cn), dt)
    dead0 = jnp.zeros((Cn,), bool)
    dead_at0 = jnp.full((Cn,), -1, jnp.int32)

    def make_block(T: int):
        tables = None if plant is None else _plant_tables(plant, T)

        def body(carry, k0):
            Ws, xp, dead, dead_at, acc = carry
            k0 = jnp.asarray(k0, jnp.int32)
            wr = lax.dynamic_slice_in_dim(r_pad, k0, T + L - 1)
            wf = None if shared_taps else lax.dynamic_slice_in_dim(f_pad, k0, T + L - 1, axis=1)
            # Tap matrices as rows of contiguous slices (one fused gather each, no per-element
            # index arithmetic): Rm[t, j] = r_pad[k0 + t − j + L − 1] = r_rev[n − 1 − k0 − t + j]
            # and the update's FT[j, (i, s)] = f_pad[i, k0 + L − 1 − j + s], built directly in
            # the GEMM's layout (no transpose).
            Rm = _rows(r_rev, n - 1 - k0 - jnp.arange(T), L)  # (T, L)
            FT = _rows(r_pad[None] if shared_taps else f_pad, k0 + L - 1 - jnp.arange(L), T, 0)
            FT = FT.reshape(L, P * T)  # (L, P·T), columns (i, s)
            live = (~dead).astype(dt)
            mu_eff = mu_t * live[None]
            # desired block (P, T, C) and free plant response
            if delay is None:
                dblk = lax.dynamic_slice_in_dim(dsrc, k0, T, axis=0).T[:, :, None]  # (P, T, 1)
            else:
                ii = k0 + jnp.arange(T)[:, None] - delay[None, :]  # (T, C)
                dblk = jnp.where(
                    (ii >= 0)[None], jnp.moveaxis(dsrc[jnp.clip(ii, 0, n - 1)], -1, 0), 0.0
                )
            if plant is not None:
                h, Gam, AT, Phi = tables
                GamPT = jnp.transpose(Gam, (1, 0, 2)).reshape(P * T, -1)  # rows (i, t): C_i A^t
                b = dblk - _thin_matmul(GamPT, xp).reshape(P, T, Cn)
            else:
                h = None
                b = jnp.broadcast_to(dblk, (P, T, Cn))
            us, es, Wn = [], [], []
            for gi, g in enumerate(groups):
                sl = slice(g.start, g.stop)
                Lg = g.length
                Rg, FTg = Rm[:, :Lg], FT[:Lg]
                Wg = Ws[gi]
                if n_active is not None:
                    K, norm0 = _masked_gram(wr, wr[None] if shared_taps else wf, n_active, L, T)
                    nu = (1.0 / (eps + norm0)) if nlms else None  # (T, C)
                else:
                    wr_g = wr[L - Lg :]
                    wf_g = wr_g[None] if shared_taps else wf[:, L - Lg :]
                    F0 = FTg.reshape(Lg, P, T)[:, :, 0].T  # (P, Lg): F_{i,0}
                    base = jnp.sum(Rg[None] * F0[:, None, :], axis=-1)  # (P, T): R_l·F_{i,0}
                    K = _sliding_gram(wr_g, wf_g, base, T, Lg)  # (P, T, T), t ≥ s
                    nu = (1.0 / (eps + jnp.sum(Rg * Rg, axis=1))) if nlms else None  # (T,)
                mu_g = mu_eff[:, sl]
                if leak_rate is not None:
                    lr = leak_rate[sl] * live[sl]
                    if leak_nu and nu is not None:
                        decay = 1.0 - lr[None, :] * (nu if nu.ndim == 2 else nu[:, None])
                    else:
                        decay = jnp.broadcast_to(1.0 - lr[None, :], (T, g.stop - g.start))
                else:
                    decay = None
                u0 = Rg @ Wg  # (T, Cg)
                if decay is not None:
                    cp = _excl_cumprod(decay, axis=0)  # (T+1, Cg)
                    rho_u = u0 * cp[:T]
                else:
                    rho_u = u0
                if decay is None and K.ndim == 3 and (nu is None or nu.ndim == 1):
                    u_g, e_g = _solve_block_shared(
                        rho_u,
                        dblk if dblk.shape[2] == 1 else dblk[:, :, sl],
                        None if plant is None else (Gam, xp[:, sl]),
                        K,
                        mu_g,
                        nu,
                        h,
                        sub,
                    )
                else:
                    u_g, e_g = _solve_block(rho_u, b[:, :, sl], K, mu_g, nu, decay, h, sub)
                # weight update: W ← (Π a) W + Σ_s (Π_{m>s} a_m) μ ν_s e_s F_s
                gsc = mu_g[:, None, :] * e_g  # (P, T, Cg)
                if nu is not None:
                    gsc = gsc * (nu[None, :, None] if nu.ndim == 1 else nu[None])
                if decay is not None:
                    gsc = gsc * _rev_excl_cumprod(decay)[None]
                us.append(u_g)
                es.append(e_g)
                Wn.append((FTg, gsc, None if decay is None else cp[T][None]))
            u = jnp.concatenate(us, axis=-1) if len(us) > 1 else us[0]
            e = jnp.concatenate(es, axis=-1) if len(es) > 1 else es[0]
            if plant is not None:
                xp_new = _thin_matmul(AT, xp) + Phi.T @ u
            else:
                xp_new = xp
            # divergence: contained per configuration. A non-finite weight or plant state at
            # the block start makes every drive / error of that configuration non-finite
            # (inf·0 = NaN), so checking the errors catches all three. The configuration is
            # frozen at this block's start state (a select fused into the weight update) and
            # adapts no more (μ = 0 from now on); configurations never mix, so nothing spreads.
            bad_e = ~jnp.all(jnp.isfinite(e), axis=0)  # (T, C)
            newly = (~dead) & jnp.any(bad_e, axis=0)
            first = jnp.min(jnp.where(bad_e, np.arange(T, dtype=np.int32)[:, None], T - 1), axis=0)
            dead_at = jnp.where(newly, k0 + first.astype(jnp.int32), dead_at)
            dead = dead | newly
            Ws_out = []
            for gi, g in enumerate(groups):
                FTg, gsc, scale = Wn[gi]
                # a dead configuration keeps its weights: its update is zeroed on the small
                # (P·T, C) gradient (W + F·0 = W, W·1 = W exactly) — no select pass over (L, C)
                dead_g = dead[g.start : g.stop]
                gsc = jnp.where(dead_g[None, None], 0.0, gsc)
                upd = FTg @ gsc.reshape(P * T, -1)  # (Lg, Cg)
                if scale is None:
                    w_new = Ws[gi] + upd
                else:
                    w_new = Ws[gi] * jnp.where(dead_g[None], 1.0, scale) + upd
                if n_active is not None:
                    w_new = w_new * tapmask  # W is masked already: unchanged when dead
                Ws_out.append(w_new)
            Ws_out = tuple(Ws_out)
            xp_out = jnp.where(dead[None], xp, xp_new)
            kk = k0 + jnp.arange(T, dtype=jnp.int32)
            nanmask = dead[None, :] & (kk[:, None] >= dead_at[None, :])  # (T, C)
            nan = jnp.asarray(jnp.nan, dt)
            e_out = jnp.where(nanmask[None], nan, e)
            u_out = jnp.where(nanmask, nan, u)
            y_out = jnp.where(nanmask[None], nan, jnp.broadcast_to(dblk, e.shape) - e)
            err_blk, aux = aux_fn(e_out, u_out, y_out, dblk, dead)
            if accumulate is None:
                return (Ws_out, xp_out, dead, dead_at, acc), err_blk
            acc = accumulate(acc, k0, err_blk, aux)
            return (Ws_out, xp_out, dead, dead_at, acc), None

        return body

    T = block
    nb, tail = divmod(n, T)
    carry = (W_init, xp0, dead0, dead_at0, acc0)
    traces = []
    if nb > 0:
        carry, ys = lax.scan(make_block(T), carry, jnp.arange(nb, dtype=jnp.int32) * T)
        if accumulate is None:
            traces.append(jnp.moveaxis(ys, 0, 1).reshape((Cn, nb * T) + ys.shape[3:]))
    if tail > 0:
        carry, y_tail = make_block(tail)(carry, jnp.asarray(nb * T, jnp.int32))
        if accumulate is None:
            traces.append(y_tail)
    Ws, _, dead, dead_at, acc = carry
    W = jnp.concatenate([jnp.pad(w.T, ((0, 0), (0, L - w.shape[0]))) for w in Ws], axis=0)
    # the last update can overflow without a non-finite error: flag it (once, at the end)
    late = (~dead) & ~jnp.all(jnp.isfinite(W), axis=1)
    dead_at = jnp.where(late, n - 1, dead_at)
    dead = dead | late
    if accumulate is None:
        acc = jnp.concatenate(traces, axis=1) if len(traces) > 1 else traces[0]
    return W, acc, KernelInfo(dead, dead_at)
