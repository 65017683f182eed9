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
import time

import jax
import jax.numpy as jnp
import numpy as np

from qcar_jax.sweep.chunks import split_batch
from qcar_jax.sweep.config import Sweep
from qcar_jax.sweep.execution import Executor
from qcar_jax.sweep.progress import Progress
from qcar_jax.sweep.protocol import Stage, missing_members
from qcar_jax.sweep.registry import STAGES

__all__ = ["DEFAULT_MAX_MEMORY", "SweepResult", "make_stage", "run_sweep"]

DEFAULT_MAX_MEMORY = 2_000_000_000


@dataclasses.dataclass
class SweepResult:
    """Everything a sweep computed (see the module docstring)."""

    sweep: Sweep
    stage: Stage
    rows: dict
    timings: dict
    chunks: list
    dtype: str


def make_stage(sweep: Sweep, dtype, tap_strategy: str | None = None) -> Stage:
    """The stage object of ``sweep.stage`` (its runner imported lazily from the registry)."""
    info = STAGES[sweep.stage]
    mod, _, attr = info.runner.partition(":")
    stage = getattr(importlib.import_module(mod), attr)(sweep, dtype, tap_strategy)
    missing = missing_members(stage)
    if missing:  # a stage registered without the whole protocol: say so now, not mid-output
        raise TypeError(f"stage {sweep.stage!r}: {info.runner} made a {type(stage).__name__}, which lacks "
                        f"{', '.join(missing)} of qcar_jax.sweep.protocol.Stage")
    return stage


def run_sweep(sweep: Sweep, *, max_memory: float = DEFAULT_MAX_MEMORY, quiet: bool = True,
              tap_strategy: str | None = None, progress_stream=None, executor: Executor | None = None) -> SweepResult:
    """Run every configuration of ``sweep``; see the module docstring (``executor``: devices,
    resume records, processes — :mod:`qcar_jax.sweep.execution`; default one device).

    A ``precision: float64`` sweep needs JAX's x64 mode on already (a process-wide flag this
    function leaves alone; ``qcar sweep`` sets it): a ValueError says so otherwise."""
    executor = executor or Executor()
    precision = sweep.config["precision"]
    if precision == "float64" and not jax.config.jax_enable_x64:  # a global flag: the command's to set
        raise ValueError("precision float64 needs jax_enable_x64: call jax.config.update('jax_enable_x64', True) "
                         "before any array, or run `qcar sweep --precision float64`")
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
