"""The multi-channel Wiener floor and warm start of a MIMO FIR controller (numpy float64).

A controller matrix W of FIR filters ``(n_act, n_ref, N)`` turns the references r_r (mixes of
the desired responses, :func:`qcar_jax.common.channels.reference_mix`) into the drives
``u_i = Σ_r w_ir ∗ r_r`` of a plant with paths h_oi (output o, input i). Held fixed, it leaves
on output o the error

    e_o,k = d_o,k−Δ − Σ_{i,r} (w_ir ∗ g_oir)_k,       g_oir = h_oi ∗ r_r,

linear in the N·n_act·n_ref weights. The floor is the least-squares W of that length and delay
over a window ``[start, stop)``:

    W* = argmin_W Σ_o c_o Σ_{k∈window} e_o,k²

over the chosen error channels o with channel weights c_o (default 1/P̄_o, P̄_o the mean square
of d_o,Δ over the window: every channel's *relative* error counts alike). Regression rows use
the true history before the window (zeros before sample 0), as :mod:`qcar_jax.common.wiener`.
With the **true** plant (:func:`plant_regressors`, the state-space model) it is the floor no
fixed controller of that size beats; with the **identified** models (:func:`fir_regressors`) over
the whole record it is the warm start ``init: wiener`` (:func:`warm_start`), computed off-line
before adaptation, as the quarter car's :mod:`qcar_jax.common.warmstart`.

The block normal equations ``(Σ_o c_o X_oᵀX_o) θ = Σ_o c_o X_oᵀ t_o`` are built exactly: block
(a, b) of the Gram (a = (i, r), b = (i', r'), each N × N) has its first row from an FFT
cross-correlation and the rest from the shift recursion
``G[j, l] = G[j−1, l−1] + x_{start−j} y_{start−l} − x_{stop−j} y_{stop−l}`` (x = g_oa,
y = g_ob, summed over o with c_o). Solved by a Cholesky factor with the least diagonal loading
that succeeds, then refined against the exact Gram (as :class:`qcar_jax.common.wiener.Floors`).
Unknown ordering: θ = W.reshape(-1) (actuator, reference, tap).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import scipy.fft
import scipy.linalg
import scipy.signal

from qcar_jax.common import channels
from qcar_jax.common.wiener import REFINEMENT_STEPS, loaded_cholesky

__all__ = [
    "MultiFloor",
    "block_cross",
    "block_gram",
    "controller_output",
    "delayed",
    "fir_regressors",
    "floor",
    "plant_regressors",
    "solve_controller",
    "warm_start",
]


def delayed(d: np.ndarray, delay: int) -> np.ndarray:
    """``d`` delayed by ``delay`` samples along axis 0 (zeros first)."""
    d = np.asarray(d, float)
    out = np.zeros_like(d)
    out[delay:] = d[: d.shape[0] - delay]
    return out


def fir_regressors(paths: np.ndarray, r: np.ndarray) -> np.ndarray:
    """``g (n, n_out, n_act, n_ref)``: g_oir = h_oi ∗ r_r for FIR ``paths (n_out, n_act, L)``
    (newest tap first; identified models, or a long true impulse response) and references
    ``r (n, n_ref)``; causal, zeros before sample 0."""
    h = np.asarray(paths, float)
    r = np.asarray(r, float)
    if h.ndim != 3 or r.ndim != 2:
        raise ValueError(f"need paths (n_out, n_act, L) and r (n, n_ref), got {h.shape} and {r.shape}")
    n, L = r.shape[0], h.shape[2]
    nfft = scipy.fft.next_fast_len(n + L - 1, real=True)
    R = scipy.fft.rfft(r, nfft, axis=0)  # (nf, n_ref)
    g = np.empty((n, h.shape[0], h.shape[1], r.shape[1]))
    for o in range(h.shape[0]):
        H = scipy.fft.rfft(h[o], nfft, axis=1)  # (n_act, nf)
        g[:, o] = scipy.fft.irfft(H.T[:, :, None] * R[:, None, :], nfft, axis=0)[:n]
    return g


def plant_regressors(mats, r: np.ndarray, dac_delay: int = 0) -> np.ndarray:
    """``g (n, n_out, n_act, n_ref)`` through the true discrete plant ``mats = (A, B, C, D)``:
    output o's response to reference r_r played on input i alone, ``dac_delay`` samples late
    (zero initial state)."""
    A, B, C, D = (np.asarray(m, float) for m in mats)
    r = np.asarray(r, float)
    n, n_ref = r.shape
    n_act = B.shape[1]
    rin = delayed(r, int(dac_delay))
    # all (input, reference) pairs at once: state (n_x, n_act · n_ref), input (n_act, n_act · n_ref)
    K = n_act * n_ref
    sel = np.repeat(np.eye(n_act), n_ref, axis=1)  # column (i, r) drives input i
    x = np.zeros((A.shape[0], K))
    g = np.empty((n, C.shape[0], K))
    for k in range(n):
        uk = sel * np.tile(rin[k], n_act)[None, :]
        g[k] = C @ x + D @ uk
        x = A @ x + B @ uk
    return g.reshape(n, C.shape[0], n_act, n_ref)


def _flat(g: np.ndarray) -> np.ndarray:
    """``(n, n_out, K)`` with K = n_act · n_ref (the unknowns' block order)."""
    return g.reshape(g.shape[0], g.shape[1], -1)


def _padded(x: np.ndarray, lo: int, hi: int) -> np.ndarray:
    """``x[lo:hi]`` along axis 0 with zeros for negative indices."""
    if lo >= 0:
        return x[lo:hi]
    return np.concatenate([np.zeros((-lo,) + x.shape[1:]), x[:hi]], axis=0)


def block_gram(g: np.ndarray, n_taps: int, start: int, stop: int, weights) -> np.ndarray:
    """Exact ``Σ_o c_o Σ_{k=start}^{stop−1} X_o,k X_o,kᵀ`` ``(K·N, K·N)``: ``g (n, n_out, K)``
    (or ``(n, n_out, n_act, n_ref)``), X_o,k = [g_o,a,k … g_o,a,k−N+1 for each a], ``weights``
    c ``(n_out,)``."""
    g = _flat(np.asarray(g, float)) if np.ndim(g) == 4 else np.asarray(g, float)
    c = np.asarray(weights, float)
    N = int(n_taps)
    K = g.shape[2]
    M = stop - start
    nfft = scipy.fft.next_fast_len(M + N - 1, real=True)
    # first row of every block: B0[a, b, l] = Σ_o c_o Σ_k g[k, o, a] g[k − l, o, b]
    xs = scipy.fft.rfft(g[start:stop] * c[None, :, None], nfft, axis=0)
    ys = scipy.fft.rfft(_padded(g, start - N + 1, stop), nfft, axis=0)
    B0 = np.empty((K, K, N))
    for a in range(K):
        cc = scipy.fft.irfft(np.einsum("fo,fob->fb", np.conj(xs[:, :, a]), ys), nfft, axis=0)  # cc[τ] = Σ_k x_k y_(k+τ)
        B0[a] = cc[N - 1 :: -1][:N].T  # lag l ↔ τ = N − 1 − l
    G = np.empty((K, N, K, N))
    G[:, 0, :, :] = B0
    G[:, :, :, 0] = B0.transpose(1, 2, 0)  # G[a, j, b, 0] = B0[b, a, j]
    if N > 1:
        head = _padded(g, start - N + 1, start)[::-1]  # head[j − 1] = g[start − j]
        tail = _padded(g, stop - N + 1, stop)[::-1]  # tail[j − 1] = g[stop − j]
        hc, tc = head * c[None, :, None], tail * c[None, :, None]
        for j in range(1, N):
            corr = np.einsum("oa,lob->abl", hc[j - 1], head) - np.einsum("oa,lob->abl", tc[j - 1], tail)
            G[:, j, :, 1:] = G[:, j - 1, :, :-1] + corr
    return G.reshape(K * N, K * N)


def block_cross(g: np.ndarray, t: np.ndarray, n_taps: int, start: int, stop: int, weights) -> np.ndarray:
    """``Σ_o c_o Σ_{k=start}^{stop−1} t_o,k X_o,k`` ``(K·N,)`` for targets ``t (n, n_out)``."""
    g = _flat(np.asarray(g, float)) if np.ndim(g) == 4 else np.asarray(g, float)
    t = np.asarray(t, float)
    c = np.asarray(weights, float)
    N = int(n_taps)
    M = stop - start
    nfft = scipy.fft.next_fast_len(M + N - 1, real=True)
    ts = scipy.fft.rfft(t[start:stop] * c[None, :], nfft, axis=0)
    ys = scipy.fft.rfft(_padded(g, start - N + 1, stop), nfft, axis=0)
    cc = scipy.fft.irfft(np.einsum("fo,fob->fb", np.conj(ts), ys), nfft, axis=0)
    return cc[N - 1 :: -1][:N].T.reshape(-1)  # (K, N) → θ order


def controller_output(W: np.ndarray, g: np.ndarray) -> np.ndarray:
    """``y (n, n_out)``: Σ_{i,r} w_ir ∗ g_oir for ``W (n_act, n_ref, N)``, ``g (n, n_out, n_act, n_ref)``."""
    W = np.asarray(W, float)
    g = np.asarray(g, float)
    n, N = g.shape[0], W.shape[-1]
    nfft = scipy.fft.next_fast_len(n + N - 1, real=True)
    Wf = scipy.fft.rfft(W, nfft, axis=-1)  # (n_act, n_ref, nf)
    out = np.empty((n, g.shape[1]))
    for o in range(g.shape[1]):
        Gf = scipy.fft.rfft(g[:, o], nfft, axis=0)  # (nf, n_act, n_ref)
        out[:, o] = scipy.fft.irfft(np.einsum("fir,irf->f", Gf, Wf), nfft)[:n]
    return out


def solve_controller(g: np.ndarray, targets: np.ndarray, n_taps: int, start: int, stop: int, weights) -> np.ndarray:
    """The least-squares W ``(n_act, n_ref, N)`` over ``[start, stop)`` for regressors
    ``g (n, n_out, n_act, n_ref)``, targets ``(n, n_out)`` (the delayed desired responses) and
    channel weights ``(n_out,)`` (≥ 0; a zero drops that channel)."""
    g = np.asarray(g, float)
    c = np.asarray(weights, float)
    keep = np.flatnonzero(c > 0)
    gk, tk, ck = g[:, keep], np.asarray(targets, float)[:, keep], c[keep]
    G = block_gram(gk, n_taps, start, stop, ck)
    p = block_cross(_flat(gk), tk, n_taps, start, stop, ck)
    factor = loaded_cholesky(G)
    theta = scipy.linalg.cho_solve(factor, p, check_finite=False)
    for _ in range(REFINEMENT_STEPS):
        theta = theta + scipy.linalg.cho_solve(factor, p - G @ theta, check_finite=False)
    return theta.reshape(g.shape[2], g.shape[3], int(n_taps))


class MultiFloor(NamedTuple):
    """A fixed multi-channel controller and what it leaves.

    ``weights (n_act, n_ref, N)`` [m/s per G]; ``error (n, n_out)`` e_o = d_o,·−Δ − (controller
    through the plant) over the record [G]; ``rms_error_pct (n_out,)`` and ``db_reduction
    (n_out,)`` (−20·log10(pct/100)) over the window ``[start, stop)``; ``names`` the channels;
    ``error_channels`` the indices that were fitted (the others are reported, not fitted).
    """

    weights: np.ndarray
    error: np.ndarray
    rms_error_pct: np.ndarray
    db_reduction: np.ndarray
    start: int
    stop: int
    names: tuple
    error_channels: tuple

    def as_dict(self, prefix: str = "floor_rms_error_pct") -> dict[str, float]:
        """``{f"{prefix}_{name}": pct}`` per channel."""
        return {f"{prefix}_{n}": float(v) for n, v in zip(self.names, self.rms_error_pct)}


def _setup(desired, n_taps, delay, reference, error_channels, names, window):
    d = np.asarray(desired, float)
    if d.ndim != 2 or d.shape[0] < 2 or not np.all(np.isfinite(d)):
        raise ValueError(f"desired must be a finite (n >= 2, n_out) array, got shape {d.shape}")
    names = channels.default_names(d.shape[1]) if names is None else tuple(names)
    if len(names) != d.shape[1]:
        raise ValueError(f"names: {len(names)} names for {d.shape[1]} desired columns")
    n_taps, delay = int(n_taps), int(delay)
    if n_taps < 1 or not 0 <= delay < d.shape[0]:
        raise ValueError(f"need n_taps >= 1 and 0 <= delay < {d.shape[0]}, got {n_taps}, {delay}")
    n = d.shape[0]
    start = 0 if window is None else max(0, n - int(window))
    mix = channels.reference_mix(reference, names)
    err = channels.select("all" if error_channels is None else error_channels, names, "error_channels")
    return d, names, n_taps, delay, start, mix, err


def _weights(t, start, err, channel_weights):
    n_out = t.shape[1]
    c = np.zeros(n_out)
    if channel_weights is None:
        p = np.mean(t[start:, list(err)] ** 2, axis=0)
        c[list(err)] = 1.0 / np.maximum(p, np.finfo(float).tiny)
    else:
        cw = np.broadcast_to(np.asarray(channel_weights, float), (n_out,))
        if not np.all(np.isfinite(cw)) or np.any(cw < 0):
            raise ValueError(f"channel_weights must be {n_out} finite numbers >= 0, got {channel_weights!r}")
        c[list(err)] = cw[list(err)]
        if not np.any(c > 0):
            raise ValueError("channel_weights: at least one error channel needs a weight > 0")
    return c


def floor(desired, n_taps: int, delay: int, *, plant=None, paths=None, reference="unsprung", error_channels=None,
          channel_weights=None, window: int | None = None, dac_delay: int = 0, names=None) -> MultiFloor:
    """The multi-channel Wiener floor: the least-squares controller of ``n_taps`` and ``delay``
    on the last ``window`` samples (None: all) and its error per channel.

    Args:
      desired: ``(n, n_out)`` desired responses [G] (the full car: :data:`FULL_CAR_OUTPUTS` order).
      plant: the true discrete plant ``(A, B, C, D)`` (with ``dac_delay`` samples in front of it), or
      paths: FIR paths ``(n_out, n_act, L)`` (identified models; ``dac_delay`` then ignored: the
        models hold whatever delay they saw) — exactly one of the two.
      reference: a channel selection or mixing matrix (:func:`qcar_jax.common.channels.reference_mix`).
      error_channels: the channels fitted (a selection; None: all).
      channel_weights: c_o ``(n_out,)`` (default 1/P̄_o over the window).
      names: the channel names (default :func:`qcar_jax.common.channels.default_names`).
    """
    if (plant is None) == (paths is None):
        raise ValueError("give exactly one of plant (A, B, C, D) or paths (n_out, n_act, L)")
    d, names, n_taps, delay, start, mix, err = _setup(desired, n_taps, delay, reference, error_channels, names, window)
    r = d @ mix
    g = plant_regressors(plant, r, dac_delay) if paths is None else fir_regressors(paths, r)
    if g.shape[1] != d.shape[1]:
        raise ValueError(f"the plant has {g.shape[1]} outputs, desired {d.shape[1]} columns")
    t = delayed(d, delay)
    c = _weights(t, start, err, channel_weights)
    n = d.shape[0]
    W = solve_controller(g, t, n_taps, start, n, c)
    e = t - controller_output(W, g)
    pct = 100.0 * np.sqrt(np.mean(e[start:] ** 2, axis=0) / np.mean(t[start:] ** 2, axis=0))
    return MultiFloor(W, e, pct, -20.0 * np.log10(pct / 100.0), start, n, names, err)


def warm_start(models, desired, n_taps: int, delay: int, *, reference="unsprung", error_channels=None,
               channel_weights=None, window: int | None = None, names=None) -> np.ndarray:
    """W₀ ``(n_act, n_ref, N)`` for ``init: wiener``: the floor's controller on the identified
    ``models (n_out, n_act, L)`` over the desired record (its last ``window`` samples; None:
    all), computed before adaptation (no rig time)."""
    return floor(desired, n_taps, delay, paths=models, reference=reference, error_channels=error_channels,
                 channel_weights=channel_weights, window=window, names=names).weights
