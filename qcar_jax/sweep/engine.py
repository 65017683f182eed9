"""Run a validated sweep: stages → phases → batches → memory-bounded chunks.

``run_sweep(sweep, max_memory=2e9)`` builds the sweep's stage (by name, from
:mod:`qcar_jax.sweep.registry`), plans every batch first (so an impossible memory budget is
reported before any work), then runs each batch in chunks of configurations sized so that
``chunk · config_bytes + groups_in_chunk · group_bytes ≤ max_memory``. Chunks of one batch
have equal sizes (the last is padded with repeats of its final job, results discarded), and
their group arrays are padded to the same count, so each batch compiles once.

Returns a :class:`SweepResult`: one row of values per configuration (``rows``), the stage
(for full traces of the best few), timings and chunking facts. No outputs are written here.
"""

from __future__ import annotations

import dataclasses
import importlib
import math
import time

import jax
import jax.numpy as jnp
import numpy as np

from qcar_jax.sweep.config import Sweep
from qcar_jax.sweep.execution import Executor
from qcar_jax.sweep.progress import Progress
from qcar_jax.sweep.registry import STAGES

__all__ = ["DEFAULT_MAX_MEMORY", "SweepResult", "make_stage", "plan_chunks", "run_sweep"]

DEFAULT_MAX_MEMORY = 2_000_000_000


@dataclasses.dataclass
class SweepResult:
    """Everything a sweep computed (see the module docstring)."""

    sweep: Sweep
    stage: object
    rows: dict
    timings: dict
    chunks: list
    dtype: str


def make_stage(sweep: Sweep, dtype, tap_strategy: str | None = None):
    """The stage object of ``sweep.stage`` (imported lazily from the registry)."""
    info = STAGES[sweep.stage]
    mod, _, attr = info.runner.partition(":")
    return getattr(importlib.import_module(mod), attr)(sweep, dtype, tap_strategy)


def _split(jobs: np.ndarray, size: int) -> list[np.ndarray]:
    n_chunks = max(1, math.ceil(len(jobs) / size))
    size = math.ceil(len(jobs) / n_chunks)
    return [jobs[i : i + size] for i in range(0, len(jobs), size)]


def split_batch(batch, size: int) -> list[np.ndarray]:
    """Chunks of ``batch.jobs`` of at most ``size`` (single-group chunks when ``group_pure``)."""
    if not batch.group_pure:
        return _split(batch.jobs, size)
    out = []
    for g in dict.fromkeys(batch.groups.tolist()):
        out += _split(batch.jobs[batch.groups == g], size)
    return out


def _size(b: float) -> str:
    for unit, f in (("GB", 1e9), ("MB", 1e6), ("kB", 1e3)):
        if b >= f:
            return f"{b / f:.3g}{unit}"
    return f"{b:.0f}B"


def plan_chunks(batch, budget: float, max_chunk: int) -> tuple[int, int]:
    """Largest chunk size C (and the padded group count) whose estimate fits ``budget`` bytes.

    Raises ValueError when even one configuration does not fit.
    """
    order = batch.groups
    max_chunk = min(max_chunk, batch.max_chunk)

    def groups_needed(c):
        if batch.group_pure:
            return 1
        return max(len(set(order[ch].tolist())) for ch in _split(np.arange(len(order)), c))

    def fits(c):
        return c * batch.config_bytes + groups_needed(c) * batch.group_bytes <= budget

    hi = max(1, min(max_chunk, len(order)))
    if not fits(1):
        need = batch.config_bytes + batch.group_bytes
        raise ValueError(f"--max-memory {_size(budget)} is too small for {batch.label}: one configuration "
                         f"needs about {_size(need)} (signals {_size(batch.group_bytes)} + state)")
    lo = 1
    while lo < hi:
        mid = (lo + hi + 1) // 2
        if fits(mid):
            lo = mid
        else:
            hi = mid - 1
    return lo, groups_needed(lo)


def run_sweep(sweep: Sweep, *, max_memory: float = DEFAULT_MAX_MEMORY, quiet: bool = True,
              tap_strategy: str | None = None, progress_stream=None, executor: Executor | None = None) -> SweepResult:
    """Run every configuration of ``sweep``; see the module docstring (``executor``: devices,
    resume records, processes — :mod:`qcar_jax.sweep.execution`; default one device)."""
    executor = executor or Executor()
    precision = sweep.config["precision"]
    if precision == "float64" and not jax.config.jax_enable_x64:
        jax.config.update("jax_enable_x64", True)
    dtype = jnp.float64 if precision == "float64" else jnp.float32
    t_start = time.perf_counter()
    stage = make_stage(sweep, dtype, tap_strategy)
    phases = stage.phases()
    total = sum(p.work for p in phases)
    progress = Progress(total, quiet=quiet, stream=progress_stream)
    timings: dict[str, float] = {"setup_s": time.perf_counter() - t_start}
    chunk_log = []
    max_chunk = sweep.engine_spec.max_chunk
    done_work = 0.0
    try:
        for phase in phases:
            t0 = time.perf_counter()
            batches = phase.make_batches()
            plans = [executor.plan(b, max_memory, max_chunk) for b in batches]
            results: dict[str, np.ndarray] = {}
            for b, (size, g_max) in zip(batches, plans):
                chunks = split_batch(b, size)
                size = executor.padded_size(b, max(len(ch) for ch in chunks))
                for ch in chunks:
                    real = len(ch)
                    padded = np.concatenate([ch, np.repeat(ch[-1:], size - real)]) if real < size else ch
                    base = done_work
                    label = f"{phase.name}: {b.label} ({real} configs)"
                    progress.update(base, label, force=True)

                    def on_segment(k, n, base=base, real=real, label=label):
                        progress.update(base + real * k, label)

                    tc = time.perf_counter()
                    res = executor.run_chunk(b, ch, padded, g_max, on_segment)
                    chunk_log.append(executor.log({"phase": phase.name, "batch": b.label, "kernel": b.kernel, "configs": real, "padded_to": int(size),
                                      "groups": int(g_max), "samples": b.n_samples,
                                      "seconds": round(time.perf_counter() - tc, 3)}))
                    for k, v in res.items():
                        v = np.asarray(v)[:real]
                        if k not in results:
                            results[k] = np.full((phase.n_jobs,) + v.shape[1:], np.nan if v.dtype.kind == "f" else 0, v.dtype)
                        results[k][ch] = v
                    done_work = base + real * b.n_samples
                    progress.update(done_work, label)
            phase.done(executor.gather(results))
            timings[f"{phase.name}_s"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        rows = stage.rows() if executor.is_writer else {}
        timings["wiener_s"] = time.perf_counter() - t0
    finally:
        progress.close()
    timings["total_s"] = time.perf_counter() - t_start
    return SweepResult(sweep, stage, rows, timings, chunk_log, precision)
