"""Matmul-speed exact FxLMS sweep (two error paths, one controller) over many configurations.

Equal to running :func:`qcar_jax.fxlms.control` (``variant="fxlms"``, no power normalisation,
no drive limit, ``dac_delay=0``) once per configuration with the same reference, desired
signal, plant and models (eqs 10, 22, 23):
u_k = W_kᵀR_k (R_k newest first), plant x_{k+1} = A x_k + B u_k, y_k = C x_k + D u_k,
f_i = P̂_i ∗ r (causal FIR, zero initial state), e_{i,k} = d_{i,k−Δ} − y_{i,k} (zero desired
for k < Δ), W_{k+1} = (1 − leakage·Σ_i μ_i) W_k + Σ_i μ_i e_{i,k} F_{i,k} — computed block by
block with matmuls (see :mod:`qcar_jax.kernels._block`).
"""

from __future__ import annotations

import functools
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from qcar_jax.kernels import _args, _devices
from qcar_jax.kernels._block import PlantMatrices, run_blocks
from qcar_jax.plant import StateSpace

__all__ = ["filtered_references", "fxlms_sweep"]


def _conv_block(n_models: int) -> int:
    """Output samples per GEMM row of :func:`filtered_references`: a power of two near the
    model length (16 … 256), so the band matrix wastes at most about half its products."""
    return int(min(256, max(16, 1 << max(0, (n_models - 1).bit_length()))))


def filtered_references(reference, models):
    """``f_i = P̂_i ∗ r`` as ``(P, n)`` (causal FIR, zero initial state, full precision).

    Computed as one GEMM (XLA's CPU convolution of a long signal with a long FIR is ~100×
    slower than its matmuls): output block b of B samples is ``H_band · r[bB − MB : bB + B]``
    with the banded Toeplitz matrix ``H_band[t, u] = h[t + MB − u]`` (zero outside the
    model), M = ⌈(L_id − 1)/B⌉. The same products as the direct sum, reassociated.
    """
    n = reference.shape[0]
    n_models, K = models.shape
    B = _conv_block(K)
    M = -(-(K - 1) // B)
    W = (M + 1) * B
    nb = -(-n // B)
    r_ext = jnp.concatenate([jnp.zeros((M * B,), reference.dtype), reference, jnp.zeros((nb * B - n,), reference.dtype)])
    windows = jax.vmap(lambda s: jax.lax.dynamic_slice_in_dim(r_ext, s, W))(jnp.arange(nb) * B)  # (nb, W)
    lag = np.arange(B)[:, None] + M * B - np.arange(W)[None, :]  # (B, W)
    valid = (lag >= 0) & (lag < K)
    band = jnp.where(valid[None], models[:, np.where(valid, lag, 0)], 0.0)  # (P, B, W)
    f = jnp.einsum("bw,ptw->pbt", windows, band.astype(reference.dtype), precision=jax.lax.Precision.HIGHEST)
    return f.reshape(n_models, nb * B)[:, :n]


@functools.partial(
    jax.jit,
    static_argnames=(
        "n_taps",
        "shared_delay",
        "groups",
        "perm",
        "inv",
        "block",
        "sub",
        "accumulate",
    ),
)
def _fxlms_core(
    reference,
    desired,
    pm,
    models,
    delay,
    mu,
    shared_delay,
    leak_rate,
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
    accumulate,
):
    mu, delay, w0, leak_rate = _args.to_internal(perm, mu, delay, w0, leak_rate)
    inv_idx = None if inv is None else jnp.asarray(inv.arr)
    f = filtered_references(reference, models)
    if shared_delay is not None:
        # one delay for all: shift the desired signal once (zeros first); the kernel then
        # treats the desired block as shared, which saves a GEMM per block
        n = desired.shape[0]
        desired = jnp.concatenate([jnp.zeros((min(shared_delay, n), 2), desired.dtype), desired])[
            :n
        ]
        delay = None

    def aux_fn(e, u, y, dblk, dead):
        err = jnp.transpose(e, (2, 1, 0))  # (C, T, P)
        out = jnp.transpose(y, (2, 1, 0))
        des = jnp.transpose(jnp.broadcast_to(dblk, e.shape), (2, 1, 0))
        drive = u.T
        if inv_idx is not None:
            err, out, des, drive, dead = (
                err[inv_idx],
                out[inv_idx],
                des[inv_idx],
                drive[inv_idx],
                dead[inv_idx],
            )
        return err, {"drive": drive, "output": out, "desired": des, "diverged": dead}

    W, acc, info = run_blocks(
        reference,
        f,
        desired,
        delay,
        mu,
        leak_rate,
        pm,
        w0,
        n_active,
        acc0,
        n_taps=n_taps,
        groups=groups,
        block=block,
        sub=sub,
        nlms=False,
        eps=0.0,
        leak_nu=False,
        accumulate=accumulate,
        aux_fn=aux_fn,
    )
    W, info = _args.to_original(inv, W, info)
    return W, acc, info


def fxlms_sweep(
    reference,
    desired,
    plant: StateSpace,
    models,
    n_taps: int,
    delay,
    mu,
    *,
    leakage=0.0,
    n_active=None,
    block: int = 24,
    accumulate: Callable | None = None,
    acc0=None,
    w0=None,
    sub: int = 8,
    return_info: bool = False,
    devices=None,
):
    """FxLMS adaptive inverse control for C configurations at once, exactly.

    Args:
      reference: ``(n,)`` controller input r (e.g. the desired unsprung response, G), shared.
      desired: ``(n, 2)`` [sprung, unsprung] desired responses, G, shared.
      plant: discrete :class:`~qcar_jax.plant.StateSpace` with 2 outputs (the true plant).
      models: ``(2, L_id)`` identified FIR models P̂ [sprung, unsprung].
      n_taps: controller length N (static int ≥ 1).
      delay: ``(C,)`` (or scalar) Δ in samples, integers ≥ 0 (may be traced).
      mu: ``(C, 2)`` raw steps [sprung, unsprung], ≥ 0 (one > 0 per configuration).
      leakage: scalar or ``(C,)`` ≥ 0: W ← (1 − leakage·Σ_i μ_i) W + … (as :mod:`qcar_jax.fxlms`).
      n_active: None or ``(C,)`` active controller lengths (see :func:`~qcar_jax.kernels.lms_sweep`).
      block: samples per block T (static; 24 measured fastest on 2 CPU cores, 2 devices); a last,
        shorter block is processed exactly.
      accumulate: ``acc = accumulate(acc, k0, error_block (C, T, 2), aux)`` once per block,
        ``aux = {"drive": (C, T) m/s, "output": (C, T, 2) plant response G,
        "desired": (C, T, 2) delayed desired G, "diverged": (C,) bool}``; a stable (hashable)
        object (static argument). None: keep the full error traces.
      acc0: initial accumulator (required with ``accumulate``).
      w0: ``(C, n_taps)`` initial controllers (zeros by default).
      sub: sub-block size of the in-block triangular solve (static).
      return_info: also return a :class:`~qcar_jax.kernels.KernelInfo`.
      devices: where the configurations run. None: split over all local devices of the
        default backend (at least 16 configurations each; on a CPU, one device per core after
        :func:`qcar_jax.use_cpu_cores`); an int: the first that many; or a sequence of
        :class:`jax.Device`. The parts run concurrently and give exactly the one-device
        result. Inside jit / grad, or with an ``acc0`` leaf that has no leading
        configuration axis, one device is used.

    Returns:
      ``(weights (C, n_taps), acc)`` — ``acc`` is the accumulator or the error traces
      ``(C, n, 2)`` — plus ``KernelInfo`` when ``return_info``. Divergence is contained per
      configuration as in :func:`~qcar_jax.kernels.lms_sweep`.
    """
    n_taps, block, sub = _args.check_sweep_options(n_taps, block, sub, accumulate, acc0)
    reference = _args.check_signal("reference", reference, "(n,)", 1)
    desired = _args.check_signal("desired", desired, "(n, 2) [sprung, unsprung]", 2, 2)
    if reference.shape[0] != desired.shape[0]:
        raise ValueError(
            f"reference and desired must have the same length, got {reference.shape[0]} and {desired.shape[0]}"
        )
    if not isinstance(plant, StateSpace) or plant.dt is None:
        raise ValueError(
            "plant must be a discrete StateSpace (dt set); use qcar_jax.plant.discretize() first"
        )
    if jnp.shape(plant.C)[0] != 2 or jnp.shape(plant.D) != (2, 1) or jnp.shape(plant.B)[1:] != (1,):
        raise ValueError(
            f"plant must have 1 input and 2 outputs [sprung, unsprung], got C {jnp.shape(plant.C)}, D {jnp.shape(plant.D)}"
        )
    models = jnp.asarray(models)
    if models.ndim != 2 or models.shape[0] != 2 or models.shape[1] < 1:
        raise ValueError(f"models must have shape (2, L_id) [sprung, unsprung], got {models.shape}")
    mu = jnp.asarray(mu)
    if mu.ndim != 2 or mu.shape[1] != 2 or mu.shape[0] < 1:
        raise ValueError(
            f"mu must have shape (C, 2) [sprung, unsprung] per configuration, got {mu.shape}"
        )
    _args.check_nonneg("mu", mu, any_positive_axis=1)
    _args.check_nonneg("leakage", leakage)
    C = mu.shape[0]
    dl = jnp.asarray(delay)
    if dl.ndim == 0:
        dl = jnp.broadcast_to(dl, (C,))
    if dl.shape != (C,):
        raise ValueError(
            f"delay must be a scalar or shape ({C},) (one per configuration), got {dl.shape}"
        )
    dlc = _args.concrete(delay)
    if dlc is not None and (
        dlc.dtype.kind not in "iuf" or not (dlc >= 0).all() or not (dlc == dlc.round()).all()
    ):
        raise ValueError(f"delay must be integers >= 0 (samples), got {delay!r}")
    dtype = jnp.promote_types(jnp.result_type(reference, desired, models, mu), jnp.float32)
    _args.check_w0(w0, C, n_taps)
    devs = _devices.resolve(
        devices, C, reference, desired, models, mu, delay, leakage, n_active, w0, plant.matrices,
        acc0=acc0 if accumulate is not None else None,
    )
    if len(devs) > 1:

        def part(sl, dev):
            return fxlms_sweep(
                _devices.put(reference, dev),
                _devices.put(desired, dev),
                _devices.put(plant, dev),
                _devices.put(models, dev),
                n_taps,
                _devices.take(jnp.asarray(delay), sl, dev),
                _devices.take(mu, sl, dev),
                block=block,
                accumulate=accumulate,
                sub=sub,
                **_devices.part_kwargs(sl, dev, leakage=leakage, n_active=n_active, acc0=acc0, w0=w0),
            )

        return _args.returned(*_devices.run_split(part, devs, C), return_info)
    pl = _args.plan(n_active, C, n_taps)
    shared_delay = dlc is not None and bool(np.all(np.asarray(dlc) == np.asarray(dlc).flat[0]))
    mu = mu.astype(dtype)
    leak_rate = (
        None
        if _args.leak_is_zero(leakage)
        else _args.per_config("leakage", leakage, C, dtype) * jnp.sum(mu, axis=1)
    )
    pm = PlantMatrices(*(jnp.asarray(m, dtype) for m in plant.matrices))
    W, acc, info = _fxlms_core(
        reference.astype(dtype),
        desired.astype(dtype),
        pm,
        models.astype(dtype),
        dl.astype(jnp.int32),
        mu,
        int(np.asarray(dlc).flat[0]) if shared_delay else None,
        leak_rate,
        None if w0 is None else jnp.asarray(w0, dtype),
        pl.n_active,
        acc0,
        n_taps=n_taps,
        block=block,
        sub=sub,
        accumulate=accumulate,
        **pl.static(),
    )
    return _args.returned(W, acc, info, return_info)
