"""Streaming metrics of a sweep, accumulated block by block inside the scan.

No ``(configs × samples)`` error trace is kept. Each block of errors updates

* ``block_e2 (C, n_blocks, P)``: Σ e² per block of ``window`` samples (0.1 s by default) —
  the convergence time is computed from these exactly as
  :func:`qcar_jax.metrics.convergence_time_s` does from the full trace;
* ``final_e2 (C, P)``: Σ e² over the last ``final`` samples (:func:`~qcar_jax.metrics.rms_error_pct`);
* ``final_env (C, P)``: Σ over the last ``final`` samples of the error's power envelope
  (e² through the 2-pole 0.3 Hz Butterworth of :func:`~qcar_jax.metrics.db_reduction`). The
  envelope is linear in e², so that sum is ``Σ_m e²_m · c[n−1−m]`` with a fixed weight
  sequence ``c`` (:func:`envelope_weights`): exact, and streaming;
* ``finite (C,)``: no non-finite error so far (:func:`~qcar_jax.metrics.diverged`).

:class:`Accumulator` is hashable (a static argument of jitted code) and callable with the
signature the fast kernels use, ``accumulate(acc, k0, error_block (C, T, P), aux) -> acc``,
for any block length ``T ≤ window`` (the plain scan uses the same one). ``k0`` is the block's
first sample index; samples at or beyond ``n`` are ignored.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import scipy.signal

__all__ = ["Acc", "Accumulator", "convergence_from_blocks", "envelope_weights", "finish"]

def _metric_default(fn_name: str, arg: str, fallback):
    """A default of :mod:`qcar_jax.metrics` (the single definition of every metric)."""
    import inspect

    from qcar_jax import metrics

    try:
        return inspect.signature(getattr(metrics, fn_name)).parameters[arg].default
    except (AttributeError, KeyError):  # pragma: no cover
        return fallback


ENV_CUTOFF_HZ = _metric_default("db_reduction", "cutoff_hz", 0.3)  # thesis §5.2.3
ENV_ORDER = _metric_default("db_reduction", "order", 2)
SMOOTH_S = _metric_default("convergence_time_s", "window_s", 5.0)
TOL_DB = _metric_default("convergence_time_s", "tol_db", 3.0)
BLOCK_S = _metric_default("convergence_time_s", "block_s", 0.1)


class Acc(NamedTuple):
    """Accumulated error statistics of C configurations (see the module docstring)."""

    block_e2: jax.Array
    final_e2: jax.Array
    final_env: jax.Array
    finite: jax.Array


@functools.lru_cache(maxsize=32)
def envelope_weights(n: int, final: int, fs: float, cutoff_hz: float = ENV_CUTOFF_HZ, order: int = ENV_ORDER) -> np.ndarray:
    """``c (m,)`` with ``Σ_{k=n−F}^{n−1} env_k = Σ_j e²_{n−1−j} · c_j`` (float64).

    ``env = h ∗ e²`` (zero initial state), so ``c_j = s_j`` for ``j < F`` and
    ``c_j = s_j − s_{j−F}`` beyond, ``s`` the step response of the envelope filter; the
    sequence is cut where it falls below 1e-15 of its peak (the filter's memory).
    """
    F = max(1, min(final, n))
    sos = scipy.signal.butter(order, cutoff_hz, fs=fs, output="sos")
    m = n
    # step response up to where the impulse response has died out (or n)
    length = min(n, F + int(60 * fs / cutoff_hz) + 10)
    s = scipy.signal.sosfilt(sos, np.ones(length))
    c = s.copy()
    c[F:] = s[F:] - s[: length - F]
    tail = np.flatnonzero(np.abs(c) > 1e-15 * np.max(np.abs(c)))
    m = int(tail[-1]) + 1 if tail.size else 1
    return np.ascontiguousarray(c[: max(m, min(F, length))])


@dataclasses.dataclass(frozen=True)
class Accumulator:
    """Block-wise accumulator of the streaming metrics.

    Attributes:
      n: run length in samples. window: samples per convergence block (every accumulated
      block must be ≤ this). final: final-window length (clipped to ``n``). fs: sample rate
      [Hz] (for the envelope weights). paths: error paths (2: [sprung, unsprung]).
    """

    n: int
    window: int
    final: int
    fs: float = 1000.0
    paths: int = 2

    @property
    def n_blocks(self) -> int:
        return -(-self.n // self.window)

    @property
    def final_len(self) -> int:
        return max(1, min(self.final, self.n))

    def weights(self) -> np.ndarray:
        return envelope_weights(self.n, self.final, float(self.fs))

    def init(self, n_configs: int, dtype) -> Acc:
        z = jnp.zeros((n_configs, self.paths), dtype)
        return Acc(
            block_e2=jnp.zeros((n_configs, self.n_blocks, self.paths), dtype),
            final_e2=z,
            final_env=z,
            finite=jnp.ones((n_configs,), bool),
        )

    def __call__(self, acc: Acc, k0, error_block, aux=None) -> Acc:
        """Add one block ``error_block (C, T, P)`` [or ``(C, T)`` for one path] starting at ``k0``."""
        e = error_block if error_block.ndim == 3 else error_block[..., None]
        T = e.shape[1]
        if T > self.window:
            raise ValueError(f"block length {T} must be <= the accumulator window {self.window}")
        dtype = acc.final_e2.dtype
        k = k0 + jnp.arange(T)
        valid = (k < self.n)[None, :, None]
        e2 = jnp.where(valid, e * e, 0.0).astype(dtype)
        finite = acc.finite & jnp.all(jnp.isfinite(e) | ~valid, axis=(1, 2))
        # convergence blocks: a block of T ≤ window samples touches at most two
        w0 = k0 // self.window
        first = ((k // self.window) == w0)[None, :, None]
        s0 = jnp.sum(jnp.where(first, e2, 0.0), axis=1)
        s1 = jnp.sum(jnp.where(first, 0.0, e2), axis=1)
        w1 = jnp.minimum(w0 + 1, self.n_blocks - 1)
        blk = acc.block_e2
        blk = jax.lax.dynamic_update_slice_in_dim(blk, jax.lax.dynamic_slice_in_dim(blk, w0, 1, 1) + s0[:, None, :], w0, 1)
        blk = jax.lax.dynamic_update_slice_in_dim(blk, jax.lax.dynamic_slice_in_dim(blk, w1, 1, 1) + s1[:, None, :], w1, 1)
        in_final = (k >= self.n - self.final_len)[None, :, None]
        fin = acc.final_e2 + jnp.sum(jnp.where(in_final, e2, 0.0), axis=1)
        # envelope weights c[n-1-k] (zero outside the table)
        c = jnp.asarray(self.weights(), dtype)
        j = self.n - 1 - k
        cw = jnp.where((j >= 0) & (j < c.shape[0]), c[jnp.clip(j, 0, c.shape[0] - 1)], 0.0)
        env = acc.final_env + jnp.einsum("ctp,t->cp", e2, cw)
        return Acc(blk, fin, env, finite)


def convergence_from_blocks(block_mean_e2: np.ndarray, final_power: np.ndarray, window: int, fs: float,
                            smooth_s: float = SMOOTH_S, tol_db: float = TOL_DB) -> np.ndarray:
    """:func:`qcar_jax.metrics.convergence_time_s` from per-block mean e² (numpy).

    ``block_mean_e2 (C, n_blocks, P)`` over *full* blocks of ``window`` samples,
    ``final_power (C, P)`` mean e² over the final window -> ``(C, P)`` seconds (NaN if the
    run is too short for the smoothing window).
    """
    half = max(1, round(smooth_s * fs / window / 2))
    nb = block_mean_e2.shape[1]
    if nb < 2 * half + 1:
        return np.full(final_power.shape, np.nan)
    cs = np.cumsum(np.concatenate([np.zeros_like(block_mean_e2[:, :1]), block_mean_e2], axis=1), axis=1)
    smooth = (cs[:, 2 * half + 1:] - cs[:, : nb - 2 * half]) / (2 * half + 1)
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio_db = 10.0 * np.log10(smooth / final_power[:, None, :])
    bad = ~(np.abs(ratio_db) <= tol_db)
    idx = np.arange(smooth.shape[1])[None, :, None]
    last_bad = np.max(np.where(bad, idx, -1), axis=1)
    t_blocks = np.where(last_bad < 0, 0, last_bad + half + 1)
    return t_blocks * (window / fs)


def finish(acc: Acc, accumulator: Accumulator, final_desired_e2, final_desired_env, *,
           smooth_s: float = SMOOTH_S) -> dict[str, np.ndarray]:
    """Per-path metrics from an accumulator (numpy, eager).

    Args:
      acc: the :class:`Acc` of C configurations. accumulator: the :class:`Accumulator` that
        filled it.
      final_desired_e2: ``(C, P)`` Σ desired² over the final window (the delayed desired
        signal for control; the plant response for identification).
      final_desired_env: ``(C, P)`` Σ of the desired signal's power envelope over it.

    Returns ``(C, P)`` arrays ``rms_error_pct``, ``db_reduction``, ``convergence_time_s``
    (as :mod:`qcar_jax.metrics`; ``smooth_s`` its ``window_s``), the ``(C, n_blocks, P)`` block mean error power
    ``block_power`` and the ``(C,)`` flag ``diverged``. Metrics of a diverged configuration
    are NaN except ``rms_error_pct`` (kept as computed, possibly inf/NaN).
    """
    blk = np.asarray(acc.block_e2, float)
    fin = np.asarray(acc.final_e2, float)
    env = np.asarray(acc.final_env, float)
    finite = np.asarray(acc.finite, bool)
    d2 = np.asarray(final_desired_e2, float)
    denv = np.asarray(final_desired_env, float)
    W = accumulator.window
    full = accumulator.n // W
    final_power = fin / accumulator.final_len
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        rms = 100.0 * np.sqrt(fin / d2)
        dbr = 10.0 * np.log10(denv / env)
        conv = convergence_from_blocks(blk[:, :full] / W, final_power, W, accumulator.fs, smooth_s)
    diverged = ~finite | np.any(~(fin <= d2), axis=1)  # NaN-safe: NaN compares False
    nan = np.where(diverged[:, None], np.nan, 1.0)
    counts = np.full(accumulator.n_blocks, float(W))
    counts[-1] = accumulator.n - W * (accumulator.n_blocks - 1)
    return {
        "rms_error_pct": rms,
        "db_reduction": dbr * nan,
        "convergence_time_s": conv * nan,
        "block_power": blk / counts[None, :, None],
        "diverged": diverged,
    }


def desired_window_sums(d: np.ndarray, n: int, final: int, fs: float, delay: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """``(Σ d_Δ², Σ env(d_Δ))`` over the final window of ``d`` delayed by ``delay`` samples,
    ``d (n, P)`` float64 -> two ``(P,)`` arrays (for :func:`finish`)."""
    F = max(1, min(final, n))
    dd = np.zeros_like(d[:n])
    if delay < n:
        dd[delay:] = d[: n - delay]
    s2 = np.sum(dd[n - F:] ** 2, axis=0)
    c = envelope_weights(n, final, float(fs))
    m = c.shape[0]
    tail = dd[n - m:][::-1] ** 2  # e²_{n-1-j}, j = 0..m-1
    return s2, c @ tail
