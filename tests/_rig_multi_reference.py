"""The rig's multi-channel per-sample FxLMS step as it was before the single-call rewrite
(qcar_jax/rig/fxlms_multi.py at 76aa715), kept verbatim as the tests' reference: the new step
must give the same drives, errors and weights to 1e-12 (tests/test_rig_multi.py). Not used by
the package.

The equations of :mod:`qcar_jax.fxlms_multi` (a ``lax.scan``), one sample at a time, split in
two so the commands leave as early as possible:

* :func:`command` — push the references r_k ``(n_ref,)``; drives
  ``u_i,k = Σ_r W_irᵀ R_r,k`` [m/s], each clipped to ±``drive_limit_i``;
* :func:`adapt` — filtered references ``f_o,i,r,k = (ĥ_oi ∗ r_r)_k`` of the error channels o
  (from a ring of r), errors ``e_o,k = d_o,k−Δ − y_o,k`` on every measured channel, and
  ``W_ir ← (1 − leakage·Σ_o μ_o,k) W_ir + Σ_{o∈E} μ_o,k ε_o,k F_o,i,r,k`` with ``ε = e``
  (``fxlms``) or the modified error
  ``ε_o = d_o,k−Δ − (y_o,k − Σ_i (ĥ_oi ∗ u_i)_k) − Σ_{i,r} W_irᵀ F_o,i,r,k`` (``modified``).

As on the quarter-car rig (:mod:`qcar_jax.rig.fxlms`), ``y_k`` read at tick k answers the
commands up to k−1 and the models include that one-sample delay: the rig is
:func:`qcar_jax.fxlms_multi.control` with ``dac_delay=1`` on the plant without it.

Layout (every per-sample product one contiguous BLAS call): weights ``W (N, n_ref, n_act)``
(tap, reference, actuator), the reference ring ``(2N, n_ref)``, the regressor ring
``(2N, n_ref, n_act, n_e)``, the model ring of r ``(2L, n_ref)`` and of the drives
``(2L, n_act)``, each doubled (a sample written at ``p`` and ``p + N``) so the newest N rows are
the view ``buf[p : p + N]``; models ``(L, n_act, n_e)``. :func:`weights_matrix` /
:func:`from_weights_matrix` convert to and from the library's ``(n_act, n_ref, N)``.
"""

from __future__ import annotations

import numpy as np

__all__ = ["VARIANTS", "MultiState", "init", "command", "adapt", "weights_matrix", "from_weights_matrix"]

VARIANTS = ("fxlms", "modified")


def from_weights_matrix(w) -> np.ndarray:
    """The library's ``(n_act, n_ref, N)`` controller as this module's ``(N, n_ref, n_act)``."""
    return np.ascontiguousarray(np.transpose(np.asarray(w, dtype=float), (2, 1, 0)))


def weights_matrix(w) -> np.ndarray:
    """This module's ``(N, n_ref, n_act)`` weights as the library's ``(n_act, n_ref, N)`` (a copy)."""
    return np.ascontiguousarray(np.transpose(w, (2, 1, 0)))


class MultiState:
    """Controller state (updated in place; see the module docstring for the layout).

    ``weights (N, n_ref, n_act)``; ``n_taps``, ``n_ref``, ``n_act``, ``n_err``; ``models
    (L, n_act, n_e)`` ĥ of the error channels; ``error_index (n_e,)`` their measured-channel
    indices; ``variant``; ``k`` samples adapted."""

    __slots__ = ("weights", "ref", "reg", "pos", "mref", "drive", "mpos", "models", "models2", "models_flat", "error_index",
                 "all_errors", "variant", "n_taps", "n_ref", "n_act", "n_err", "L", "k", "_wflat", "_wmat", "_f", "_f3",
                 "_ref_win", "_reg_win", "_mref_win_t", "_drive_win")

    def __init__(self, weights, models, error_index, variant):
        self.weights = weights
        self.n_taps, self.n_ref, self.n_act = weights.shape
        self.models = models
        self.L, _, self.n_err = models.shape
        self.models2 = models.reshape(self.L, self.n_act * self.n_err)  # (L, n_act·n_e) for ĥ ∗ r
        self.error_index = np.asarray(error_index, dtype=np.intp)
        self.all_errors = bool(np.array_equal(self.error_index, np.arange(self.error_index.size)))  # e[idx] is e[:n_e]
        self.models_flat = models.reshape(-1, self.n_err)  # (L·n_act, n_e) for Σ_i ĥ_oi ∗ u_i
        self.variant = variant
        n, L = self.n_taps, self.L
        self.ref = np.zeros((2 * n, self.n_ref))
        self.reg = np.zeros((2 * n, self.n_ref, self.n_act, self.n_err))
        self.pos = 0
        self.mref = np.zeros((2 * L, self.n_ref))
        self.drive = np.zeros((2 * L, self.n_act))
        self.mpos = 0
        self.k = 0
        self._wflat = weights.reshape(-1)  # (N·n_ref·n_act,) view
        self._wmat = weights.reshape(-1, self.n_act)  # (N·n_ref, n_act) view
        self._f = np.empty((self.n_ref, self.n_act * self.n_err))
        self._f3 = self._f.reshape(self.n_ref, self.n_act, self.n_err)
        # the newest-N (newest-L) windows of every ring position, as ready views (no slicing per sample)
        self._ref_win = [self.ref[p : p + n].reshape(-1) for p in range(n)]
        self._reg_win = [self.reg[p : p + n].reshape(-1, self.n_err) for p in range(n)]
        self._mref_win_t = [self.mref[q : q + L].T for q in range(L)]
        self._drive_win = [self.drive[q : q + L].reshape(-1) for q in range(L)]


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
    m_e = np.ascontiguousarray(np.transpose(models[idx], (2, 1, 0)))  # (L, n_act, n_e)
    shape = (n_act, int(n_ref), n)
    w = np.zeros(shape) if w0 is None else np.asarray(w0, dtype=float)
    if w.shape != shape:
        raise ValueError(f"w0 must have shape {shape} (n_act, n_ref, n_taps), got {w.shape}")
    return MultiState(from_weights_matrix(w), m_e, idx, variant)


def command(state: MultiState, r, drive_limit=None):
    """Push the references ``r (n_ref,)`` and compute the drives.

    Returns ``(u (n_act,) [m/s], clipped (n_act,) bool or None)``: ``u = Σ W R`` clipped to
    ±``drive_limit`` ``(n_act,)`` (None: no limit; ``clipped`` then None)."""
    n, L = state.n_taps, state.L
    p = state.pos - 1 if state.pos > 0 else n - 1
    ref = state.ref
    ref[p] = r
    ref[p + n] = r
    q = state.mpos - 1 if state.mpos > 0 else L - 1
    mref = state.mref
    mref[q] = r
    mref[q + L] = r
    state.pos, state.mpos = p, q
    u = state._ref_win[p] @ state._wmat
    if drive_limit is None:
        return u, None
    clipped = np.abs(u) > drive_limit
    if clipped.any():
        u = np.clip(u, -drive_limit, drive_limit)
    return u, clipped


def adapt(state: MultiState, u_applied, y, d_delayed, mu, leakage: float = 0.0, enabled: bool = True) -> np.ndarray:
    """Filter the references, form the errors and update the weights (after :func:`command`).

    Args:
      u_applied: ``(n_act,)`` the drives sent this sample [m/s].
      y: ``(n_meas,)`` measured accelerations of this sample [G].
      d_delayed: ``(n_meas,)`` desired d_{k−Δ} [G] (0 for k < Δ).
      mu: ``(n_e,)`` raw steps μ_o,k of the error channels.
      leakage: ≥ 0. enabled: False holds the weights (every tap line still advances).

    Returns ``e = d_{k−Δ} − y`` ``(n_meas,)`` (the reported errors)."""
    n, L = state.n_taps, state.L
    p, q = state.pos, state.mpos
    np.matmul(state._mref_win_t[q], state.models2, out=state._f)  # f (n_ref, n_act·n_e)
    f = state._f3
    reg = state.reg
    reg[p] = f
    reg[p + n] = f
    F = state._reg_win[p]  # (N·n_ref·n_act, n_e)
    e = np.subtract(d_delayed, y)
    ea = e if state.all_errors else e[state.error_index]
    if state.variant != "fxlms":
        drive = state.drive
        drive[q] = u_applied
        drive[q + L] = u_applied
        pred = state._drive_win[q] @ state.models_flat  # Σ_i ĥ_oi ∗ u_i
        ea = ea + pred - state._wflat @ F  # d − (y − ĥ∗u) − WᵀF
    if enabled:
        w = state._wflat
        if leakage:
            w *= 1.0 - leakage * float(np.sum(mu))
        w += F @ (mu * ea)
    state.k += 1
    return e
