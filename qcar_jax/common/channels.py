"""Output channels of a multi-channel plant by name: the references and error channels of a
multi-channel controller (issue #19; no JAX, shared by :mod:`qcar_jax.fxlms_multi` and
:mod:`qcar_jax.common.wiener_multi`).

A plant with ``n_out`` outputs names them (the full car:
:data:`qcar_jax.common.plant_numpy.FULL_CAR_OUTPUTS`, ``sprung_fl`` … ``unsprung_rr``; any other:
``y0``, ``y1``, …). A *selection* of channels is

* a group: ``"all"``, or a prefix shared by channel names (``"sprung"`` → every ``sprung_*``,
  ``"unsprung"`` → every ``unsprung_*``);
* a sequence of channel names and/or indices (``["unsprung_fl", 5]``), kept in that order.

A controller's **references** are a selection (each chosen desired response is one reference)
or a mixing matrix ``(n_out, n_ref)`` — reference r is ``desired @ mix[:, r]`` — given as an
array; :func:`reference_mix` turns either into the matrix.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from qcar_jax.common.plant_numpy import FULL_CAR_OUTPUTS

__all__ = ["default_names", "reference_mix", "select"]


def default_names(n_out: int) -> tuple[str, ...]:
    """The channel names of an ``n_out``-output plant: the full car's for 8, else ``y0 …``."""
    return FULL_CAR_OUTPUTS if n_out == len(FULL_CAR_OUTPUTS) else tuple(f"y{i}" for i in range(n_out))


def select(selection, names: Sequence[str], what: str = "channels") -> tuple[int, ...]:
    """Channel indices of ``selection`` (see the module docstring) among ``names``.

    Raises ValueError naming ``what`` and the allowed names when a channel is unknown, repeated,
    or the selection is empty."""
    names = tuple(names)
    if isinstance(selection, str):
        if selection == "all":
            return tuple(range(len(names)))
        idx = tuple(i for i, n in enumerate(names) if n.startswith(selection + "_"))
        if not idx:
            raise ValueError(f"{what}: no channel in group {selection!r}; channels: {list(names)}, "
                             "or 'all', or a prefix such as 'sprung' / 'unsprung'")
        return idx
    if isinstance(selection, np.ndarray) and selection.ndim != 1:
        raise ValueError(f"{what}: a selection is a group name or a list of channels, got an array of shape {selection.shape}")
    out = []
    for item in selection:
        if isinstance(item, str):
            if item not in names:
                raise ValueError(f"{what}: unknown channel {item!r}; channels: {list(names)}")
            out.append(names.index(item))
        elif isinstance(item, (int, np.integer)) and not isinstance(item, (bool, np.bool_)):
            if not 0 <= int(item) < len(names):
                raise ValueError(f"{what}: channel index {item} out of range 0..{len(names) - 1}")
            out.append(int(item))
        else:
            raise ValueError(f"{what}: a channel is a name {list(names)} or an index, got {item!r}")
    if not out:
        raise ValueError(f"{what}: select at least one channel")
    if len(set(out)) != len(out):
        raise ValueError(f"{what}: a channel is selected twice: {[names[i] for i in out]}")
    return tuple(out)


def reference_mix(reference, names: Sequence[str]) -> np.ndarray:
    """The mixing matrix ``(n_out, n_ref)`` of a reference setting: a selection (one column per
    chosen channel, a 1 in its row) or a numeric ``(n_out, n_ref)`` array (finite) as given."""
    names = tuple(names)
    if isinstance(reference, str) or (
        not isinstance(reference, np.ndarray) and isinstance(reference, Sequence)
        and all(isinstance(x, (str, int, np.integer)) for x in reference)
    ):
        idx = select(reference, names, "reference")
        mix = np.zeros((len(names), len(idx)))
        mix[list(idx), np.arange(len(idx))] = 1.0
        return mix
    mix = np.asarray(reference, float)
    if mix.ndim != 2 or mix.shape[0] != len(names) or mix.shape[1] < 1 or not np.all(np.isfinite(mix)):
        raise ValueError(f"reference: a mixing matrix must be a finite ({len(names)}, n_ref) array, got shape {mix.shape}")
    return mix
