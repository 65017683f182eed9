"""Configurations split over several devices: independent kernel runs dispatched at once.

Configurations never interact, so a sweep of C configurations on D devices is D sweeps of
about C / D configurations, one per device. JAX dispatches asynchronously, so the D runs
execute concurrently — on a GPU machine one per GPU, on a CPU one per forced host device
(``XLA_FLAGS=--xla_force_host_platform_device_count=N``, see :func:`qcar_jax.use_cpu_cores`):
each host device executes on its own thread, so a 2-core machine runs two halves at once.
The parts are the original order's contiguous slices, so concatenating the results gives
exactly the single-device answer (each configuration's arithmetic is unchanged).
"""

from __future__ import annotations

import itertools
from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

# Below this many configurations per device the fixed per-block cost dominates and one
# device is as fast.
MIN_PER_DEVICE = 16


def _traced(tree) -> bool:
    return any(isinstance(leaf, jax.core.Tracer) for leaf in jax.tree_util.tree_leaves(tree))


def resolve(devices, n_configs: int, *inputs, acc0=None) -> list:
    """The devices to split ``n_configs`` over (a list of one means: run as one sweep).

    ``devices``: None (all local devices of the default backend, when there are at least
    ``MIN_PER_DEVICE`` configurations for each), an int (the first that many local devices),
    or a sequence of :class:`jax.Device`. One device is used whenever the inputs are traced
    (inside jit / grad) or ``acc0`` has a leaf without a leading configuration axis.
    """
    if devices is None:
        local = jax.local_devices()
        k = max(1, min(len(local), n_configs // MIN_PER_DEVICE))
        devs = local[:k]
    elif isinstance(devices, (int, np.integer)) and not isinstance(devices, bool):
        local = jax.local_devices()
        if not 1 <= int(devices) <= len(local):
            raise ValueError(
                f"devices must be between 1 and the {len(local)} local {local[0].platform} "
                f"device(s), got {devices} (on CPU, qcar_jax.use_cpu_cores() before JAX starts "
                "makes one device per core)"
            )
        devs = local[: int(devices)]
    elif isinstance(devices, Sequence) and devices and all(isinstance(d, jax.Device) for d in devices):
        devs = list(devices)
    else:
        raise ValueError(
            f"devices must be None, an int >= 1 or a non-empty sequence of jax.Device, got {devices!r}"
        )
    devs = devs[: max(1, n_configs)]
    if len(devs) == 1 or _traced(inputs) or _traced(acc0):
        return devs[:1]
    if acc0 is not None and not all(
        jnp.ndim(leaf) >= 1 and jnp.shape(leaf)[0] == n_configs
        for leaf in jax.tree_util.tree_leaves(acc0)
    ):
        return devs[:1]
    return devs


def parts(n_configs: int, n_devices: int) -> list[slice]:
    """Contiguous, near-equal slices of the configuration axis, one per device."""
    bounds = np.linspace(0, n_configs, n_devices + 1).round().astype(int)
    return [slice(int(a), int(b)) for a, b in itertools.pairwise(bounds)]


def take(value, sl: slice, device):
    """A per-configuration value for one part, on ``device``: arrays are sliced along their
    leading (configuration) axis, scalars copied; None stays None."""
    if value is None:
        return None
    return put(jax.tree_util.tree_map(lambda leaf: leaf[sl] if jnp.ndim(leaf) >= 1 else leaf, value), device)


def put(value, device):
    """A shared value (any pytree of arrays, or None) copied whole to ``device``."""
    if value is None:
        return None
    return jax.tree_util.tree_map(lambda leaf: jax.device_put(leaf, device), value)


def part_kwargs(sl: slice, device, *, leakage, n_active, acc0, w0) -> dict:
    """The per-configuration keyword arguments both kernels take, for one part, plus the
    part's ``return_info=True, devices=[device]``."""
    return {
        "leakage": take(jnp.asarray(leakage), sl, device),
        "n_active": None if n_active is None else take(jnp.asarray(n_active), sl, device),
        "acc0": take(acc0, sl, device),
        "w0": take(w0, sl, device),
        "return_info": True,
        "devices": [device],
    }


def run_split(run_part: Callable, devices: list, n_configs: int):
    """``run_part(sl, device)`` for every part (dispatched before any result is awaited);
    the results — pytrees whose leaves have a leading configuration axis — concatenated on
    the first device in configuration order."""
    sls = parts(n_configs, len(devices))
    outs = []
    for sl, dev in zip(sls, devices):
        with jax.default_device(dev):
            outs.append(run_part(sl, dev))
    first = devices[0]
    return jax.tree_util.tree_map(
        lambda *leaves: jnp.concatenate([jax.device_put(x, first) for x in leaves], axis=0), *outs
    )
