"""The plain vmapped scans of a sweep: many configurations, one ``lax.scan`` over time.

Each configuration runs the per-sample :func:`qcar_jax.lms.step` / :func:`qcar_jax.fxlms.step`
of the algorithms module (so a sweep row equals an individual run); the configurations of a
chunk are ``vmap``-ed. Signals are shared by *groups* (a seed × plant × signal-settings
combination): a chunk holds ``G`` groups' signals and each configuration names its group, so
seeds and plant parameters vmap together with step sizes, leakage, delays and tap counts.

Time is processed in blocks of ``T`` samples (the block's inputs are gathered once, the
errors of the block go to the streaming :class:`~qcar_jax.sweep.accumulate.Accumulator`)
and blocks in segments of ``S`` samples, one jitted call each, state in → state out, so the
caller can report progress between segments; segment by segment equals one shot.

``n_taps`` here is the (padded) filter length; each configuration's ``n_active`` masks the
taps beyond its own length (exactly an ``n_active``-tap filter).
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp

from qcar_jax import fxlms, lms

__all__ = [
    "FxConfigs",
    "FxGroups",
    "FxPlants",
    "IdConfigs",
    "IdGroups",
    "fx_segment",
    "id_init",
    "id_segment",
    "plan_blocks",
    "run_segments",
]


def plan_blocks(n: int, window: int, block: int, segment: int) -> tuple[int, int]:
    """Block length ``T`` (divides both ``n`` and ``window``, ≤ ``block``) and segment
    length ``S`` (a multiple of ``T`` dividing ``n``, near ``segment``)."""
    import math

    g = math.gcd(n, window)
    T = max(d for d in range(1, min(block, g) + 1) if g % d == 0)
    nb = n // T
    target = max(1, segment // T)
    best = max(d for d in _divisors(nb) if d <= target) if target < nb else nb
    if best < max(1, target // 8):
        best = nb  # n has no convenient divisor: one segment
    return T, best * T


def _divisors(m: int) -> list[int]:
    out = []
    i = 1
    while i * i <= m:
        if m % i == 0:
            out.append(i)
            out.append(m // i)
        i += 1
    return sorted(set(out))


def _take_block(arr, k0, T, axis=1):
    """``arr[:, k0:k0+T]`` along ``axis`` (dynamic start)."""
    return jax.lax.dynamic_slice_in_dim(arr, k0, T, axis=axis)


# --------------------------------------------------------------------------- identification
class IdGroups(NamedTuple):
    """Signals of G groups: excitation ``x (G, n)`` [m/s], plant response ``d (G, n, 2)`` [G]."""

    x: jax.Array
    d: jax.Array


class IdConfigs(NamedTuple):
    """Per configuration (leading axis C): ``group (C,)`` int, ``sched (C,)`` int row of the
    schedule table, and the :class:`qcar_jax.lms.LMSParams` of both paths (fields ``(C, 2, ...)``)."""

    group: jax.Array
    sched: jax.Array
    params: lms.LMSParams


def id_init(n_configs: int, n_taps: int, dtype) -> lms.LMSState:
    s = lms.init(n_taps, dtype)
    return jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (n_configs, 2) + a.shape), s)


@functools.partial(jax.jit, static_argnames=("m", "T", "accumulate"))
def id_segment(state, acc, k_start, groups: IdGroups, cfg: IdConfigs, table, *, m: int, T: int, accumulate: Callable):
    """Advance C identifications by ``m`` samples from ``k_start`` (``m`` a multiple of ``T``)."""
    step = jax.vmap(jax.vmap(lms.step, in_axes=(0, (None, 0), 0)), in_axes=(0, (0, 0), 0))

    def block(carry, b):
        st, ac = carry
        k0 = k_start + b * T
        x = _take_block(groups.x, k0, T)[cfg.group]  # (C, T)
        d = _take_block(groups.d, k0, T)[cfg.group]  # (C, T, 2)
        mult = _take_block(table, k0, T)[cfg.sched]  # (C, T)

        def sample(s, inp):
            xk, dk, mk = inp
            p = cfg.params._replace(mu=cfg.params.mu * mk[:, None])
            s, out = step(s, (xk, dk), p)
            return s, out.error

        st, err = jax.lax.scan(sample, st, (x.T, jnp.swapaxes(d, 0, 1), mult.T))
        ac = accumulate(ac, k0, jnp.swapaxes(err, 0, 1), None)
        return (st, ac), None

    (state, acc), _ = jax.lax.scan(block, (state, acc), jnp.arange(m // T))
    return state, acc


# --------------------------------------------------------------------------- control
class FxGroups(NamedTuple):
    """Signals of G groups (the desired-side arrays are front-padded with ``pad`` zeros so a
    delay Δ ≤ pad reads ``d[k − Δ]`` as ``dpad[k + pad − Δ]``).

    ``reference (G, n)`` r; ``regressor (G, n, 2)`` f_i (or the whitened v_i); ``dpad (G,
    pad + n, 2)`` desired [G]; ``tpad`` the adaptation target's source (d, or A_i ∗ d);
    ``envpad`` the desired power envelope (for power normalisation; zeros if unused).
    """

    reference: jax.Array
    regressor: jax.Array
    dpad: jax.Array
    tpad: jax.Array
    envpad: jax.Array


class FxPlants(NamedTuple):
    """The plant in the loop per sample, for a drifting rig (``plant.drift``): ``seg (G, n)`` each
    group's segment at sample k, and its segments' matrices ``A (G, S, nx, nx)``, ``B (G, S, nx)``,
    ``C (G, S, 2, nx)``, ``D (G, S, 2)`` (a constant group: one segment)."""

    seg: jax.Array
    A: jax.Array
    B: jax.Array
    C: jax.Array
    D: jax.Array


class FxConfigs(NamedTuple):
    """Per configuration (leading axis C): ``group``, ``sched`` (int), ``delay`` Δ (int),
    ``floor (C, 2)`` power-normalisation floors per path [G²] (0 = off), and :class:`qcar_jax.fxlms.FxLMSParams`."""

    group: jax.Array
    sched: jax.Array
    delay: jax.Array
    floor: jax.Array
    params: fxlms.FxLMSParams


@functools.partial(jax.jit, static_argnames=("m", "T", "pad", "variant", "accumulate"))
def fx_segment(state, acc, k_start, groups: FxGroups, cfg: FxConfigs, table, tv: FxPlants | None = None, *, m: int, T: int,
               pad: int, variant: str, accumulate: Callable):
    """Advance C FxLMS runs by ``m`` samples from ``k_start`` (``m`` a multiple of ``T``); ``tv``
    (None: each configuration's constant plant of ``cfg.params``) the plants per sample."""
    step = jax.vmap(functools.partial(fxlms.step, variant=variant))
    dtype = groups.reference.dtype

    def delayed_block(arr, k0):
        # (C, T, 2): arr[g_c, k0 + pad - Δ_c : ... + T]
        return jax.vmap(lambda g, dl: jax.lax.dynamic_slice_in_dim(arr[g], k0 + pad - dl, T, axis=0))(cfg.group, cfg.delay)

    def block(carry, b):
        st, ac = carry
        k0 = k_start + b * T
        r = _take_block(groups.reference, k0, T)[cfg.group]  # (C, T)
        reg = _take_block(groups.regressor, k0, T)[cfg.group]  # (C, T, 2)
        dd = delayed_block(groups.dpad, k0)
        tg = delayed_block(groups.tpad, k0)
        env = delayed_block(groups.envpad, k0)
        fl = cfg.floor[:, None, :]
        scale = jnp.where(fl > 0, 1.0 / jnp.maximum(env, jnp.where(fl > 0, fl, 1.0)), jnp.ones_like(env)).astype(dtype)
        mult = _take_block(table, k0, T)[cfg.sched]  # (C, T)

        def sample(s, inp):
            rk, fk, dk, tk, sk, mk = inp[:6]
            p = cfg.params._replace(mu=cfg.params.mu * mk[:, None])
            if tv is not None:  # the plant each configuration's group has at this sample
                g, sg = cfg.group, inp[6]
                p = p._replace(A=tv.A[g, sg], B=tv.B[g, sg], C=tv.C[g, sg], D=tv.D[g, sg])
            s, out = step(s, (rk, fk, dk, tk, sk), p)
            return s, out.error

        xs = (r.T, jnp.swapaxes(reg, 0, 1), jnp.swapaxes(dd, 0, 1), jnp.swapaxes(tg, 0, 1), jnp.swapaxes(scale, 0, 1), mult.T)
        if tv is not None:
            xs = xs + (_take_block(tv.seg, k0, T)[cfg.group].T,)
        st, err = jax.lax.scan(sample, st, xs)
        ac = accumulate(ac, k0, jnp.swapaxes(err, 0, 1), None)
        return (st, ac), None

    (state, acc), _ = jax.lax.scan(block, (state, acc), jnp.arange(m // T))
    return state, acc


def run_segments(segment_fn, state, acc, n: int, S: int, on_segment=None, **kw):
    """Call ``segment_fn(state, acc, k_start, m=S, **kw)`` over ``[0, n)``; ``on_segment(done, n)``
    after each (progress). Returns the final ``(state, acc)``."""
    k = 0
    while k < n:
        m = min(S, n - k)
        state, acc = segment_fn(state, acc, jnp.asarray(k, jnp.int32), m=m, **kw)
        k += m
        if on_segment is not None:
            jax.block_until_ready(acc)
            on_segment(k, n)
    return state, acc
