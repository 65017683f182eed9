"""Array shapes of the core's signatures, as plain annotated aliases (no extra dependency).

Each alias is ``Annotated[jax.Array, "(shape)"]``: a ``jax.Array`` to a type checker, with the
shape written the way the docstrings write it. Axis names: ``n`` samples, ``n_taps`` (N or L)
filter taps, ``L_id`` taps of an identified model, ``n_states`` plant states, ``p`` a
prewhitening filter's order. A path axis of 2 is always ordered [sprung, unsprung].
Inputs are annotated with the same aliases; anything ``jnp.asarray`` accepts is taken.
"""

from __future__ import annotations

from typing import Annotated

import jax

__all__ = [
    "Columns",
    "FeedThrough",
    "InputMatrix",
    "Models",
    "OutputMatrix",
    "PathPair",
    "PathSignals",
    "PathWeights",
    "PerColumn",
    "Scalar",
    "Signal",
    "StateMatrix",
    "StateVector",
    "Weights",
]

Scalar = Annotated[jax.Array, "()"]
"""One number (e.g. a step, a leak, an int sample index)."""

Signal = Annotated[jax.Array, "(n,)"]
"""One time series, a sample per entry (excitation [m/s], reference r [G], drive u [m/s])."""

PathSignals = Annotated[jax.Array, "(n, 2)"]
"""Two time series, [sprung, unsprung] per sample (accelerations [G], errors, filtered references)."""

Columns = Annotated[jax.Array, "(n,) | (n, c)"]
"""A time series, or c of them as columns ([sprung, unsprung] when c = 2): what a metric takes."""

PerColumn = Annotated[jax.Array, "() | (c,)"]
"""A metric of :data:`Columns`: one number, or one per column."""

PathPair = Annotated[jax.Array, "(2,)"]
"""One value per path [sprung, unsprung] (steps μ, powers, metrics)."""

Weights = Annotated[jax.Array, "(n_taps,)"]
"""One FIR filter, newest tap first (an LMS model of one path, the FxLMS controller W)."""

PathWeights = Annotated[jax.Array, "(2, n_taps)"]
"""An FIR filter per path [sprung, unsprung] (the LMS models of both paths)."""

Models = Annotated[jax.Array, "(2, L_id)"]
"""The identified plant models P̂_i [sprung, unsprung] an FxLMS run filters its reference with [G per m/s]."""

StateMatrix = Annotated[jax.Array, "(n_states, n_states)"]
InputMatrix = Annotated[jax.Array, "(n_states, 1)"]
OutputMatrix = Annotated[jax.Array, "(2, n_states)"]
FeedThrough = Annotated[jax.Array, "(2, 1)"]
StateVector = Annotated[jax.Array, "(n_states,)"]
