"""Matmul-speed exact LMS / NLMS identification sweep over many configurations.

Equal to running :func:`qcar_jax.lms.identify` once per configuration (same x, d; eq 21):
X_k = [x_k … x_{k−L+1}] (zeros before the start), e_k = d_k − W_kᵀX_k,
W_{k+1} = (1 − μ_k·leakage) W_k + μ_k e_k X_k with μ_k = μ (LMS) or μ/(eps + X_kᵀX_k) (NLMS),
but computed block by block with matmuls (see :mod:`qcar_jax.kernels._block`).
"""

from __future__ import annotations

import functools
from collections.abc import Callable

import jax
import jax.numpy as jnp

from qcar_jax.kernels import _args, _devices
from qcar_jax.kernels._block import run_blocks

__all__ = ["lms_sweep"]


@functools.partial(
    jax.jit,
    static_argnames=("n_taps", "groups", "perm", "inv", "block", "sub", "normalized", "accumulate"),
)
def _lms_core(
    x,
    d,
    mu,
    leak_rate,
    eps,
    w0,
    n_active,
    acc0,
    *,
    n_taps,
    groups,
    perm,
    inv,
    block,
    sub,
    normalized,
    accumulate,
):
    mu, w0, leak_rate = _args.to_internal(perm, mu, w0, leak_rate)
    inv_idx = None if inv is None else jnp.asarray(inv.arr)

    def aux_fn(e, u, y, dblk, dead):
        err, out = e[0].T, u.T
        if inv_idx is not None:
            err, out, dead = err[inv_idx], out[inv_idx], dead[inv_idx]
        return err, {"output": out, "desired": dblk[0, :, 0], "diverged": dead}

    W, acc, info = run_blocks(
        x,
        None,
        d[:, None],
        None,
        mu[:, None],
        leak_rate,
        None,
        w0,
        n_active,
        acc0,
        n_taps=n_taps,
        groups=groups,
        block=block,
        sub=sub,
        nlms=normalized,
        eps=eps,
        leak_nu=True,
        accumulate=accumulate,
        aux_fn=aux_fn,
    )
    W, info = _args.to_original(inv, W, info)
    return W, acc, info


def lms_sweep(
    x,
    d,
    mu,
    n_taps: int,
    *,
    leakage=0.0,
    n_active=None,
    normalized: bool = False,
    eps: float = 1e-6,
    block: int = 24,
    accumulate: Callable | None = None,
    acc0=None,
    w0=None,
    sub: int = 8,
    return_info: bool = False,
    devices=None,
):
    """LMS / NLMS identification of ``x → d`` for C configurations at once, exactly.

    Args:
      x: ``(n,)`` filter input (e.g. road velocity, m/s), shared by all configurations.
      d: ``(n,)`` desired output (e.g. an acceleration, G), shared.
      mu: ``(C,)`` raw steps (> 0); for NLMS the NLMS step.
      n_taps: filter length L (static int ≥ 1).
      leakage: scalar or ``(C,)`` ≥ 0; W ← (1 − μ_k·leakage) W + … (μ_k the normalised step
        under NLMS, as in :mod:`qcar_jax.lms`).
      n_active: None or ``(C,)`` active lengths in [1, n_taps]; taps beyond are held at zero,
        which equals an exact ``n_active``-tap run (zero-padded). Concrete lengths are run as
        groups of exact-length filters; traced ones through per-configuration masks.
      normalized: NLMS (μ divided by eps + X_kᵀX_k over the active taps).
      eps: NLMS regulariser (> 0).
      block: samples per block T (static; 24 measured fastest on 2 CPU cores, 2 devices). Any n works: a last,
        shorter block is processed exactly.
      accumulate: ``acc = accumulate(acc, k0, error_block (C, T), aux)``, called once per block
        with ``aux = {"output": (C, T) filter outputs, "desired": (T,), "diverged": (C,) bool}``.
        Must be a stable (hashable) object: it is a static argument of the jitted kernel.
        None: keep the full error traces.
      acc0: initial accumulator (required with ``accumulate``).
      w0: ``(C, n_taps)`` initial weights (zeros by default).
      sub: sub-block size of the in-block triangular solve (static).
      return_info: also return a :class:`~qcar_jax.kernels.KernelInfo`.
      devices: None (all local devices, at least 16 configurations each), an int or a
        sequence of :class:`jax.Device`; see :func:`~qcar_jax.kernels.fxlms_sweep`.

    Returns:
      ``(weights (C, n_taps), acc)`` — ``acc`` is the accumulator, or the error traces
      ``(C, n)`` when ``accumulate`` is None — plus ``KernelInfo`` when ``return_info``.
      A configuration whose error or weights become non-finite is flagged, its weights are
      frozen at the last finite block start, and its errors/outputs are NaN from the first
      non-finite sample on; other configurations are unaffected.
    """
    n_taps, block, sub = _args.check_sweep_options(n_taps, block, sub, accumulate, acc0)
    x = _args.check_signal("x", x, "(n,)", 1)
    d = _args.check_signal("d", d, "(n,)", 1)
    if x.shape[0] != d.shape[0]:
        raise ValueError(f"x and d must have the same length, got {x.shape[0]} and {d.shape[0]}")
    mu = jnp.asarray(mu)
    if mu.ndim != 1 or mu.shape[0] < 1:
        raise ValueError(f"mu must have shape (C,) (one step per configuration), got {mu.shape}")
    _args.check_nonneg("mu", mu, positive=True)
    _args.check_nonneg("leakage", leakage)
    _args.check_nonneg("eps", eps, positive=True)
    C = mu.shape[0]
    dtype = jnp.promote_types(jnp.result_type(x, d, mu), jnp.float32)
    _args.check_w0(w0, C, n_taps)
    devs = _devices.resolve(
        devices, C, x, d, mu, leakage, n_active, w0, acc0=acc0 if accumulate is not None else None
    )
    if len(devs) > 1:

        def part(sl, dev):
            return lms_sweep(
                _devices.put(x, dev),
                _devices.put(d, dev),
                _devices.take(mu, sl, dev),
                n_taps,
                normalized=normalized,
                eps=eps,
                block=block,
                accumulate=accumulate,
                sub=sub,
                **_devices.part_kwargs(sl, dev, leakage=leakage, n_active=n_active, acc0=acc0, w0=w0),
            )

        return _args.returned(*_devices.run_split(part, devs, C), return_info)
    pl = _args.plan(n_active, C, n_taps)
    mu = mu.astype(dtype)
    leak_rate = (
        None if _args.leak_is_zero(leakage) else _args.per_config("leakage", leakage, C, dtype) * mu
    )
    W, acc, info = _lms_core(
        x.astype(dtype),
        d.astype(dtype),
        mu,
        leak_rate,
        jnp.asarray(eps, dtype),
        None if w0 is None else jnp.asarray(w0, dtype),
        pl.n_active,
        acc0,
        n_taps=n_taps,
        block=block,
        sub=sub,
        normalized=bool(normalized),
        accumulate=accumulate,
        **pl.static(),
    )
    return _args.returned(W, acc, info, return_info)
