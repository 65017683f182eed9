"""Matmul-speed exact multi-input LMS / NLMS identification (the full car's 8 × 4 paths) over
many configurations.

Equal to running :func:`qcar_jax.lms_multi.identify` once per configuration (same u, d):
X_i,k newest first (zeros before the start), y_o,k = Σ_i W_oi,kᵀX_i,k, e_o,k = d_o,k − y_o,k,
W_oi,k+1 = (1 − μ_oi,k·leakage) W_oi,k + μ_oi,k e_o,k X_i,k with μ_oi,k = μ_oi (LMS) or
μ_oi / (eps + Σ_j X_j,kᵀX_j,k) (NLMS) — computed block by block with matmuls
(:mod:`qcar_jax.kernels._multi_block`).
"""

from __future__ import annotations

import functools
from collections.abc import Callable

import jax
import jax.numpy as jnp

from qcar_jax.kernels import _args, _devices
from qcar_jax.kernels._multi_block import run_lms_multi_blocks

__all__ = ["lms_multi_sweep"]


@functools.partial(jax.jit, static_argnames=("n_taps", "block", "normalized", "accumulate"))
def _lms_multi_core(u, d, mu, leakage, eps, w0, acc0, *, n_taps, block, normalized, accumulate):
    def aux_fn(e, y, dblk, dead):
        return jnp.transpose(e, (2, 0, 1)), {"output": jnp.transpose(y, (2, 0, 1)), "desired": dblk, "diverged": dead}

    return run_lms_multi_blocks(u, d, mu, leakage, eps, w0, acc0, n_taps=n_taps, block=block, nlms=normalized,
                                accumulate=accumulate, aux_fn=aux_fn)


def _steps(mu, n_out: int, n_in: int):
    """Raw steps as ``(C, n_out, n_in)`` from ``(C,)``, ``(C, n_out)`` or ``(C, n_out, n_in)``."""
    mu = jnp.asarray(mu)
    if mu.ndim == 1:
        mu = mu[:, None, None]
    elif mu.ndim == 2:
        mu = mu[:, :, None]
    if mu.ndim != 3 or mu.shape[0] < 1 or mu.shape[1] not in (1, n_out) or mu.shape[2] not in (1, n_in):
        raise ValueError(
            f"mu must have shape (C,), (C, {n_out}) or (C, {n_out}, {n_in}) (raw steps per configuration"
            f"[, output[, input]]), got {jnp.shape(mu)}"
        )
    return jnp.broadcast_to(mu, (mu.shape[0], n_out, n_in))


def lms_multi_sweep(
    u,
    d,
    mu,
    n_taps: int,
    *,
    leakage=0.0,
    normalized: bool = False,
    eps: float = 1e-6,
    block: int = 32,
    accumulate: Callable | None = None,
    acc0=None,
    w0=None,
    return_info: bool = False,
    devices=None,
):
    """Multi-input LMS / NLMS identification of ``u → d`` for C configurations at once, exactly.

    Args:
      u: ``(n, n_in)`` excitation (pan velocities, m/s), shared by all configurations.
      d: ``(n, n_out)`` measured responses (accelerations, G), shared.
      mu: raw steps ≥ 0, ``(C,)``, ``(C, n_out)`` or ``(C, n_out, n_in)`` (per path; from μ_n:
        :func:`qcar_jax.lms_multi.raw_steps`); 0: that path does not adapt.
      n_taps: L per path (static int ≥ 1).
      leakage: scalar or ``(C,)`` ≥ 0: W_oi ← (1 − μ_oi,k·leakage) W_oi + … (as :mod:`qcar_jax.lms_multi`).
      normalized: NLMS (μ divided by eps + the whole regressor's energy Σ_j X_jᵀX_j).
      eps: NLMS regulariser (> 0).
      block: samples per block T (static); any n works (a last, shorter block is exact).
      accumulate: ``acc = accumulate(acc, k0, error_block (C, T, n_out), aux)`` once per block,
        ``aux = {"output": (C, T, n_out), "desired": (T, n_out), "diverged": (C,) bool}``; a
        stable (hashable) object (a static argument). None: keep the error traces.
      acc0: initial accumulator (required with ``accumulate``).
      w0: ``(C, n_out, n_in, n_taps)`` initial weights (zeros by default).
      return_info: also return a :class:`~qcar_jax.kernels.KernelInfo`.
      devices: None (all local devices, at least 16 configurations each), an int or a sequence
        of :class:`jax.Device` (as :func:`~qcar_jax.kernels.fxlms_sweep`).

    Returns:
      ``(weights (C, n_out, n_in, n_taps), acc)`` — ``acc`` the accumulator or the error traces
      ``(C, n, n_out)`` — plus ``KernelInfo`` when ``return_info``. Divergence is contained per
      configuration (weights frozen at the last finite block start, errors NaN from the first
      non-finite sample), as :func:`~qcar_jax.kernels.lms_sweep`.
    """
    n_taps, block, _ = _args.check_sweep_options(n_taps, block, 1, accumulate, acc0)
    u = _args.check_signal("u", u, "(n, n_inputs)", 2)
    d = _args.check_signal("d", d, "(n, n_outputs)", 2)
    if u.shape[0] != d.shape[0]:
        raise ValueError(f"u and d must have the same length, got {u.shape[0]} and {d.shape[0]}")
    n_in, n_out = u.shape[1], d.shape[1]
    mu = _steps(mu, n_out, n_in)
    _args.check_nonneg("mu", mu)
    _args.check_nonneg("leakage", leakage)
    _args.check_nonneg("eps", eps, positive=True)
    C = mu.shape[0]
    if w0 is not None and jnp.shape(w0) != (C, n_out, n_in, n_taps):
        raise ValueError(f"w0 must have shape ({C}, {n_out}, {n_in}, {n_taps}), got {jnp.shape(w0)}")
    dtype = jnp.promote_types(jnp.result_type(u, d, mu), jnp.float32)
    devs = _devices.resolve(devices, C, u, d, mu, leakage, w0, acc0=acc0 if accumulate is not None else None)
    if len(devs) > 1:

        def part(sl, dev):
            return lms_multi_sweep(
                _devices.put(u, dev), _devices.put(d, dev), _devices.take(mu, sl, dev), n_taps,
                leakage=_devices.take(jnp.asarray(leakage), sl, dev), normalized=normalized, eps=eps, block=block,
                accumulate=accumulate, acc0=_devices.take(acc0, sl, dev), w0=_devices.take(w0, sl, dev),
                return_info=True, devices=[dev],
            )

        return _args.returned(*_devices.run_split(part, devs, C), return_info)
    mu = mu.astype(dtype)
    leak = None if _args.leak_is_zero(leakage) else _args.per_config("leakage", leakage, C, dtype)
    W, acc, info = _lms_multi_core(
        u.astype(dtype), d.astype(dtype), mu, leak, jnp.asarray(eps, dtype),
        None if w0 is None else jnp.asarray(w0, dtype), acc0,
        n_taps=n_taps, block=block, normalized=bool(normalized), accumulate=accumulate,
    )
    return _args.returned(W, acc, info, return_info)
