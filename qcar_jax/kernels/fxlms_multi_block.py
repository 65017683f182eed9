"""Matmul-speed exact multi-channel FxLMS (the full car: 4 actuators × n_ref references ×
N taps, errors of any output subset through every identified cross path) over many
configurations.

Equal to running :func:`qcar_jax.fxlms_multi.run` (``variant="fxlms"``, ``dac_delay=0``, no
drive limit, no μ schedule) once per configuration with the same references, desired
responses, plant and models: u_i,k = Σ_r W_irᵀR_r,k; plant x_{k+1} = A x_k + B u_k,
y_k = C x_k + D u_k; f_o,i,r = ĥ_oi ∗ r_r; e_o,k = d_o,k−Δ − y_o,k (zero desired for k < Δ);
W_ir ← (1 − leakage·Σ_o μ_o) W_ir + Σ_{o∈E} μ_o e_o,k F_o,i,r,k — computed block by block with
matmuls (:mod:`qcar_jax.kernels._multi_block`).
"""

from __future__ import annotations

import functools
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from qcar_jax.common import channels
from qcar_jax.kernels import _args, _devices
from qcar_jax.kernels._block import PlantMatrices
from qcar_jax.kernels._multi_block import run_fxlms_multi_blocks
from qcar_jax.kernels.fxlms_block import filtered_references
from qcar_jax.plant import StateSpace

__all__ = ["fxlms_multi_sweep", "multi_filtered_references"]


def multi_filtered_references(reference, models):
    """``f (n_act, n_ref, n_e, n)``: f_o,i,r = ĥ_oi ∗ r_r (causal FIR, zero initial state) for
    ``reference (n, n_ref)`` and ``models (n_e, n_act, L)``, by
    :func:`~qcar_jax.kernels.fxlms_block.filtered_references` (one GEMM per reference)."""
    n_e, n_act, L = models.shape
    flat = models.reshape(n_e * n_act, L)
    f = jnp.stack([filtered_references(reference[:, q], flat) for q in range(reference.shape[1])])
    return jnp.transpose(f.reshape(reference.shape[1], n_e, n_act, -1), (2, 0, 1, 3))


@functools.partial(jax.jit, static_argnames=("n_taps", "error_index", "shared_delay", "block", "accumulate"))
def _fxlms_multi_core(reference, desired, pm, models, delay, mu, leak_rate, w0, acc0, *, n_taps, error_index,
                      shared_delay, block, accumulate):
    f = multi_filtered_references(reference, models[np.asarray(error_index)])
    if shared_delay is not None:
        n = desired.shape[0]
        k = min(shared_delay, n)
        desired = jnp.concatenate([jnp.zeros((k, desired.shape[1]), desired.dtype), desired])[:n]
        delay = None

    def aux_fn(e, u, y, dblk, dead):
        tr = (2, 0, 1)
        return jnp.transpose(e, tr), {"drive": jnp.transpose(u, tr), "output": jnp.transpose(y, tr),
                                      "desired": jnp.transpose(dblk, tr), "diverged": dead}

    return run_fxlms_multi_blocks(reference, f, desired, delay, mu, leak_rate, pm, w0, acc0, n_taps=n_taps,
                                  error_index=error_index, block=block, accumulate=accumulate, aux_fn=aux_fn)


def fxlms_multi_sweep(
    reference,
    desired,
    plant: StateSpace,
    models,
    n_taps: int,
    delay,
    mu,
    *,
    error_channels=None,
    leakage=0.0,
    block: int = 32,
    accumulate: Callable | None = None,
    acc0=None,
    w0=None,
    return_info: bool = False,
    devices=None,
):
    """Multi-channel FxLMS adaptive inverse control for C configurations at once, exactly.

    Args:
      reference: ``(n, n_ref)`` controller inputs r (e.g. ``desired @ mix``, the four unsprung
        desired responses; :func:`qcar_jax.common.channels.reference_mix`), G, shared.
      desired: ``(n, n_out)`` desired responses, G, shared (the full car:
        :data:`qcar_jax.plant.FULL_CAR_OUTPUTS`).
      plant: discrete :class:`~qcar_jax.plant.StateSpace` with n_act inputs [m/s] and n_out
        outputs (the true plant; an input delay belongs in it, :func:`qcar_jax.plant.with_input_delay`).
      models: ``(n_out, n_act, L_m)`` identified FIR paths ĥ_oi (newest tap first), G per m/s.
      n_taps: controller length N (static int ≥ 1).
      delay: ``(C,)`` (or scalar) Δ in samples, integers ≥ 0 (may be traced).
      mu: ``(C, n_e)`` raw steps per error channel (or ``(C,)`` one for all), ≥ 0, one > 0
        per configuration (from μ_n: :func:`qcar_jax.spec.stepsize.raw_step` against
        :func:`qcar_jax.fxlms_multi.filtered_reference_power`).
      error_channels: names or indices of the outputs whose errors adapt W (static; default all).
      leakage: scalar or ``(C,)`` ≥ 0: W ← (1 − leakage·Σ_o μ_o) W + … (as :mod:`qcar_jax.fxlms_multi`).
      block: samples per block T (static); a last, shorter block is processed exactly.
      accumulate: ``acc = accumulate(acc, k0, error_block (C, T, n_out), aux)`` once per block,
        ``aux = {"drive": (C, T, n_act) m/s, "output": (C, T, n_out) G, "desired": (C, T, n_out)
        delayed desired G, "diverged": (C,) bool}``; a stable (hashable) object. None: keep the
        full error traces.
      acc0: initial accumulator (required with ``accumulate``).
      w0: ``(C, n_act, n_ref, n_taps)`` initial controllers (zeros by default).
      return_info: also return a :class:`~qcar_jax.kernels.KernelInfo`.
      devices: as :func:`~qcar_jax.kernels.fxlms_sweep` (configurations split over devices,
        exactly the one-device result).

    Returns:
      ``(weights (C, n_act, n_ref, n_taps), acc)`` — ``acc`` the accumulator or the error traces
      ``(C, n, n_out)`` of every output — plus ``KernelInfo`` when ``return_info``. Divergence is
      contained per configuration as in :func:`~qcar_jax.kernels.lms_sweep`.
    """
    n_taps, block, _ = _args.check_sweep_options(n_taps, block, 1, accumulate, acc0)
    reference = _args.check_signal("reference", reference, "(n, n_ref)", 2)
    if not isinstance(plant, StateSpace) or plant.dt is None:
        raise ValueError("plant must be a discrete StateSpace (dt set); use qcar_jax.plant.discretize() first")
    n_out, n_act = jnp.shape(plant.D)
    desired = _args.check_signal("desired", desired, f"(n, {n_out}) (one column per plant output)", 2, n_out)
    if reference.shape[0] != desired.shape[0]:
        raise ValueError(
            f"reference and desired must have the same length, got {reference.shape[0]} and {desired.shape[0]}"
        )
    models = jnp.asarray(models)
    if models.ndim != 3 or models.shape[:2] != (n_out, n_act) or models.shape[2] < 1:
        raise ValueError(f"models must have shape ({n_out}, {n_act}, L_m) (output, input, tap), got {models.shape}")
    names = channels.default_names(n_out)
    if error_channels is None:
        err = tuple(range(n_out))
    elif isinstance(error_channels, (list, tuple)) and all(isinstance(c, (int, np.integer)) for c in error_channels):
        err = tuple(int(c) for c in error_channels)
        if not err or len(set(err)) != len(err) or not all(0 <= c < n_out for c in err):
            raise ValueError(f"error_channels must be distinct indices in [0, {n_out}), got {error_channels!r}")
    else:
        err = channels.select(error_channels, names, "error_channels")
    mu = jnp.asarray(mu)
    if mu.ndim == 1:
        mu = jnp.broadcast_to(mu[:, None], (mu.shape[0], len(err)))
    if mu.ndim != 2 or mu.shape[1] != len(err) or mu.shape[0] < 1:
        raise ValueError(
            f"mu must have shape (C,) or (C, {len(err)}) (raw steps per configuration and error channel), got {mu.shape}"
        )
    _args.check_nonneg("mu", mu, any_positive_axis=1)
    _args.check_nonneg("leakage", leakage)
    C = mu.shape[0]
    dl = jnp.asarray(delay)
    if dl.ndim == 0:
        dl = jnp.broadcast_to(dl, (C,))
    if dl.shape != (C,):
        raise ValueError(f"delay must be a scalar or shape ({C},) (one per configuration), got {dl.shape}")
    dlc = _args.concrete(delay)
    if dlc is not None and (dlc.dtype.kind not in "iuf" or not (dlc >= 0).all() or not (dlc == dlc.round()).all()):
        raise ValueError(f"delay must be integers >= 0 (samples), got {delay!r}")
    n_ref = reference.shape[1]
    if w0 is not None and jnp.shape(w0) != (C, n_act, n_ref, n_taps):
        raise ValueError(f"w0 must have shape ({C}, {n_act}, {n_ref}, {n_taps}), got {jnp.shape(w0)}")
    dtype = jnp.promote_types(jnp.result_type(reference, desired, models, mu), jnp.float32)
    devs = _devices.resolve(devices, C, reference, desired, models, mu, delay, leakage, w0, plant.matrices,
                            acc0=acc0 if accumulate is not None else None)
    if len(devs) > 1:

        def part(sl, dev):
            return fxlms_multi_sweep(
                _devices.put(reference, dev), _devices.put(desired, dev), _devices.put(plant, dev),
                _devices.put(models, dev), n_taps, _devices.take(jnp.asarray(delay), sl, dev),
                _devices.take(mu, sl, dev), error_channels=err, leakage=_devices.take(jnp.asarray(leakage), sl, dev),
                block=block, accumulate=accumulate, acc0=_devices.take(acc0, sl, dev), w0=_devices.take(w0, sl, dev),
                return_info=True, devices=[dev],
            )

        return _args.returned(*_devices.run_split(part, devs, C), return_info)
    shared_delay = dlc is not None and bool(np.all(np.asarray(dlc) == np.asarray(dlc).flat[0]))
    mu = mu.astype(dtype)
    leak_rate = (
        None if _args.leak_is_zero(leakage) else _args.per_config("leakage", leakage, C, dtype) * jnp.sum(mu, axis=1)
    )
    pm = PlantMatrices(*(jnp.asarray(m, dtype) for m in plant.matrices))
    W, acc, info = _fxlms_multi_core(
        reference.astype(dtype), desired.astype(dtype), pm, models.astype(dtype), dl.astype(jnp.int32), mu, leak_rate,
        None if w0 is None else jnp.asarray(w0, dtype), acc0,
        n_taps=n_taps, error_index=err, shared_delay=int(np.asarray(dlc).flat[0]) if shared_delay else None,
        block=block, accumulate=accumulate,
    )
    return _args.returned(W, acc, info, return_info)
