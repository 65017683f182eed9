"""Argument checks shared by the core algorithms (LMS, FxLMS, metrics, twr).

Values are checked when they are concrete; a traced value (under ``jit``/``vmap``/``grad``)
passes through unchecked, since its numbers are not known at trace time.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["check_n_active", "check_n_taps", "check_nonnegative", "check_positive", "concrete_or_none", "float_dtype",
           "tap_mask"]


def concrete_or_none(value):
    """``value`` as a float numpy array, or None when traced / not numeric."""
    if isinstance(value, jax.core.Tracer):
        return None
    try:
        arr = np.asarray(value)
    except Exception:  # noqa: BLE001 - non-numeric values are checked elsewhere
        return None
    if arr.dtype.kind not in "biuf":
        return None
    return arr.astype(float)


def check_n_taps(n_taps, name: str = "n_taps") -> int:
    """``n_taps`` as a Python int ≥ 1 (it sets array shapes, so it must be concrete)."""
    if isinstance(n_taps, (bool, np.bool_)) or not isinstance(n_taps, (int, np.integer)):
        raise ValueError(f"{name} must be an integer >= 1 (static, not traced), got {n_taps!r}")
    if int(n_taps) < 1:
        raise ValueError(f"{name} must be an integer >= 1, got {n_taps!r}")
    return int(n_taps)


def check_positive(name: str, value) -> None:
    arr = concrete_or_none(value)
    if arr is not None and not (np.all(arr > 0.0) and np.all(np.isfinite(arr))):
        raise ValueError(f"{name} must be > 0 and finite, got {value!r}")


def check_nonnegative(name: str, value) -> None:
    arr = concrete_or_none(value)
    if arr is not None and not (np.all(arr >= 0.0) and np.all(np.isfinite(arr))):
        raise ValueError(f"{name} must be >= 0 and finite, got {value!r}")


def check_n_active(n_active, n_taps: int, name: str = "n_active") -> None:
    arr = concrete_or_none(n_active)
    if arr is not None and not (np.all(arr >= 1) and np.all(arr <= n_taps)):
        raise ValueError(f"{name} must be in [1, n_taps={n_taps}], got {n_active!r}")


def float_dtype(*arrays):
    """The floating dtype of the inputs (float32 unless an input is float64 under x64)."""
    return jnp.promote_types(jnp.result_type(*arrays), jnp.float32)


def tap_mask(n_taps: int, n_active, dtype) -> jax.Array:
    """``(n_taps,)`` 1 for the first ``n_active`` taps, 0 beyond (all ones when None)."""
    if n_active is None:
        return jnp.ones((n_taps,), dtype)
    return (jnp.arange(n_taps) < n_active).astype(dtype)
