"""Wiener floors for sweep rows (numpy float64), as :func:`qcar_jax.metrics.wiener_bound` /
:func:`qcar_jax.metrics.wiener_control` define them, made cheap for many rows.

The floor of a row is the least-squares optimal *fixed* FIR of the same length (and delay,
for control) on the same data, fitted on the final window — no time-invariant filter of that
length does better there, so a result is stated as a ratio to it:

* identification, path i: ``min_w Σ_{k∈window} (d_i,k − wᵀX_k)²``;
* control, path i (``per_path``, the lower bound of that path's error):
  ``min_w Σ_{k∈window} (d_i,k−Δ − wᵀG_i,k)²`` with ``g_i = P_i ∗ r`` through the *true*
  plant; the *joint* floor minimises ``Σ_i c_i Σ_k e_i,k²`` with the row's raw steps as path
  weights c (the fixed point of eq 23 with exact models).

The window Gram matrix ``Σ_k X_k X_kᵀ`` depends on the regressor and the length only, so it
is cached per (group, length) and reused for every delay and weighting; it is built exactly
(L dot products of the window and a rank-2 recursion) and solved by Cholesky.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import scipy.linalg
import scipy.fft
import scipy.signal

__all__ = ["Floors", "JointSolution", "loaded_cholesky", "single_input_bound"]


def _window_gram(x: np.ndarray, L: int, start: int, stop: int) -> np.ndarray:
    """Exact ``Σ_{k=start}^{stop−1} X_k X_kᵀ``, X_k = [x_k … x_{k−L+1}], x = 0 before 0."""
    xp = np.concatenate([np.zeros(L), x])  # x_m = xp[m + L]
    seg = x[start:stop]
    row = np.array([seg @ xp[start - j + L : stop - j + L] for j in range(L)])
    a = xp[start - 1 - np.arange(L) + L]
    b = xp[stop - 1 - np.arange(L) + L]
    G = np.empty((L, L))
    G[0] = row
    for i in range(1, L):
        G[i, i:] = G[i - 1, i - 1 : -1] + a[i - 1] * a[i - 1 : -1] - b[i - 1] * b[i - 1 : -1]
    iu = np.triu_indices(L, 1)
    G[(iu[1], iu[0])] = G[iu]
    return G


def _window_cross(x: np.ndarray, t: np.ndarray, L: int, start: int, stop: int) -> np.ndarray:
    """``Σ_{k=start}^{stop−1} t_k X_k`` ``(L,)``."""
    xp = np.concatenate([np.zeros(L), x])
    seg = t[start:stop]
    return np.array([seg @ xp[start - j + L : stop - j + L] for j in range(L)])


def loaded_cholesky(G: np.ndarray):
    """Cholesky factor of ``G`` with the smallest diagonal loading (1e-12 … of the mean
    eigenvalue) that succeeds: the window Gram of a band-limited regressor is numerically
    singular."""
    scale = np.trace(G) / G.shape[0] + 1e-300
    for eps in (1e-12, 1e-11, 1e-10, 1e-9, 1e-8, 1e-6):
        try:
            return scipy.linalg.cho_factor(G + np.eye(G.shape[0]) * (eps * scale), check_finite=False)
        except (np.linalg.LinAlgError, ValueError):
            continue
    raise np.linalg.LinAlgError("window Gram matrix is not positive definite")


REFINEMENT_STEPS = 10


def _fir_window(x: np.ndarray, w: np.ndarray, start: int, stop: int) -> np.ndarray:
    """``(w ∗ x)_k`` for k in [start, stop) (causal, zeros before 0)."""
    L = w.shape[0]
    lo = max(0, start - L + 1)
    y = scipy.signal.fftconvolve(x[lo:stop], w)[: stop - lo]
    return y[start - lo :]


def _adjoint_window(x: np.ndarray, r: np.ndarray, L: int, start: int, stop: int) -> np.ndarray:
    """``Σ_{k=start}^{stop−1} r_{k−start} X_k`` ``(L,)`` (the regression matrix transposed times r)."""
    lo = max(0, start - L + 1)
    seg = x[lo:stop]
    # c[j] = Σ_k r_k x_{start+k−j}
    full = scipy.signal.fftconvolve(seg[::-1], r)  # index: (len(seg)-1) - (start+k-j-lo) + k
    base = (seg.shape[0] - 1) - (start - lo)
    j = np.arange(L)
    out = np.zeros(L)
    idx = base + j
    ok = idx < full.shape[0]
    out[ok] = full[idx[ok]]
    return out


class JointSolution(NamedTuple):
    """A joint least-squares controller and what a later re-solve can start from.

    ``weights (L,)``; ``factor``: the loaded Cholesky factor of the normal matrix it was solved
    with (the preconditioner of a re-solve on nearby data); ``iterations``: refinement or
    conjugate-gradient steps taken; ``converged``: a conjugate-gradient re-solve met its tolerance
    (a direct solve: True)."""

    weights: np.ndarray
    factor: tuple
    iterations: int
    converged: bool


class Floors:
    """Floors of one signal group: regressors ``x (n, P)``, targets ``d (n, P)`` (undelayed).

    ``final``: window length at the end. Methods return RMS error % per path over the window.
    """

    def __init__(self, x: np.ndarray, d: np.ndarray, final: int):
        self.x = np.asarray(x, float)
        self.d = np.asarray(d, float)
        n = self.x.shape[0]
        self.stop = n
        self.start = max(0, n - int(final))
        self._gram: dict = {}

    def _target(self, i: int, delay: int) -> np.ndarray:
        d = self.d[:, i]
        if delay == 0:
            return d
        out = np.zeros_like(d)
        out[delay:] = d[: d.shape[0] - delay]
        return out

    def gram(self, i: int, L: int) -> np.ndarray:
        key = (i, L)
        if key not in self._gram:
            self._gram[key] = _window_gram(self.x[:, i], L, self.start, self.stop)
        return self._gram[key]

    def _pct(self, i: int, w: np.ndarray, delay: int) -> float:
        t = self._target(i, delay)[self.start : self.stop]
        y = _fir_window(self.x[:, i], w, self.start, self.stop)
        den = np.sqrt(np.mean(t**2))
        return float(100.0 * np.sqrt(np.mean((t - y) ** 2)) / den) if den > 0 else float("nan")

    def _solve(self, factor, p: np.ndarray, parts: list[tuple[int, float]], delay: int) -> np.ndarray:
        """Least-squares weights from the loaded Cholesky ``factor`` of ``Σ c_i G_i`` and the
        right side ``p``, refined with exact window residuals (loaded normal equations lose the
        weakest directions; the refinement recovers most of them)."""
        w = scipy.linalg.cho_solve(factor, p, check_finite=False)
        L = w.shape[0]
        for _ in range(REFINEMENT_STEPS):
            g = np.zeros(L)
            for i, c in parts:
                t = self._target(i, delay)[self.start : self.stop]
                r = t - _fir_window(self.x[:, i], w, self.start, self.stop)
                g += c * _adjoint_window(self.x[:, i], r, L, self.start, self.stop)
            w = w + scipy.linalg.cho_solve(factor, g, check_finite=False)
        return w

    def _factor(self, i: int, L: int):
        key = ("f", i, L)
        if key not in self._gram:
            self._gram[key] = loaded_cholesky(self.gram(i, L))
        return self._gram[key]

    def per_path(self, L: int, delay: int = 0) -> np.ndarray:
        """Each path's own optimum ``(P,)`` (identification: delay 0)."""
        out = np.empty(self.x.shape[1])
        for i in range(self.x.shape[1]):
            p = _window_cross(self.x[:, i], self._target(i, delay), L, self.start, self.stop)
            out[i] = self._pct(i, self._solve(self._factor(i, L), p, [(i, 1.0)], delay), delay)
        return out

    def joint_weights(self, L: int, delay: int, weights) -> np.ndarray:
        """The one FIR ``(L,)`` for all paths minimising ``Σ_i c_i Σ_{k∈window} (d_i,k−Δ − wᵀX_i,k)²``
        (c = ``weights``, scaled to max 1; a path with c_i = 0 does not count). Solved as the floors
        are (loaded Cholesky + refinement): the weakest directions of a band-limited regressor —
        which LMS never reaches either — stay regularised, so the error is within ~2 % (relative)
        above the exact lstsq floor."""
        return self.joint_solution(L, delay, weights).weights

    def _parts(self, weights) -> list[tuple[int, float]]:
        c = np.asarray(weights, float)
        if c.shape != (self.x.shape[1],) or not np.all(np.isfinite(c)) or np.any(c < 0) or not np.any(c > 0):
            raise ValueError(f"path weights must be {self.x.shape[1]} finite numbers >= 0, one > 0, got {weights!r}")
        c = c / np.max(c)
        return [(i, float(c[i])) for i in range(len(c)) if c[i] > 0]

    def joint_solution(self, L: int, delay: int, weights, *, previous: JointSolution | None = None,
                       rtol: float = 1e-6, max_iter: int = 60) -> JointSolution:
        """:meth:`joint_weights` with what a re-solve needs. With ``previous`` (a solution on nearby
        data: the same L, slowly changed regressors — drift tracking's re-computed controller), no
        new Gram matrix or Cholesky factor is built: preconditioned conjugate gradients on the
        exact window normal equations, from ``previous.weights`` and preconditioned by
        ``previous.factor``, until the residual is ``rtol`` of the right side (or ``max_iter``
        steps; ``converged`` says which). Each step costs two FFT convolutions per path."""
        parts = self._parts(weights)
        if previous is None:
            G = sum(ci * self.gram(i, L) for i, ci in parts)
            p = sum(ci * _window_cross(self.x[:, i], self._target(i, delay), L, self.start, self.stop) for i, ci in parts)
            factor = loaded_cholesky(G)
            return JointSolution(self._solve(factor, p, parts, delay), factor, REFINEMENT_STEPS, True)
        if previous.weights.shape != (L,):
            raise ValueError(f"previous solution has {previous.weights.shape[0]} taps, need {L}")
        return self._pcg(previous, parts, delay, rtol, max_iter)

    def _normal_product(self, v: np.ndarray, parts) -> np.ndarray:
        """``Σ_i c_i X_iᵀ X_i v`` over the window (exact, by FFT convolution)."""
        L = v.shape[0]
        out = np.zeros(L)
        for i, c in parts:
            out += c * _adjoint_window(self.x[:, i], _fir_window(self.x[:, i], v, self.start, self.stop), L, self.start, self.stop)
        return out

    def _pcg(self, previous: JointSolution, parts, delay: int, rtol: float, max_iter: int) -> JointSolution:
        L = previous.weights.shape[0]
        p = np.zeros(L)
        for i, c in parts:
            t = self._target(i, delay)[self.start : self.stop]
            p += c * _adjoint_window(self.x[:, i], t, L, self.start, self.stop)
        w = np.array(previous.weights, float)
        r = p - self._normal_product(w, parts)
        goal = rtol * np.linalg.norm(p)
        z = scipy.linalg.cho_solve(previous.factor, r, check_finite=False)
        s, rz = z.copy(), float(r @ z)
        k = 0
        while k < max_iter and np.linalg.norm(r) > goal:
            q = self._normal_product(s, parts)
            alpha = rz / float(s @ q)
            w += alpha * s
            r -= alpha * q
            z = scipy.linalg.cho_solve(previous.factor, r, check_finite=False)
            rz, rz_old = float(r @ z), rz
            s = z + (rz / rz_old) * s
            k += 1
        return JointSolution(w, previous.factor, k, bool(np.linalg.norm(r) <= goal))

    def joint(self, L: int, delay: int, weights) -> np.ndarray:
        """One FIR for all paths minimising the ``weights``-weighted sum of squared errors ``(P,)``."""
        w = self.joint_weights(L, delay, weights)
        return np.array([self._pct(i, w, delay) for i in range(self.x.shape[1])])


def single_input_bound(h, d, weights) -> np.ndarray:
    """The least RMS error % per path ``(P,)`` that **any** single drive can reach on a 1×P plant.

    ``h (P, L)``: the plant's impulse responses from the one input to each output; ``d (n, P)``:
    the target responses; ``weights (P,)``: path weights c_i ≥ 0 (one > 0). Per frequency bin of
    an FFT of length ≥ n + L (the record and the plant's tail, zero-padded) the drive is the
    weighted least-squares one, ``U = Σ c_i H_i* D_i / Σ c_i |H_i|²``, and the error ``E_i = D_i −
    H_i U``; the result is ``100·sqrt(Σ|E_i|² / Σ|D_i|²)``. The drive is non-causal and of any
    length, so no FIR controller and no TWR drive of the same weighting does better: the error
    that remains is the part of the targets no single input can produce — zero when ``d`` came
    from this plant, and the floor that opens when the plant drifts away from the one the target
    was recorded on (the ratio of the paths' responses changes).
    """
    h = np.asarray(h, float)
    d = np.asarray(d, float)
    c = np.asarray(weights, float)
    if h.ndim != 2 or d.ndim != 2 or d.shape[1] != h.shape[0] or c.shape != (h.shape[0],):
        raise ValueError(f"need h (P, L), d (n, P), weights (P,); got {h.shape}, {d.shape}, {c.shape}")
    if not np.all(np.isfinite(c)) or np.any(c < 0) or not np.any(c > 0):
        raise ValueError(f"path weights must be finite numbers >= 0, one > 0, got {weights!r}")
    nfft = scipy.fft.next_fast_len(d.shape[0] + h.shape[1], real=True)
    H = scipy.fft.rfft(h, nfft, axis=1)
    D = scipy.fft.rfft(d.T, nfft, axis=1)
    den = np.sum(c[:, None] * np.abs(H) ** 2, axis=0)
    num = np.sum(c[:, None] * np.conj(H) * D, axis=0)
    U = np.where(den > 0, num / np.where(den > 0, den, 1.0), 0.0)
    E = D - H * U
    return 100.0 * np.sqrt(np.sum(np.abs(E) ** 2, axis=1) / np.sum(np.abs(D) ** 2, axis=1))
