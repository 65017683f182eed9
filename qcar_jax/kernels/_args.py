"""Argument checks and the static plan (filter-length groups) shared by the sweep kernels."""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from qcar_jax.kernels._block import KernelInfo, Group


def concrete(value):
    """``value`` as a numpy array when it is concrete (not traced), else None."""
    if value is None or isinstance(value, jax.core.Tracer):
        return None
    try:
        return np.asarray(value)
    except Exception:  # noqa: BLE001 - anything non-numeric is reported by the caller
        return None


def check_int(name: str, value, lo: int) -> int:
    if (
        isinstance(value, (bool, np.bool_))
        or not isinstance(value, (int, np.integer))
        or int(value) < lo
    ):
        raise ValueError(f"{name} must be an integer >= {lo} (static), got {value!r}")
    return int(value)


def check_sweep_options(n_taps, block, sub, accumulate, acc0) -> tuple[int, int, int]:
    """The options both sweep kernels take: ``n_taps``, ``block``, ``sub`` as ints ≥ 1, and an
    ``accumulate`` callable that comes with its ``acc0``."""
    n_taps, block, sub = check_int("n_taps", n_taps, 1), check_int("block", block, 1), check_int("sub", sub, 1)
    if accumulate is not None and not callable(accumulate):
        raise ValueError(
            f"accumulate must be None or a callable (acc, k0, error_block, aux) -> acc, got {accumulate!r}"
        )
    if accumulate is not None and acc0 is None:
        raise ValueError("acc0 (the initial accumulator) is required when accumulate is given")
    return n_taps, block, sub


def check_w0(w0, n_configs: int, n_taps: int) -> None:
    if w0 is not None and jnp.shape(w0) != (n_configs, n_taps):
        raise ValueError(f"w0 must have shape ({n_configs}, {n_taps}), got {jnp.shape(w0)}")


def returned(W, acc, info: KernelInfo, return_info: bool):
    """A kernel's answer: ``(W, acc)``, plus ``info`` when ``return_info``."""
    return (W, acc, info) if return_info else (W, acc)


def check_signal(name: str, x, shape_desc: str, ndim: int, width: int | None = None):
    x = jnp.asarray(x)
    if x.ndim != ndim or (width is not None and x.shape[1] != width) or x.shape[0] < 1:
        raise ValueError(f"{name} must have shape {shape_desc} with n >= 1, got {x.shape}")
    if x.dtype.kind not in "fiu":
        raise ValueError(f"{name} must be real numbers, got dtype {x.dtype}")
    return x


def check_nonneg(name: str, value, *, positive: bool = False, any_positive_axis=None) -> None:
    arr = concrete(value)
    if arr is None:
        return
    if arr.dtype.kind not in "fiub":
        raise ValueError(f"{name} must be numeric, got {value!r}")
    arr = arr.astype(float)
    ok = np.all(np.isfinite(arr)) & (np.all(arr > 0) if positive else np.all(arr >= 0))
    if not ok:
        raise ValueError(
            f"{name} must be finite and {'> 0' if positive else '>= 0'}, got {value!r}"
        )
    if any_positive_axis is not None and not np.all(np.any(arr > 0, axis=any_positive_axis)):
        raise ValueError(f"{name}: every configuration needs at least one step > 0, got {value!r}")


def per_config(name: str, value, n_configs: int, dtype):
    """A scalar or ``(C,)`` value as ``(C,)`` of ``dtype``."""
    v = jnp.asarray(value)
    if v.ndim == 0:
        return jnp.broadcast_to(v.astype(dtype), (n_configs,))
    if v.shape != (n_configs,):
        raise ValueError(
            f"{name} must be a scalar or shape ({n_configs},) (one per configuration), got {v.shape}"
        )
    return v.astype(dtype)


def leak_is_zero(leakage) -> bool:
    arr = concrete(leakage)
    return arr is not None and arr.dtype.kind in "fiub" and bool(np.all(arr == 0))


class Plan(NamedTuple):
    """How configurations are laid out inside the kernel.

    ``groups``: static groups of configurations sharing an active length (in internal
    order); ``perm``: internal → original configuration index (None: identity);
    ``inv``: original → internal; ``n_active``: the traced lengths when they are not concrete
    (then one group of length ``n_taps`` with per-configuration masks), else None.
    """

    groups: tuple
    perm: np.ndarray | None
    inv: np.ndarray | None
    n_active: jax.Array | None


    def static(self) -> dict:
        """The plan as the kernel cores' static arguments ``groups``, ``perm``, ``inv``."""
        return {
            "groups": self.groups,
            "perm": None if self.perm is None else Static(self.perm),
            "inv": None if self.inv is None else Static(self.inv),
        }


def plan(n_active, n_configs: int, n_taps: int) -> Plan:
    """Group configurations by active filter length when the lengths are concrete.

    A group of length L_g runs an exact L_g-tap filter (cheaper than masking a longer one and
    exactly what masking means); traced lengths fall back to per-configuration masked Gram
    matrices.
    """
    full = Plan((Group(n_taps, 0, n_configs),), None, None, None)
    if n_active is None:
        return full
    arr = concrete(n_active)
    if arr is None:
        na = jnp.asarray(n_active)
        if na.shape not in ((), (n_configs,)):
            raise ValueError(f"n_active must be a scalar or shape ({n_configs},), got {na.shape}")
        if not jnp.issubdtype(na.dtype, jnp.integer):
            raise ValueError(
                f"n_active must be integers in [1, n_taps={n_taps}], got dtype {na.dtype}"
            )
        na = jnp.clip(jnp.broadcast_to(na, (n_configs,)).astype(jnp.int32), 1, n_taps)
        return Plan(full.groups, None, None, na)
    if arr.dtype.kind not in "iuf" or arr.shape not in ((), (n_configs,)):
        raise ValueError(
            f"n_active must be a scalar or shape ({n_configs},) of integers, got {n_active!r}"
        )
    arr = np.broadcast_to(arr, (n_configs,))
    if not (np.all(arr == np.round(arr)) and np.all(arr >= 1) and np.all(arr <= n_taps)):
        raise ValueError(f"n_active must be integers in [1, n_taps={n_taps}], got {n_active!r}")
    arr = arr.astype(int)
    if np.all(arr == n_taps):
        return full
    perm = np.argsort(arr, kind="stable")
    lengths = arr[perm]
    groups = []
    start = 0
    for length in np.unique(lengths):
        stop = start + int(np.sum(lengths == length))
        groups.append(Group(int(length), start, stop))
        start = stop
    if np.all(perm == np.arange(n_configs)):
        return Plan(tuple(groups), None, None, None)
    return Plan(tuple(groups), perm, np.argsort(perm), None)


class Static:
    """A hashable wrapper of a small numpy index array (a static jit argument)."""

    def __init__(self, arr):
        self.arr = arr
        self._key = tuple(int(i) for i in arr)

    def __hash__(self):
        return hash(self._key)

    def __eq__(self, other):
        return isinstance(other, Static) and self._key == other._key


def to_internal(perm, *per_config):
    """Per-configuration arrays (or None) in the kernel's group-sorted order (``perm`` a
    :class:`Static` or None: the identity)."""
    if perm is None:
        return per_config
    p = jnp.asarray(perm.arr)
    return tuple(None if a is None else a[p] for a in per_config)


def to_original(inv, W, info: KernelInfo):
    """The kernel's weights and :class:`KernelInfo` back in the caller's configuration order."""
    if inv is None:
        return W, info
    i = jnp.asarray(inv.arr)
    return W[i], KernelInfo(info.diverged[i], info.diverged_at[i])
