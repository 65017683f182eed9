"""Per-sample LMS / NLMS identification in plain numpy (the rig's hot path, eq 21).

Same equations as :mod:`qcar_jax.lms` (which runs them as a ``lax.scan``), one sample at a
time, several output paths sharing one input (the rig identifies input → sprung and
input → unsprung at once):

* tap vector ``X_k = [x_k, x_{k-1}, …, x_{k-L+1}]`` (newest first), zeros before the start;
* ``y_{i,k} = W_{i,k}ᵀ X_k``, ``e_{i,k} = d_{i,k} − y_{i,k}``;
* ``W_{i,k+1} = (1 − μ_{i,k}·leakage_i) W_{i,k} + μ_{i,k} e_{i,k} X_k`` with ``μ_{i,k} = μ_i``
  (LMS) or ``μ_i / (eps + X_kᵀX_k)`` (NLMS).

The tap line is a ring buffer of twice the filter length: each sample is written at ``p`` and
``p + L``, so ``X_k`` is the contiguous view ``buf[p : p + L]`` — a dot product without a
copy. State in → state out: :func:`step` takes an :class:`LMSState` and returns the next one.
For speed the arrays of the state passed in are updated in place (the returned state shares
them); :func:`copy_state` takes a snapshot.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from scipy.linalg import blas as _blas

__all__ = ["LMSState", "init", "step", "run", "copy_state"]


def _rank1_in_place():
    """BLAS ``ger`` updating ``W += outer(c, X)`` in place through ``W.T`` (no temporary), if
    this scipy build does it without a copy; else None (numpy fallback)."""
    w = np.zeros((2, 3))
    out = _blas.dger(1.0, np.ones(3), np.array([1.0, 2.0]), a=w.T, overwrite_a=1)
    return _blas.dger if np.shares_memory(out, w) and w[1, 2] == 2.0 else None


_DGER = _rank1_in_place()


class LMSState(NamedTuple):
    """``weights (n_paths, n_taps)``; ``taps (2·n_taps,)`` doubled ring buffer of the input;
    ``pos`` index of the newest input sample in ``taps`` (``X_k = taps[pos : pos + n_taps]``)."""

    weights: np.ndarray
    taps: np.ndarray
    pos: int


def init(n_taps: int, n_paths: int = 2, w0=None, dtype=np.float64) -> LMSState:
    """Zero tap line; weights ``w0 (n_paths, n_taps)`` (copied) or zeros."""
    if int(n_taps) < 1:
        raise ValueError(f"n_taps must be >= 1, got {n_taps!r}")
    n_taps = int(n_taps)
    if w0 is None:
        w = np.zeros((n_paths, n_taps), dtype)
    else:
        w = np.array(w0, dtype=dtype, copy=True)
        if w.shape == (n_taps,) and n_paths == 1:
            w = w.reshape(1, n_taps)
        if w.shape != (n_paths, n_taps):
            raise ValueError(f"w0 must have shape ({n_paths}, {n_taps}), got {w.shape}")
    return LMSState(weights=w, taps=np.zeros(2 * n_taps, dtype), pos=0)


def copy_state(state: LMSState) -> LMSState:
    return LMSState(state.weights.copy(), state.taps.copy(), state.pos)


def step(state: LMSState, x: float, d, mu, *, normalized: bool = False, eps: float = 1e-6, leakage=0.0, adapt: bool = True):
    """One sample of eq 21 for every path.

    Args:
      state: :class:`LMSState` (consumed: its arrays are updated in place).
      x: input sample x_k (road velocity, m/s).
      d: ``(n_paths,)`` desired outputs d_k (measured accelerations, G).
      mu: ``(n_paths,)`` raw steps (or a scalar).
      normalized: NLMS. eps: NLMS regulariser. leakage: scalar or ``(n_paths,)``.
      adapt: False holds the weights (the tap line still advances).

    Returns ``(state_{k+1}, y_k (n_paths,), e_k (n_paths,))``.
    """
    w, taps, pos = state
    n = w.shape[1]
    p = pos - 1 if pos > 0 else n - 1
    taps[p] = x
    taps[p + n] = x
    X = taps[p : p + n]
    y = w @ X
    e = np.asarray(d, dtype=w.dtype) - y
    if adapt:
        m = np.asarray(mu, dtype=w.dtype)
        if normalized:
            m = m / (eps + X @ X)
        if np.any(leakage):
            shrink = 1.0 - m * np.asarray(leakage, dtype=w.dtype)
            w *= np.reshape(shrink, (-1, 1)) if np.ndim(shrink) else shrink
        c = m * e
        if _DGER is not None and w.dtype == np.float64 and c.shape == (w.shape[0],):
            _DGER(1.0, X, c, a=w.T, overwrite_a=1)
        else:
            w += np.multiply.outer(c, X)
    return tuple.__new__(LMSState, (w, taps, p)), y, e


def run(x, d, mu, n_taps: int, *, normalized: bool = False, eps: float = 1e-6, leakage=0.0, w0=None, state=None):
    """Loop :func:`step` over a block (offline use, tests).

    Args: ``x (n,)``; ``d (n, n_paths)``; others as :func:`step`; ``state`` to continue a run.

    Returns ``(state, y (n, n_paths), e (n, n_paths))``.
    """
    x = np.asarray(x, dtype=float)
    d = np.asarray(d, dtype=float)
    if d.ndim == 1:
        d = d[:, None]
    if x.ndim != 1 or d.shape[0] != x.shape[0]:
        raise ValueError(f"x must be (n,) and d (n, n_paths) of the same length, got {x.shape}, {d.shape}")
    if state is None:
        state = init(n_taps, d.shape[1], w0)
    y = np.empty_like(d)
    e = np.empty_like(d)
    for k in range(x.shape[0]):
        state, y[k], e[k] = step(state, x[k], d[k], mu, normalized=normalized, eps=eps, leakage=leakage)
    return state, y, e
