"""Exact block reformulation of the multi-channel (full car) LMS and FxLMS recursions.

Both kernels of this module are the sample-by-sample definitions of :mod:`qcar_jax.lms_multi`
and :mod:`qcar_jax.fxlms_multi` (variant ``fxlms``), reassociated per block of T samples:
inside a block the weights are the block-start weights plus the block's own rank-1 updates,
so every in-block output is a GEMM against the block-start weights plus a Gram-matrix
correction for the earlier samples of the same block:

  multi-input LMS, per output o and configuration c (the paths i share the output's error):
      e_o,t = d_o,t − Σ_i cp_oi(t) W_oi,k0ᵀX_i,t − Σ_{s<t} Σ_i G_oi(t, s) μ_oi ν_s K_i[t, s] e_o,s,
      K_i[t, s] = X_i,sᵀX_i,t   (T×T per input, shared by every output and configuration);

  multi-channel FxLMS, per configuration (the drives u_i and all outputs are coupled):
      u_i,t = a^t W_i,k0ᵀR_t + Σ_{s<t} a^{t−1−s} Σ_{o∈E} μ_o K_io[t, s] e_o,s,
      e_o,t = b_o,t − Σ_{m≤t} Σ_i h_oi[t−m] u_i,m,
      K_io[t, s] = Σ_r F_o,i,r,sᵀR_r,t  (shared), h the plant's impulse response, b the
      delayed desired minus the free response of the block-start plant state.

(a, cp, G: the leakage decays; ν the NLMS scale.) The in-block triangular systems are solved
exactly by forward substitution over the block's samples, vectorised over outputs and
configurations; the weights then take one GEMM. Nothing is approximated.

Internal layout: configurations last, so every large product is a GEMM against a shared
tap matrix. Divergence is contained per configuration as in :mod:`qcar_jax.kernels._block`.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from qcar_jax.kernels._block import KernelInfo, PlantMatrices

__all__ = ["run_fxlms_multi_blocks", "run_lms_multi_blocks"]

HI = lax.Precision.HIGHEST


def _lagged(window: jax.Array, n_taps: int, T: int) -> jax.Array:
    """``out[..., j, s] = window[..., s − j + n_taps − 1]``: the block's tap vectors (newest
    first) as columns, from a window of ``T + n_taps − 1`` samples ending at the block's end."""
    idx = np.arange(T)[None, :] - np.arange(n_taps)[:, None] + n_taps - 1  # (L, T)
    return window[..., idx]


def _block_spans(n: int, T: int) -> list[tuple[int, int]]:
    """``(block length, number of blocks)`` pairs covering n samples: full blocks, then a tail."""
    nb, tail = divmod(n, T)
    return [(t, k) for t, k in ((T, nb), (tail, 1)) if k > 0 and t > 0]


def _scan_blocks(make_block, carry, n: int, T: int, accumulate):
    """Run ``make_block(T)`` over the full blocks (a ``lax.scan``), then the tail block; the
    per-block outputs concatenated along the sample axis when ``accumulate`` is None."""
    traces = []
    k = 0
    for t_len, count in _block_spans(n, T):
        starts = k + jnp.arange(count, dtype=jnp.int32) * t_len
        carry, ys = lax.scan(make_block(t_len), carry, starts)
        if accumulate is None:
            traces.append(jnp.moveaxis(ys, 0, 1).reshape((ys.shape[1], count * t_len) + ys.shape[3:]))
        k += count * t_len
    out = None
    if accumulate is None:
        out = jnp.concatenate(traces, axis=1) if len(traces) > 1 else traces[0]
    return carry, out


def _dead_update(dead, dead_at, e_blk, k0, T):
    """Configurations whose block errors ``e_blk (T, P, C)`` are non-finite: the updated
    ``dead``, ``dead_at`` and ``(T, C)`` mask of the samples to report as NaN."""
    bad = ~jnp.all(jnp.isfinite(e_blk), axis=1)  # (T, C)
    newly = (~dead) & jnp.any(bad, axis=0)
    first = jnp.min(jnp.where(bad, np.arange(T, dtype=np.int32)[:, None], T - 1), axis=0)
    dead_at = jnp.where(newly, k0 + first.astype(jnp.int32), dead_at)
    dead = dead | newly
    kk = k0 + jnp.arange(T, dtype=jnp.int32)
    nanmask = dead[None, :] & (kk[:, None] >= dead_at[None, :])
    return dead, dead_at, nanmask


def _late_divergence(W_flat, dead, dead_at, n):
    """The last update can overflow without a non-finite error: flag it once at the end."""
    late = (~dead) & ~jnp.all(jnp.isfinite(W_flat), axis=0)
    return dead | late, jnp.where(late, n - 1, dead_at)


def _delayed_block(dsrc, delay, k0, T):
    """Desired block ``(T, P, C)`` (per-configuration ``delay``) or ``(T, P, 1)`` (shared,
    already shifted)."""
    if delay is None:
        return lax.dynamic_slice_in_dim(dsrc, k0, T, axis=0)[:, :, None]
    n = dsrc.shape[0]
    ii = k0 + jnp.arange(T)[:, None] - delay[None, :]  # (T, C)
    return jnp.where((ii >= 0)[:, None, :], jnp.moveaxis(dsrc[jnp.clip(ii, 0, n - 1)], -1, 1), 0.0)


# ----------------------------------------------------------------------------- LMS


def _decay_tables(a: jax.Array):
    """For per-sample decays ``a (T, Z)``: ``cp (T+1, Z)`` = Π_{m<t} a_m and
    ``G (T+1, T, Z)`` = Π_{m=s+1}^{t−1} a_m for s < t (0 for s ≥ t), by successive products
    (the recursion's own order of multiplication)."""
    T = a.shape[0]

    def step(carry, t):
        cp, g = carry
        g_next = g * a[t][None] + jnp.where((jnp.arange(T) == t)[:, None], 1.0, 0.0).astype(a.dtype)
        return (cp * a[t], g_next), (cp, g)

    init = (jnp.ones(a.shape[1:], a.dtype), jnp.zeros((T,) + a.shape[1:], a.dtype))
    (cpT, gT), (cps, gs) = lax.scan(step, init, jnp.arange(T))
    return jnp.concatenate([cps, cpT[None]]), jnp.concatenate([gs, gT[None]])


def _forward_substitution(b: jax.Array, Kmix: jax.Array) -> jax.Array:
    """``e_t = b_t − Σ_{s<t} Kmix[t, s] e_s`` for ``b (T, Z)``, ``Kmix (T, T, Z)``."""
    T = b.shape[0]

    def step(t, e):
        et = b[t] - jnp.sum(Kmix[t] * e, axis=0)
        return e.at[t].set(et)

    return lax.fori_loop(0, T, step, jnp.zeros_like(b), unroll=True)


def run_lms_multi_blocks(x, d, mu, leakage, eps, w0, acc0, *, n_taps, block, nlms, accumulate, aux_fn):
    """Multi-input LMS / NLMS over the whole signal, block by block.

    ``x (n, n_in)``, ``d (n, n_out)``, ``mu (C, n_out, n_in)`` raw steps, ``leakage (C,)`` or
    None, ``w0 (C, n_out, n_in, L)`` or None. ``aux_fn(e (T, n_out, C), y (T, n_out, C), dblk
    (T, n_out), dead (C,)) -> (error_block, aux)``. Returns (weights ``(C, n_out, n_in, L)``,
    acc or traces, KernelInfo).
    """
    n, n_in = x.shape
    n_out = d.shape[1]
    C = mu.shape[0]
    L = n_taps
    dt = x.dtype
    Z = n_out * C
    x_pad = jnp.concatenate([jnp.zeros((n_in, L - 1), dt), x.T], axis=1)  # (n_in, L−1+n)
    mu_i = jnp.transpose(mu, (2, 1, 0)).reshape(n_in, Z)  # [i, (o, c)]
    leak_z = None if leakage is None else jnp.broadcast_to(leakage[None, :], (n_out, C)).reshape(Z)
    if w0 is None:
        W0 = jnp.zeros((n_in * L, Z), dt)
    else:
        W0 = jnp.transpose(jnp.asarray(w0, dt), (2, 3, 1, 0)).reshape(n_in * L, Z)  # [(i, j), (o, c)]
    carry0 = (W0, jnp.zeros((C,), bool), jnp.full((C,), -1, jnp.int32), acc0)

    def make_block(T):
        def body(carry, k0):
            W, dead, dead_at, acc = carry
            wx = lax.dynamic_slice_in_dim(x_pad, k0, T + L - 1, axis=1)
            XT = _lagged(wx, L, T)  # (n_in, L, T): X_i,s[j]
            K = jnp.einsum("ijt,ijs->its", XT, XT, precision=HI)  # K_i[t, s] = X_i,sᵀX_i,t
            nu = 1.0 / (eps + jnp.einsum("itt->t", K)) if nlms else jnp.ones((T,), dt)
            live_z = jnp.broadcast_to((~dead)[None, :], (n_out, C)).reshape(Z).astype(dt)
            mu_z = mu_i * live_z[None]  # (n_in, Z)
            dblk = lax.dynamic_slice_in_dim(d, k0, T, axis=0)  # (T, n_out)
            d_z = jnp.broadcast_to(dblk[:, :, None], (T, n_out, C)).reshape(T, Z)
            tri = np.tril(np.ones((T, T)), -1).astype(bool)
            XTf = XT.reshape(n_in * L, T)
            if leak_z is None:
                y0 = jnp.matmul(XTf.T, W, precision=HI)  # (T, Z)
                Kmix = jnp.einsum("its,iz->tsz", K, mu_z, precision=HI) * nu[None, :, None]
            else:
                a = 1.0 - (mu_z[None] * nu[:, None, None]) * (leak_z * live_z)[None, None]  # (T, n_in, Z)
                cp, G = _decay_tables(a.reshape(T, n_in * Z))
                cp = cp.reshape(T + 1, n_in, Z)
                G = G.reshape(T + 1, T, n_in, Z)
                y0_i = jnp.einsum("ijt,ijz->tiz", XT, W.reshape(n_in, L, Z), precision=HI)
                y0 = jnp.sum(cp[:T] * y0_i, axis=1)
                Kmix = jnp.einsum("its,tsiz->tsz", K, G[:T] * mu_z[None, None], precision=HI) * nu[None, :, None]
            Kmix = jnp.where(tri[:, :, None], Kmix, 0.0)
            e = _forward_substitution(d_z - y0, Kmix)  # (T, Z)
            e3 = e.reshape(T, n_out, C)
            dead, dead_at, nanmask = _dead_update(dead, dead_at, e3, k0, T)
            dead_z = jnp.broadcast_to(dead[None, :], (n_out, C)).reshape(Z)
            ge = jnp.where(dead_z[None], 0.0, e * nu[:, None])  # (T, Z)
            if leak_z is None:
                upd = jnp.matmul(XTf, ge, precision=HI).reshape(n_in, L, Z) * mu_z[:, None, :]
                W_new = W + upd.reshape(n_in * L, Z)
            else:
                q = G[T] * mu_z[None] * ge[:, None, :]  # (T_s, n_in, Z)
                upd = jnp.einsum("ijs,siz->ijz", XT, q, precision=HI)
                scale = jnp.where(dead_z[None], 1.0, cp[T])  # (n_in, Z)
                W_new = (W.reshape(n_in, L, Z) * scale[:, None, :] + upd).reshape(n_in * L, Z)
            nan = jnp.asarray(jnp.nan, dt)
            e_out = jnp.where(nanmask[:, None, :], nan, e3)
            y_out = jnp.where(nanmask[:, None, :], nan, dblk[:, :, None] - e3)
            err_blk, aux = aux_fn(e_out, y_out, dblk, dead)
            if accumulate is None:
                return (W_new, dead, dead_at, acc), err_blk
            return (W_new, dead, dead_at, accumulate(acc, k0, err_blk, aux)), None

        return body

    (W, dead, dead_at, acc), traces = _scan_blocks(make_block, carry0, n, block, accumulate)
    Wc = jnp.transpose(W.reshape(n_in, L, n_out, C), (3, 2, 0, 1))  # (C, n_out, n_in, L)
    dead, dead_at = _late_divergence(Wc.reshape(C, -1).T, dead, dead_at, n)
    return Wc, (traces if accumulate is None else acc), KernelInfo(dead, dead_at)


# ----------------------------------------------------------------------------- FxLMS


def _plant_tables(pm: PlantMatrices, T: int):
    """``H (T, T, n_out, n_act)`` = h[t − m] (t ≥ m, else 0; h[0] = D, h[l] = C A^{l−1} B),
    ``Gam (T, n_out, ns)`` = C A^t, ``AT`` = A^T and ``Phi (ns, T·n_act)`` = [A^{T−1−s} B]_s."""
    A, B, Cm, D = pm
    ns, n_act = B.shape
    _, pows = lax.scan(lambda M, _: (A @ M, M), jnp.eye(ns, dtype=A.dtype), None, length=T + 1)
    Gam = jnp.einsum("on,tnm->tom", Cm, pows[:T], precision=HI)
    AB = jnp.einsum("tnm,mi->tni", pows[:T], B, precision=HI)  # A^t B
    h = jnp.concatenate([D[None], jnp.einsum("on,tni->toi", Cm, AB[: T - 1], precision=HI)], axis=0)
    lag = np.arange(T)[:, None] - np.arange(T)[None, :]
    H = jnp.where((lag >= 0)[:, :, None, None], h[np.maximum(lag, 0)], 0.0)
    Phi = jnp.transpose(AB[::-1], (1, 0, 2)).reshape(ns, T * n_act)  # column (s, i)
    return H, Gam, pows[T], Phi


def run_fxlms_multi_blocks(r, f, dsrc, delay, mu, leak_rate, pm, w0, acc0, *, n_taps, error_index, block,
                           accumulate, aux_fn):
    """Multi-channel FxLMS (variant ``fxlms``, dac_delay 0, no drive limit), block by block.

    ``r (n, n_ref)`` references; ``f (n_act, n_ref, n_e, n)`` filtered references of the error
    channels; ``dsrc (n, n_out)`` desired (already delayed when ``delay`` is None, else
    ``delay (C,)``); ``mu (C, n_e)``; ``leak_rate (C,)`` (a = 1 − leak_rate) or None;
    ``w0 (C, n_act, n_ref, N)`` or None. ``aux_fn(e, u, y, dblk, dead)`` with ``e, y, dblk
    (T, n_out, C)``, ``u (T, n_act, C)``. Returns (weights ``(C, n_act, n_ref, N)``, acc or
    traces, KernelInfo).
    """
    n, n_ref = r.shape
    n_act, _, n_e, _ = f.shape
    n_out = dsrc.shape[1]
    C = mu.shape[0]
    N = n_taps
    dt = r.dtype
    ns = pm.A.shape[0]
    eidx = np.asarray(error_index)
    r_pad = jnp.concatenate([jnp.zeros((n_ref, N - 1), dt), r.T], axis=1)
    f_pad = jnp.concatenate([jnp.zeros(f.shape[:3] + (N - 1,), dt), f], axis=3)
    mu_t = mu.T  # (n_e, C)
    if w0 is None:
        W0 = jnp.zeros((n_act, n_ref * N, C), dt)
    else:
        W0 = jnp.transpose(jnp.asarray(w0, dt), (1, 2, 3, 0)).reshape(n_act, n_ref * N, C)
    carry0 = (W0, jnp.zeros((ns, C), dt), jnp.zeros((C,), bool), jnp.full((C,), -1, jnp.int32), acc0)

    def make_block(T):
        H, Gam, AT, Phi = _plant_tables(pm, T)
        Hf = H.reshape(T, T, n_out, n_act)
        tri = np.tril(np.ones((T, T)), -1).astype(bool)

        def body(carry, k0):
            W, xp, dead, dead_at, acc = carry
            wr = lax.dynamic_slice_in_dim(r_pad, k0, T + N - 1, axis=1)
            wf = lax.dynamic_slice_in_dim(f_pad, k0, T + N - 1, axis=3)
            RT = _lagged(wr, N, T)  # (n_ref, N, T)
            Rm = jnp.transpose(RT, (2, 0, 1)).reshape(T, n_ref * N)  # R_t
            FT = jnp.moveaxis(_lagged(wf, N, T), 2, 3).reshape(n_act, n_ref * N, n_e * T)  # [i, (r,j), (o,s)]
            K = jnp.einsum("tk,ikz->itz", Rm, FT, precision=HI).reshape(n_act, T, n_e, T)
            K = jnp.where(tri[None, :, None, :], K, 0.0)  # [i, t, o, s], s < t
            live = (~dead).astype(dt)
            mu_e = mu_t * live[None]  # (n_e, C)
            if leak_rate is None:
                pw = None
            else:
                a = 1.0 - leak_rate * live
                pw = jnp.concatenate([jnp.ones((1, C), dt), jnp.cumprod(jnp.broadcast_to(a, (T, C)), axis=0)])
            u0 = jnp.einsum("tk,ikc->tic", Rm, W, precision=HI)  # (T, n_act, C)
            if pw is not None:
                u0 = u0 * pw[:T, None, :]
            dblk = _delayed_block(dsrc, delay, k0, T)  # (T, n_out, C|1)
            yfree = jnp.einsum("ton,nc->toc", Gam, xp, precision=HI)
            b = dblk - yfree  # (T, n_out, C)

            def step(t, bufs):
                U, E, Gr = bufs
                g = Gr if pw is None else Gr * pw[jnp.clip(t - 1 - jnp.arange(T), 0, T)][None]
                u_t = u0[t] + jnp.einsum("ios,osc->ic", K[:, t], g, precision=HI)
                U = U.at[t].set(u_t)
                e_t = b[t] - jnp.einsum("moi,mic->oc", Hf[t], U, precision=HI)
                E = E.at[t].set(e_t)
                Gr = Gr.at[:, t].set(mu_e * e_t[eidx])
                return U, E, Gr

            zeros = (jnp.zeros((T, n_act, C), dt), jnp.zeros((T, n_out, C), dt), jnp.zeros((n_e, T, C), dt))
            U, E, Gr = lax.fori_loop(0, T, step, zeros, unroll=True)  # unrolled: ~1.8x faster at T = 32 (fewer, fused ops)
            dead, dead_at, nanmask = _dead_update(dead, dead_at, E, k0, T)
            xp_new = jnp.matmul(AT, xp, precision=HI) + jnp.matmul(Phi, U.reshape(T * n_act, C), precision=HI)
            g = Gr if pw is None else Gr * pw[T - 1 - np.arange(T)][None]
            g = jnp.where(dead[None, None], 0.0, g).reshape(n_e * T, C)
            upd = jnp.einsum("ikz,zc->ikc", FT, g, precision=HI)
            if pw is None:
                W_new = W + upd
            else:
                W_new = W * jnp.where(dead, 1.0, pw[T])[None, None] + upd
            xp_out = jnp.where(dead[None], xp, xp_new)
            nan = jnp.asarray(jnp.nan, dt)
            m3 = nanmask[:, None, :]
            e_out = jnp.where(m3, nan, E)
            u_out = jnp.where(m3, nan, U)
            y_out = jnp.where(m3, nan, jnp.broadcast_to(dblk, E.shape) - E)
            err_blk, aux = aux_fn(e_out, u_out, y_out, jnp.broadcast_to(dblk, E.shape), dead)
            if accumulate is None:
                return (W_new, xp_out, dead, dead_at, acc), err_blk
            return (W_new, xp_out, dead, dead_at, accumulate(acc, k0, err_blk, aux)), None

        return body

    (W, _, dead, dead_at, acc), traces = _scan_blocks(make_block, carry0, n, block, accumulate)
    Wc = jnp.moveaxis(W.reshape(n_act, n_ref, N, C), -1, 0)
    dead, dead_at = _late_divergence(Wc.reshape(C, -1).T, dead, dead_at, n)
    return Wc, (traces if accumulate is None else acc), KernelInfo(dead, dead_at)
