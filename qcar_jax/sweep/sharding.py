"""Multi-device chunks: the configuration axis of a chunk split over a 1-D device mesh.

A chunk of ``C`` configurations (``C`` a multiple of the device count ``D``) runs as one
``jax.shard_map`` over a 1-D :class:`jax.sharding.Mesh` with axis ``"configs"``: every device
advances its ``C / D`` configurations through the same per-sample scan, with the chunk's
group signals and schedule table replicated on every device and no communication between
devices (configurations are independent). Per-configuration state, accumulators and
parameters are placed with ``NamedSharding(mesh, P("configs"))`` once per chunk; the
results are gathered to the host when the stage reads them.

The hook is :func:`on_mesh`: inside it, the plain scan's driver
(:func:`qcar_jax.sweep.scan.run_segments`) is :func:`run_segments_on_mesh` bound to the mesh;
the fast block kernels (``engine.kernel``) do not go through it: a chunk's signal groups
are slabs of one vmapped kernel call, split over the mesh's devices by :func:`slab_map`
(:func:`kernels_on` names the devices). :func:`plan` sizes multi-device chunks: ``--max-memory`` and the scan's per-chunk cap apply
per device, so a chunk holds ``D`` times the single-device chunk (minus what the replicated
signals of its extra groups need).
"""

from __future__ import annotations

import contextlib
import functools
import math

import numpy as np

__all__ = ["AXIS", "kernel_devices", "kernels_on", "local_mesh", "on_mesh", "padded_size", "plan", "run_segments_on_mesh",
           "shardable", "slab_count", "slab_map"]

AXIS = "configs"
# scan.run_segments keyword arguments that carry per-configuration arrays (leading axis C)
_PER_CONFIG = ("cfg",)


def local_mesh(n_devices: int | None = None):
    """A 1-D mesh over the first ``n_devices`` of this process's devices (all by default).

    Raises ValueError when ``n_devices`` is < 1 or more than are visible.
    """
    import jax

    devs = jax.local_devices()
    if n_devices is None:
        n_devices = len(devs)
    if n_devices < 1:
        raise ValueError(f"--devices must be >= 1, got {n_devices}")
    if n_devices > len(devs):
        raise ValueError(f"--devices {n_devices}: only {len(devs)} {devs[0].platform} device(s) visible to this process "
                         "(on CPU, XLA_FLAGS=--xla_force_host_platform_device_count=N makes N)")
    return jax.sharding.Mesh(np.array(devs[:n_devices]), (AXIS,))


def shardable(batch) -> bool:
    """Whether a batch's chunks run through the plain scan (and so can be sharded)."""
    return batch.kernel == "scan"


def plan(batch, budget: float, max_chunk: int, n_devices: int) -> tuple[int, int]:
    """``(chunk size, padded group count)`` for ``n_devices`` devices.

    One device (or a kernel batch): :func:`qcar_jax.sweep.chunks.plan_chunks` unchanged.
    Otherwise the largest ``D · c`` such that each device's ``c`` configurations plus the
    signals of every group of the ``D · c`` chunk (replicated) fit ``budget`` bytes, with
    ``c`` at most the single-device cap (``max_chunk``, the batch's ``max_chunk``).
    """
    from qcar_jax.sweep.chunks import groups_needed, largest_fitting, plan_chunks

    size1, g1 = plan_chunks(batch, budget, max_chunk)  # raises when one configuration does not fit
    D = int(n_devices)
    if D == 1 or not shardable(batch):
        return size1, g1

    def fits(c):
        return c * batch.config_bytes + groups_needed(batch, D * c) * batch.group_bytes <= budget

    c = largest_fitting(fits, max(1, min(size1, math.ceil(len(batch.groups) / D))))
    return D * c, groups_needed(batch, D * c)


def padded_size(size: int, n_devices: int) -> int:
    """``size`` rounded up to a multiple of ``n_devices``."""
    return -(-int(size) // int(n_devices)) * int(n_devices)


def _is_array_tree(v) -> bool:
    import jax

    leaves = jax.tree_util.tree_leaves(v)
    return bool(leaves) and all(isinstance(x, (jax.Array, np.ndarray)) for x in leaves)


@functools.lru_cache(maxsize=64)
def _sharded_segment(segment_fn, mesh, names: tuple, static: tuple, m: int):
    """``jit(shard_map(segment_fn))`` over ``mesh``: (state, acc, cfg) split on the config
    axis, k_start and the named array arguments replicated."""
    import jax
    from jax.sharding import PartitionSpec as P

    kw_static = dict(static)

    def body(state, acc, k_start, cfg, *arrays):
        return segment_fn(state, acc, k_start, cfg=cfg, m=m, **dict(zip(names, arrays)), **kw_static)

    spec = P(AXIS)
    fn = jax.shard_map(body, mesh=mesh, in_specs=(spec, spec, P(), spec) + (P(),) * len(names),
                       out_specs=(spec, spec))
    return jax.jit(fn)


class _Counter:
    segments = 0


def run_segments_on_mesh(mesh, segment_fn, state, acc, n: int, S: int, on_segment=None, **kw):
    """:func:`qcar_jax.sweep.scan.run_segments` with the configurations split over ``mesh``.

    Same arguments and result; the number of configurations (the leading axis of ``state``)
    must be a multiple of the mesh size.
    """
    import jax
    import jax.numpy as jnp
    from jax.sharding import NamedSharding
    from jax.sharding import PartitionSpec as P

    C = jax.tree_util.tree_leaves(state)[0].shape[0]
    D = mesh.size
    if C % D:
        raise ValueError(f"a chunk of {C} configurations cannot be split over {D} devices (pad it to a multiple)")
    per = {k: kw.pop(k) for k in _PER_CONFIG}
    arrays = {k: v for k, v in kw.items() if _is_array_tree(v)}
    static = tuple(sorted((k, v) for k, v in kw.items() if k not in arrays))
    names = tuple(sorted(arrays))
    split, repl = NamedSharding(mesh, P(AXIS)), NamedSharding(mesh, P())
    state, acc, cfg = jax.device_put((state, acc, per["cfg"]), split)
    arrays = jax.device_put(arrays, repl)
    args = [arrays[k] for k in names]
    k = 0
    while k < n:
        m = min(S, n - k)
        fn = _sharded_segment(segment_fn, mesh, names, static, m)
        state, acc = fn(state, acc, jnp.asarray(k, jnp.int32), cfg, *args)
        _Counter.segments += 1
        k += m
        if on_segment is not None:
            jax.block_until_ready(acc)
            on_segment(k, n)
    return state, acc


_KERNEL_DEVICES: list = [1]


def kernel_devices():
    """The ``devices`` argument for the fast kernels started now (see :func:`kernels_on`)."""
    return _KERNEL_DEVICES[0]


@contextlib.contextmanager
def kernels_on(mesh):
    """Fast kernels started inside this block split their configurations over ``mesh``'s
    devices (None: one device)."""
    before = _KERNEL_DEVICES[0]
    _KERNEL_DEVICES[0] = 1 if mesh is None else list(mesh.devices.flat)
    try:
        yield
    finally:
        _KERNEL_DEVICES[0] = before


def _device_list(devices) -> tuple:
    import jax

    if devices is None or isinstance(devices, (int, np.integer)):
        return tuple(jax.local_devices()[: 1 if devices is None else int(devices)])
    return tuple(devices)


def slab_count(n_slabs: int, devices) -> int:
    """``n_slabs`` rounded up to a multiple of the device count of ``devices`` (a
    :func:`kernel_devices` value): the leading-axis length :func:`slab_map` splits evenly."""
    return padded_size(max(1, int(n_slabs)), len(_device_list(devices)))


@functools.lru_cache(maxsize=32)
def _slab_fn(fn, devices: tuple):
    import jax
    from jax.sharding import PartitionSpec as P

    if len(devices) == 1:
        return jax.jit(jax.vmap(fn))
    mesh = jax.sharding.Mesh(np.array(devices), (AXIS,))
    # one SPMD program (one compilation) whose shards run concurrently, one per device;
    # check_vma off: the kernels' scans carry device-invariant constants (plant powers)
    return jax.jit(jax.shard_map(jax.vmap(fn), mesh=mesh, in_specs=P(AXIS), out_specs=P(AXIS), check_vma=False))


def slab_map(fn, devices):
    """``fn`` (a stable, hashable function of arrays) vmapped over a leading *slab* axis and
    jitted once: with several ``devices`` (a :func:`kernel_devices` value) the slabs are split
    evenly over them (``jax.shard_map``; the slab count must be a multiple of the device
    count, :func:`slab_count`). Slabs never interact, so each slab's result is exactly the
    one it has alone. Cached per ``(fn, devices)``."""
    return _slab_fn(fn, _device_list(devices))


@contextlib.contextmanager
def on_mesh(mesh):
    """Run the plain scans started inside this block on ``mesh`` (see the module docstring).

    Yields a dict whose ``"segments"`` entry counts the sharded segment calls made inside.
    """
    from qcar_jax.sweep import scan

    original = scan.run_segments
    before = _Counter.segments
    info = {"segments": 0}
    scan.run_segments = functools.partial(run_segments_on_mesh, mesh)
    try:
        yield info
    finally:
        scan.run_segments = original
        info["segments"] = _Counter.segments - before
