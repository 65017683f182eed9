"""Per-sample multi-channel Filtered-X LMS in plain numpy: the full car's hot path (issue #19).

The equations of :mod:`qcar_jax.fxlms_multi` (a ``lax.scan``), one sample at a time, split in
two so the commands leave as early as possible:

* :func:`drives` (:func:`command`: the same with the drive limit, allocating) — push the
  references r_k ``(n_ref,)``; drives ``u_i,k = Σ_r W_irᵀ R_r,k`` [m/s] (:func:`clip_drive`:
  each clipped to ±``drive_limit_i``);
* :func:`adapt` — filtered references ``f_o,i,r,k = (ĥ_oi ∗ r_r)_k`` of the error channels o
  (from a ring of r), errors ``e_o,k = d_o,k−Δ − y_o,k`` on every measured channel, and
  ``W_ir ← (1 − leakage·Σ_o μ_o,k) W_ir + Σ_{o∈E} μ_o,k ε_o,k F_o,i,r,k`` with ``ε = e``
  (``fxlms``) or the modified error
  ``ε_o = d_o,k−Δ − (y_o,k − Σ_i (ĥ_oi ∗ u_i)_k) − Σ_{i,r} W_irᵀ F_o,i,r,k`` (``modified``).

As on the quarter-car rig (:mod:`qcar_jax.rig.fxlms`), ``y_k`` read at tick k answers the
commands up to k−1 and the models include that one-sample delay: the rig is
:func:`qcar_jax.fxlms_multi.control` with ``dac_delay=1`` on the plant without it.

One numpy call per stage and no allocation per sample (every result goes to a preallocated
buffer with ``out=``; the per-position windows are views made once):

* references: ONE doubled ring ``(2P, n_ref)``, P = max(N, L), written once per sample at ``p``
  and ``p + P`` (a single broadcast copy into the (2, n_ref) view of both rows); its newest N
  rows, flattened, are the controller's regressor, its newest L rows the model filter's input;
* drives ``u = R (N·n_ref) @ W (N·n_ref, n_act)`` — one matmul;
* filtered references ``f (n_ref, n_act·n_e) = R_Lᵀ (n_ref, L) @ Ĥ (L, n_act·n_e)`` — one matmul,
  then one broadcast copy into both rows of the doubled regressor ring
  ``(n_e, 2N, n_ref·n_act)`` (error channel first, so the window ``F (n_e, N·n_ref·n_act)`` is a
  strided matrix of long contiguous rows);
* ``modified``: the drive ring ``(2P, n_act)`` (one copy), the model prediction
  ``Ĥ_p (n_e, L·n_act) @ u_win`` and ``F @ W`` — one matmul each;
* the update ``W += (μ ∘ ε) @ F`` — one matmul and one in-place add (leakage: one in-place
  scale by a factor recomputed only when μ or the leakage change).

Weights ``W (N, n_ref, n_act)`` (tap, reference, actuator); :func:`weights_matrix` /
:func:`from_weights_matrix` convert to and from the library's ``(n_act, n_ref, N)``.
"""

from __future__ import annotations

import numpy as np

__all__ = ["VARIANTS", "MultiState", "init", "drives", "clip_drive", "command", "adapt", "weights_matrix",
           "from_weights_matrix"]

VARIANTS = ("fxlms", "modified")


def from_weights_matrix(w) -> np.ndarray:
    """The library's ``(n_act, n_ref, N)`` controller as this module's ``(N, n_ref, n_act)``."""
    return np.ascontiguousarray(np.transpose(np.asarray(w, dtype=float), (2, 1, 0)))


def weights_matrix(w) -> np.ndarray:
    """This module's ``(N, n_ref, n_act)`` weights as the library's ``(n_act, n_ref, N)`` (a copy)."""
    return np.ascontiguousarray(np.transpose(w, (2, 1, 0)))


def _doubled_pairs(ring: np.ndarray, period: int) -> list:
    """For a doubled ring ``(2·period, ...)``: per position p the view of rows p and p + period
    (shape ``(2, ...)``), so one copy writes a sample into both."""
    both = ring.reshape(2, period, *ring.shape[1:])
    return [both[:, p] for p in range(period)]


class MultiState:
    """Controller state, updated in place (the layout: the module docstring).

    ``weights (N, n_ref, n_act)``; ``n_taps``, ``n_ref``, ``n_act``, ``n_err``, ``L``;
    ``error_index (n_e,)`` the error channels' measured-channel indices; ``variant``; ``k``
    samples adapted."""

    __slots__ = ("weights", "error_index", "all_errors", "variant", "n_taps", "n_ref", "n_act", "n_err", "L", "k",
                 "period", "pos", "rpos", "ring", "drive", "reg", "_wmat", "_wflat", "_h", "_hp", "_f", "_f_src",
                 "_ring_pair", "_cmd_win", "_model_win", "_drive_pair", "_drive_win", "_reg_pair", "_reg_win",
                 "_ea", "_pred", "_s", "_eps", "_me", "_g", "_leak_key", "_leak_factor")

    def __init__(self, weights: np.ndarray, models_e: np.ndarray, error_index, variant: str):
        """``weights (N, n_ref, n_act)`` (used in place); ``models_e (n_e, n_act, L)`` ĥ of the
        error channels; ``error_index (n_e,)``; ``variant``."""
        self.weights = weights
        self.n_taps, self.n_ref, self.n_act = n, n_ref, n_act = weights.shape
        n_e, _, L = models_e.shape
        self.n_err, self.L = n_e, L
        self.error_index = np.asarray(error_index, dtype=np.intp)
        self.all_errors = bool(np.array_equal(self.error_index, np.arange(self.error_index.size)))  # e[idx] is e[:n_e]
        self.variant = variant
        self.k = 0
        m = n_ref * n_act
        self._wmat = weights.reshape(n * n_ref, n_act)  # views of the weights
        self._wflat = weights.reshape(-1)
        # models: Ĥ (L, n_act·n_e) for the filtered references, Ĥ_p (n_e, L·n_act) for the prediction
        self._h = np.ascontiguousarray(np.transpose(models_e, (2, 1, 0)).reshape(L, n_act * n_e))
        self._hp = np.ascontiguousarray(np.transpose(models_e, (0, 2, 1)).reshape(n_e, L * n_act))
        # the reference ring (and the drive ring) at pos, period P
        P = self.period = max(n, L)
        self.pos = 0
        self.ring = np.zeros((2 * P, n_ref))
        self._ring_pair = _doubled_pairs(self.ring, P)
        self._cmd_win = [self.ring[p : p + n].reshape(-1) for p in range(P)]  # (N·n_ref,) newest first
        self._model_win = [self.ring[p : p + L].T for p in range(P)]  # (n_ref, L)
        self.drive = np.zeros((2 * P, n_act))
        self._drive_pair = _doubled_pairs(self.drive, P)
        self._drive_win = [self.drive[p : p + L].reshape(-1) for p in range(P)]  # (L·n_act,)
        # the regressor ring at rpos, period N: F (n_e, N·n_ref·n_act), rows of (tap, reference, actuator)
        self.rpos = 0
        self.reg = np.zeros((n_e, 2 * n, m))
        both = self.reg.reshape(n_e, 2, n, m)
        self._reg_pair = [both[:, :, p] for p in range(n)]  # (n_e, 2, m)
        self._reg_win = [np.reshape(self.reg[:, p : p + n], (n_e, n * m), copy=False) for p in range(n)]
        self._f = np.empty((n_ref, n_act * n_e))  # f[r, (i, o)]
        self._f_src = self._f.reshape(m, n_e).T[:, None, :]  # (n_e, 1, n_ref·n_act): f in the ring's order
        # scratch
        self._ea = np.empty(n_e)
        self._pred = np.empty(n_e)
        self._s = np.empty(n_e)
        self._eps = np.empty(n_e)
        self._me = np.empty(n_e)
        self._g = np.empty(n * m)
        self._leak_key = None
        self._leak_factor = 1.0


def init(n_taps: int, models, error_channels, *, n_ref: int, variant: str = "fxlms", w0=None) -> MultiState:
    """Zero tap lines for a controller of ``n_taps`` taps per path.

    Args:
      models: ``(n_meas, n_act, L)`` identified paths ĥ_oi (all measured channels; copied).
      error_channels: the indices of the error channels among the measured ones.
      n_ref: references. variant: ``fxlms | modified``.
      w0: ``(n_act, n_ref, n_taps)`` initial controller (the library's layout) or None (zeros).
    """
    if variant not in VARIANTS:
        raise ValueError(f"control.variant: the multi-channel rig runner supports {', '.join(VARIANTS)}, got {variant!r}")
    n = int(n_taps)
    if n < 1:
        raise ValueError(f"control.n_taps must be >= 1, got {n_taps!r}")
    models = np.asarray(models, dtype=float)
    if models.ndim != 3 or models.shape[2] < 1:
        raise ValueError(f"models must have shape (n_meas, n_act, L), got {models.shape}")
    idx = np.asarray(error_channels, dtype=np.intp)
    if idx.ndim != 1 or idx.size < 1 or np.any(idx < 0) or np.any(idx >= models.shape[0]):
        raise ValueError(f"error channels must be indices in 0..{models.shape[0] - 1}, got {list(np.atleast_1d(idx))}")
    n_act = models.shape[1]
    shape = (n_act, int(n_ref), n)
    w = np.zeros(shape) if w0 is None else np.asarray(w0, dtype=float)
    if w.shape != shape:
        raise ValueError(f"w0 must have shape {shape} (n_act, n_ref, n_taps), got {w.shape}")
    return MultiState(from_weights_matrix(w), np.array(models[idx]), idx, variant)


def drives(state: MultiState, r, out: np.ndarray) -> np.ndarray:
    """Push the references ``r (n_ref,)`` and write the unlimited drives ``u = Σ W R`` ``(n_act,)``
    [m/s] into ``out``; returns ``out``. No allocation."""
    p = state.pos - 1 if state.pos > 0 else state.period - 1
    np.copyto(state._ring_pair[p], r)
    state.pos = p
    return np.matmul(state._cmd_win[p], state._wmat, out=out)


def clip_drive(u: np.ndarray, drive_limit=None):
    """``(u clipped to ±drive_limit (n_act,), clipped (n_act,) bool)`` — ``u`` itself when
    nothing is over the limit (a NaN is not clipped); ``drive_limit`` None: ``(u, None)``."""
    if drive_limit is None:
        return u, None
    clipped = np.abs(u) > drive_limit
    if clipped.any():
        u = np.clip(u, -drive_limit, drive_limit)
    return u, clipped


def command(state: MultiState, r, drive_limit=None):
    """Push the references ``r (n_ref,)`` and compute the drives (a new array; the runner uses
    :func:`drives` into its own buffer).

    Returns ``(u (n_act,) [m/s], clipped (n_act,) bool or None)``: ``u = Σ W R`` clipped to
    ±``drive_limit`` ``(n_act,)`` (None: no limit; ``clipped`` then None)."""
    return clip_drive(drives(state, r, np.empty(state.n_act)), drive_limit)


def _leak_factor(state: MultiState, mu: np.ndarray, leakage: float) -> float:
    """``1 − leakage·Σ_o μ_o``, recomputed only when μ or the leakage change."""
    key = (leakage, mu.tobytes())
    if key != state._leak_key:
        state._leak_key, state._leak_factor = key, 1.0 - leakage * float(np.sum(mu))
    return state._leak_factor


def adapt(state: MultiState, u_applied, y, d_delayed, mu, leakage: float = 0.0, enabled: bool = True,
          out: np.ndarray | None = None) -> np.ndarray:
    """Filter the references, form the errors and update the weights (after :func:`drives`).

    Args:
      u_applied: ``(n_act,)`` the drives sent this sample [m/s].
      y: ``(n_meas,)`` measured accelerations of this sample [G].
      d_delayed: ``(n_meas,)`` desired d_{k−Δ} [G] (0 for k < Δ).
      mu: ``(n_e,)`` raw steps μ_o,k of the error channels.
      leakage: ≥ 0. enabled: False holds the weights (every tap line still advances).
      out: ``(n_meas,)`` where to write the errors (None: a new array).

    Returns ``e = d_{k−Δ} − y`` ``(n_meas,)`` (the reported errors; ``out`` when given)."""
    p = state.pos
    np.matmul(state._model_win[p], state._h, out=state._f)  # f (n_ref, n_act·n_e)
    q = state.rpos - 1 if state.rpos > 0 else state.n_taps - 1
    state.rpos = q
    np.copyto(state._reg_pair[q], state._f_src)  # rows q and q + N of every error channel
    F = state._reg_win[q]  # (n_e, N·n_ref·n_act)
    e = np.subtract(d_delayed, y, out=out)
    ea = e if state.all_errors else np.take(e, state.error_index, out=state._ea, mode="clip")
    modified = state.variant != "fxlms"
    if modified:
        np.copyto(state._drive_pair[p], u_applied)
    if enabled:
        w = state._wflat
        if modified:  # ε = d − (y − ĥ∗u) − WᵀF
            eps = state._eps
            np.add(ea, np.matmul(state._hp, state._drive_win[p], out=state._pred), out=eps)
            ea = np.subtract(eps, np.matmul(F, w, out=state._s), out=eps)
        mu = np.asarray(mu, dtype=float)
        if leakage:
            w *= _leak_factor(state, mu, leakage)
        np.add(w, np.matmul(np.multiply(mu, ea, out=state._me), F, out=state._g), out=w)
    state.k += 1
    return e
