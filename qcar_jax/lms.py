"""LMS / NLMS identification of an FIR model (thesis §4.1–4.3, eq 21), as a ``lax.scan``.

Conventions (eq 21, the thesis' Fig 5-4):

* tap vector ``X_k = [x_k, x_{k-1}, …, x_{k-L+1}]`` (newest first), zeros before the start;
* a-priori output and error ``y_k = W_kᵀX_k``, ``e_k = d_k − y_k``;
* update ``W_{k+1} = (1 − μ_k·leakage) W_k + μ_k e_k X_k`` with ``μ_k = μ`` (LMS) or
  ``μ_k = μ / (eps + X_kᵀX_k)`` (NLMS, ``normalized=True``; the normalised step enters both
  the leak and the gradient term).

Unit-free step sizes: ``μ = μ_n / (L · P)`` with ``P`` the mean square of the LMS input
sequence (:func:`qcar_jax.spec.stepsize.raw_step` / ``normalized_step``, the one conversion
of the package). Since L·P = tr R ≥ λ_max,
LMS converges in the mean for ``μ_n < 2`` and in mean square for ``μ_n < 2/3`` (white-input
theory); useful values are 0.001 … 0.5. NLMS steps are unit-free already (0 < μ < 2).

Pieces (gymnax/optax style, so a sweep can wrap them with its own accumulators and ``vmap``
over μ, leakage, seeds): :func:`init` builds an :class:`LMSState`, :func:`make_params` an
:class:`LMSParams` (every field may be traced), :func:`step` advances one sample,
:func:`run` scans :func:`step` over a block with state in → state out, so block by block
equals one shot. :func:`identify` / :func:`identify_plant` are the one-call forms.
``n_taps`` is static; a traced ``n_active ≤ n_taps`` masks the taps beyond it, which gives
exactly the result of an ``n_active``-tap filter (zero-padded to ``n_taps``).
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp

from qcar_jax.spec import stepsize
from qcar_jax.checks import (
    check_n_active,
    check_n_taps,
    check_nonnegative,
    check_positive,
    float_dtype,
    tap_mask,
)

from qcar_jax.types import PathPair, PathSignals, PathWeights, Scalar, Signal, Weights

__all__ = [
    "LMSResult",
    "LMSState",
    "LMSParams",
    "LMSStepOutput",
    "init",
    "make_params",
    "step",
    "run",
    "identify",
    "identify_plant",
]




# --------------------------------------------------------------------------- pieces
class LMSState(NamedTuple):
    """Adaptive-filter state: ``weights (n_taps,)`` W_k and ``taps (n_taps,)`` = X_{k−1}
    (:mod:`qcar_jax.lms_multi`'s too, with its multi-input shapes)."""

    weights: Weights
    taps: Weights


class LMSParams(NamedTuple):
    """Per-run constants; every field may be a traced value (vmap over them).

    ``mu`` raw step; ``leakage`` ≥ 0; ``eps`` NLMS regulariser; ``normalized`` bool (NLMS);
    ``mask`` ``(n_taps,)`` active-tap mask (see :func:`tap_mask`). :mod:`qcar_jax.lms_multi`'s
    too (``mu`` ``(n_outputs, n_inputs)`` there).
    """

    mu: Scalar
    leakage: Scalar
    eps: Scalar
    normalized: Scalar
    mask: Weights


class LMSStepOutput(NamedTuple):
    """Per-sample outputs: a-priori filter ``output`` y_k and ``error`` e_k = d_k − y_k
    (``(n_outputs,)`` each in :mod:`qcar_jax.lms_multi`)."""

    output: Scalar
    error: Scalar


def init(n_taps: int, dtype=jnp.float32, w0: Weights | None = None) -> LMSState:
    """Zero tap line; weights ``w0 (n_taps,)`` or zeros."""
    n_taps = check_n_taps(n_taps)
    w = jnp.zeros((n_taps,), dtype) if w0 is None else jnp.asarray(w0, dtype)
    if w.shape != (n_taps,):
        raise ValueError(f"w0 must have shape ({n_taps},), got {w.shape}")
    return LMSState(weights=w, taps=jnp.zeros((n_taps,), dtype))


def make_params(
    mu, n_taps: int, *, normalized=False, eps=1e-6, leakage=0.0, n_active=None, dtype=jnp.float32
) -> LMSParams:
    """Bundle the run constants (cast to ``dtype``); see :class:`LMSParams`."""
    return LMSParams(
        mu=jnp.asarray(mu, dtype),
        leakage=jnp.asarray(leakage, dtype),
        eps=jnp.asarray(eps, dtype),
        normalized=jnp.asarray(normalized, bool),
        mask=tap_mask(n_taps, n_active, dtype),
    )


def step(state: LMSState, inputs: tuple[Scalar, Scalar], params: LMSParams) -> tuple[LMSState, LMSStepOutput]:
    """One sample of eq 21.

    Args:
      state: :class:`LMSState` (W_k, X_{k−1}).
      inputs: ``(x_k, d_k)`` scalars: filter input and desired output.
      params: :class:`LMSParams`.

    Returns ``(LMSState(W_{k+1}, X_k), LMSStepOutput(y_k, e_k))``.
    """
    x_k, d_k = inputs
    taps = jnp.concatenate([x_k[None].astype(state.taps.dtype), state.taps[:-1]])
    X = taps * params.mask
    y = jnp.dot(state.weights, X)
    e = d_k - y
    mu_k = jnp.where(params.normalized, params.mu / (params.eps + jnp.dot(X, X)), params.mu)
    w = (1.0 - mu_k * params.leakage) * state.weights + (mu_k * e) * X
    return LMSState(weights=w * params.mask, taps=taps), LMSStepOutput(output=y, error=e)


def run(state: LMSState, x: Signal, d: Signal, params: LMSParams) -> tuple[LMSState, LMSStepOutput]:
    """Scan :func:`step` over a block ``x (n,)``, ``d (n,)``.

    Returns ``(final LMSState, LMSStepOutput(output (n,), error (n,)))``.
    """
    dtype = state.weights.dtype
    return jax.lax.scan(
        lambda s, xd: step(s, xd, params), state, (jnp.asarray(x, dtype), jnp.asarray(d, dtype))
    )


# --------------------------------------------------------------------------- one-call forms
class LMSResult(NamedTuple):
    """Result of :func:`identify` (shapes for one path; :func:`identify_plant` adds a
    leading/trailing path axis of 2, ordered [sprung, unsprung]).

    Attributes:
      weights: final weights W_n ``(n_taps,)`` [``(2, n_taps)``].
      error: a-priori errors e_k ``(n,)`` [``(n, 2)``], units of d.
      output: filter outputs y_k ``(n,)`` [``(n, 2)``].
      mu: raw step as given [``(2,)``].
      mu_normalized: ``μ · n_taps · input_power`` (LMS); for NLMS the NLMS step itself
        (μ/(eps+XᵀX) ≈ μ/(L·P), so the NLMS step already is unit-free).
      input_power: mean square of x over the run [``(2,)``, equal entries].

    :func:`qcar_jax.lms_multi.identify`'s result too, with its shapes (weights ``(n_outputs,
    n_inputs, n_taps)``, error / output ``(n, n_outputs)``, mu ``(n_outputs, n_inputs)``,
    input_power ``(n_inputs,)``).
    """

    weights: jax.Array
    error: jax.Array
    output: jax.Array
    mu: jax.Array
    mu_normalized: jax.Array
    input_power: jax.Array

    @property
    def diverged(self):
        """Divergence flag(s) (see :func:`qcar_jax.metrics.diverged`): non-finite values,
        or error power over the last 10 000 samples above the desired signal's power."""
        from qcar_jax import metrics

        return metrics.diverged(self.error, self.error + self.output)


def _validate_signals(x, d, d_ndim: int, d_name: str):
    x = jnp.asarray(x)
    d = jnp.asarray(d)
    if x.ndim != 1:
        raise ValueError(f"x must be 1-D (n,), got shape {x.shape}")
    want = "(n,)" if d_ndim == 1 else "(n, 2)"
    if d.ndim != d_ndim or (d_ndim == 2 and d.shape[1] != 2):
        raise ValueError(f"{d_name} must have shape {want}, got {d.shape}")
    if d.shape[0] != x.shape[0]:
        raise ValueError(
            f"x and {d_name} must have the same length, got {x.shape[0]} and {d.shape[0]}"
        )
    if x.shape[0] < 1:
        raise ValueError("x must contain at least one sample")
    return x, d


@functools.partial(jax.jit, static_argnames=("n_taps", "dtype"))
def _identify_core(x, d, mu, leakage, w0, eps, normalized, n_active, n_taps, dtype):
    params = make_params(
        mu, n_taps, normalized=normalized, eps=eps, leakage=leakage, n_active=n_active, dtype=dtype
    )
    w_init = jnp.zeros((n_taps,), dtype) if w0 is None else jnp.asarray(w0, dtype) * params.mask
    state = LMSState(weights=w_init, taps=jnp.zeros((n_taps,), dtype))
    final, out = run(state, x, d, params)
    power = jnp.mean(x.astype(dtype) ** 2)
    mu_n = stepsize.normalized_step(params.mu, n_taps, power, nlms=params.normalized)
    return LMSResult(final.weights, out.error, out.output, params.mu, mu_n, power)


def identify(
    x: Signal, d: Signal, mu: Scalar, n_taps: int, *, normalized=False, eps=1e-6, leakage=0.0,
    w0: Weights | None = None, n_active=None,
) -> LMSResult:
    """Identify an FIR model of ``x → d`` by LMS (eq 21) or NLMS.

    Args:
      x: ``(n,)`` filter input (e.g. road velocity excitation, m/s).
      d: ``(n,)`` desired output (e.g. measured acceleration, G).
      mu: raw step (> 0), may be traced; from μ_n: :func:`qcar_jax.spec.stepsize.raw_step`.
      n_taps: filter length L (static int ≥ 1).
      normalized: NLMS (μ divided by eps + X_kᵀX_k).
      eps: NLMS regulariser (> 0).
      leakage: leak coefficient (≥ 0): W ← (1 − μ·leakage) W + ….
      w0: ``(n_taps,)`` initial weights (zeros by default).
      n_active: number of active taps (≤ n_taps, may be traced); taps beyond are held at 0.

    Returns :class:`LMSResult`. Divergence (huge μ) is reported by ``result.diverged``,
    never raised. Jit/vmap/grad-able in ``x, d, mu, leakage, eps, w0, n_active``.
    """
    n_taps = check_n_taps(n_taps)
    x, d = _validate_signals(x, d, 1, "d")
    check_positive("mu", mu)
    check_nonnegative("leakage", leakage)
    check_positive("eps", eps)
    if n_active is not None:
        check_n_active(n_active, n_taps)
    if w0 is not None and jnp.shape(w0) != (n_taps,):
        raise ValueError(f"w0 must have shape ({n_taps},), got {jnp.shape(w0)}")
    dtype = float_dtype(x, d)
    return _identify_core(x, d, mu, leakage, w0, eps, normalized, n_active, n_taps, dtype)


def identify_plant(
    x: Signal, y: PathSignals, mu: PathPair | Scalar, n_taps: int, *, normalized=False, eps=1e-6,
    leakage=0.0, w0: PathWeights | None = None, n_active=None,
) -> LMSResult:
    """Identify both paths (x → sprung, x → unsprung) at once.

    Args:
      x: ``(n,)`` excitation (road velocity, m/s).
      y: ``(n, 2)`` measured [sprung, unsprung] accelerations (G).
      mu: raw step, scalar or ``(2,)`` [sprung, unsprung].
      leakage: scalar or ``(2,)``. w0: ``(2, n_taps)`` or None. Others as :func:`identify`.

    Returns :class:`LMSResult` with ``weights (2, n_taps)``, ``error``/``output (n, 2)``,
    ``mu``/``mu_normalized``/``input_power`` ``(2,)``.
    """
    n_taps = check_n_taps(n_taps)
    x, y = _validate_signals(x, y, 2, "y")
    if jnp.ndim(mu) not in (0, 1) or (jnp.ndim(mu) == 1 and jnp.shape(mu) != (2,)):
        raise ValueError(
            f"mu must be a scalar or shape (2,) [sprung, unsprung], got shape {jnp.shape(mu)}"
        )
    if jnp.ndim(leakage) not in (0, 1) or (jnp.ndim(leakage) == 1 and jnp.shape(leakage) != (2,)):
        raise ValueError(f"leakage must be a scalar or shape (2,), got shape {jnp.shape(leakage)}")
    check_positive("mu", mu)
    check_nonnegative("leakage", leakage)
    check_positive("eps", eps)
    if n_active is not None:
        check_n_active(n_active, n_taps)
    if w0 is not None and jnp.shape(w0) != (2, n_taps):
        raise ValueError(f"w0 must have shape (2, {n_taps}), got {jnp.shape(w0)}")
    dtype = float_dtype(x, y)
    mu2 = jnp.broadcast_to(jnp.asarray(mu, dtype), (2,))
    leak2 = jnp.broadcast_to(jnp.asarray(leakage, dtype), (2,))
    w02 = jnp.zeros((2, n_taps), dtype) if w0 is None else jnp.asarray(w0, dtype)

    def one(d, m, lk, w):
        return _identify_core(x, d, m, lk, w, eps, normalized, n_active, n_taps, dtype)

    res = jax.vmap(one, in_axes=(1, 0, 0, 0))(y, mu2, leak2, w02)
    return res._replace(error=res.error.T, output=res.output.T)
