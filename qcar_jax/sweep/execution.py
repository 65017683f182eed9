"""How the engine's chunks run: on this process's devices, recorded for ``--resume``, and —
with ``--distributed`` — only this process's share, exchanged at the end of each phase.

:func:`qcar_jax.sweep.engine.run_sweep` asks its executor to ``plan`` and ``padded_size``
each batch's chunks, calls ``run_chunk`` for every chunk in the phase's deterministic order
(it returns the chunk's per-job results: computed, loaded from a record, or ``{}`` for a
chunk another process runs), ``log`` for the chunk log entry, and ``gather`` before handing
the phase's results on. The default :class:`Executor` (one process, one device, nothing
recorded) is exactly the engine's own loop. See docs/scaling.md.

``add_arguments`` is cheap (no JAX import): ``qcar sweep``'s scaling options.
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np

__all__ = ["Executor", "add_arguments", "make_executor"]


def add_arguments(p: argparse.ArgumentParser) -> None:
    """``--devices``, ``--resume`` and the ``--distributed`` options of ``qcar sweep``."""
    g = p.add_argument_group("scaling (docs/scaling.md)")
    g.add_argument("--devices", type=int, metavar="N",
                   help="split each chunk's configurations over the first N local devices (default: all visible)")
    g.add_argument("--resume", action="store_true",
                   help="continue an interrupted run in the run directory without redoing its finished chunks")
    g.add_argument("--distributed", action="store_true",
                   help="one of several processes (jax.distributed): each runs its share of the chunks, process 0 writes")
    g.add_argument("--coordinator", metavar="HOST:PORT", help="with --distributed: process 0's address (else $JAX_COORDINATOR_ADDRESS or auto-detected)")
    g.add_argument("--num-processes", type=int, metavar="P", help="with --distributed: process count (else $JAX_NUM_PROCESSES or auto-detected)")
    g.add_argument("--process-id", type=int, metavar="I", help="with --distributed: this process's id 0..P-1 (else $JAX_PROCESS_ID or auto-detected)")
    g.add_argument("--distributed-timeout", type=int, default=300, metavar="S",
                   help="with --distributed: seconds to wait for the other processes at start-up (default 300)")


class Executor:
    """Runs chunks; see the module docstring.

    Args:
      mesh: a 1-D :class:`jax.sharding.Mesh` over this process's devices (None: one device).
      store: a :class:`qcar_jax.sweep.resume.ChunkStore` (None: nothing recorded).
      comm: a :class:`qcar_jax.sweep.distributed.Comm` (None: one process).
    """

    def __init__(self, mesh=None, store=None, comm=None):
        self.mesh = mesh
        self.store = store
        self.comm = comm
        self.rank = comm.rank if comm else 0
        self.size = comm.size if comm else 1
        self.n_devices = mesh.size if mesh is not None else 1
        self.is_writer = self.rank == 0
        self._phase = 0
        self._chunk = 0
        self._mine: list = []  # (chunk, jobs, results, seconds, log info) run or loaded here in this phase
        self._remote_logs: dict = {}
        self._info: dict = {}
        self.quiet = True

    # ---- planning
    def plan(self, batch, budget: float, max_chunk: int) -> tuple[int, int]:
        from qcar_jax.sweep import sharding
        from qcar_jax.sweep.chunks import plan_chunks

        try:
            if self.mesh is None:
                return plan_chunks(batch, budget, max_chunk)
            return sharding.plan(batch, budget, max_chunk, self.n_devices)
        except ValueError:
            if self.store is not None and self.store.wrote and not self.store.resume:
                self.store.discard()  # bad input found in a later phase: leave no records behind
            raise

    def padded_size(self, batch, size: int) -> int:
        from qcar_jax.sweep import sharding

        if self.mesh is None or not sharding.shardable(batch):
            return size
        return sharding.padded_size(size, self.n_devices)

    # ---- running
    def run_chunk(self, batch, jobs: np.ndarray, padded: np.ndarray, g_max: int, on_segment) -> dict:
        """Per-job results ``{name: (len(jobs), ...)}`` of one chunk (computed, or loaded from
        its resume record), or ``{}`` when another process runs it."""
        k = self._chunk
        self._chunk += 1
        owner = k % self.size
        self._info = {"chunk": k}
        if self.size > 1:
            self._info["process"] = owner
        if owner != self.rank:
            self._info["seconds"] = None  # filled in by gather
            return {}
        t0 = time.perf_counter()
        label = batch.label
        res = self.store.load(self._phase, k, jobs, self._phase_label(label)) if self.store is not None else None
        if res is not None:
            self._info["resumed"] = True
        else:
            res = self._compute(batch, padded, g_max, on_segment)
            res = {name: np.asarray(v)[: len(jobs)] for name, v in res.items()}
            if self.store is not None:
                self.store.save(self._phase, k, jobs, self._phase_label(label), res)
        if self.size > 1:
            self._mine.append((k, np.asarray(jobs), res, round(time.perf_counter() - t0, 3), dict(self._info)))
        return res

    def _phase_label(self, batch_label: str) -> str:
        return f"{self._phase}:{batch_label}"

    def _compute(self, batch, padded, g_max, on_segment) -> dict:
        from qcar_jax.sweep import sharding

        if not sharding.shardable(batch):  # fast kernels: they split over the devices themselves
            with sharding.kernels_on(self.mesh):
                return batch.run(padded, g_max, on_segment)
        if self.mesh is None:
            return batch.run(padded, g_max, on_segment)
        with sharding.on_mesh(self.mesh) as info:
            res = batch.run(padded, g_max, on_segment)
        self._info["devices"] = self.n_devices if info["segments"] else 1
        return res

    def log(self, entry: dict) -> dict:
        """The engine's chunk-log ``entry`` completed with this chunk's execution facts."""
        entry.update(self._info)
        if entry.get("seconds") is None and "process" in entry and entry["process"] != self.rank:
            self._remote_logs[entry["chunk"]] = entry
        return entry

    def gather(self, results: dict) -> dict:
        """The phase's results over every process (identity for one process)."""
        self._phase += 1
        self._chunk = 0
        if self.comm is None or self.size == 1:
            return results
        everyone = self.comm.allgather(self._mine)
        self._mine = []
        chunks = sorted((c for part in everyone for c in part), key=lambda c: c[0])
        full: dict[str, np.ndarray] = {}
        n_jobs = None
        for name, v in results.items():  # the engine's arrays define the job count when present
            n_jobs = v.shape[0]
            break
        if n_jobs is None:
            n_jobs = 1 + max((int(np.max(c[1])) for c in chunks), default=-1)
        for k, jobs, res, seconds, info in chunks:  # in chunk order, as the one-process engine fills
            for name, v in res.items():
                v = np.asarray(v)[: len(jobs)]
                if name not in full:
                    full[name] = np.full((n_jobs,) + v.shape[1:], np.nan if v.dtype.kind == "f" else 0, v.dtype)
                full[name][jobs] = v
            if k in self._remote_logs:
                self._remote_logs.pop(k).update(info, seconds=seconds)
        self._remote_logs = {}
        return full

    # ---- the end
    def finish(self) -> int:
        """After the outputs are written (process 0) or the sweep ran (the others): wait for
        every process, then remove this process's resume records. Returns 0."""
        if self.comm is not None and self.size > 1:
            self.comm.barrier("qcar-sweep-finish")
        if self.store is not None:
            if self.store.loaded and self.is_writer and not self.quiet:
                _note(f"--resume: reused {self.store.loaded} recorded chunk(s) of the interrupted run")
            self.store.discard()
        return 0


def _note(msg: str) -> None:
    print(f"qcar sweep: {msg}", file=sys.stderr, flush=True)


def make_executor(args, sweep, out_dir: str, max_memory: int) -> Executor:
    """The executor of ``qcar sweep`` from its parsed options (see :func:`add_arguments`).

    Joins the distributed run first (``--distributed``), then checks ``--devices`` and the
    ``--resume`` records; every problem is a ValueError (exit status 2) raised before any
    work, on every process alike.
    """
    distributed = bool(getattr(args, "distributed", False))
    if not distributed:
        for flag in ("coordinator", "num_processes", "process_id"):
            if getattr(args, flag, None) is not None:
                raise ValueError(f"--{flag.replace('_', '-')} needs --distributed")
    timeout = getattr(args, "distributed_timeout", 300)
    if timeout is None or timeout < 1:
        raise ValueError(f"--distributed-timeout must be >= 1 s, got {timeout}")
    comm = None
    if distributed:
        from qcar_jax.sweep import distributed as dist

        dist.initialize(args.coordinator, args.num_processes, args.process_id, timeout_s=timeout)
        comm = dist.Comm()
    from qcar_jax.sweep import resume, sharding

    rank, size = (comm.rank, comm.size) if comm else (0, 1)
    problem = None
    mesh, store, note = None, None, None
    try:
        mesh = sharding.local_mesh(getattr(args, "devices", None))
        fp = resume.fingerprint(sweep, max_memory=max_memory, tap_strategy=getattr(args, "tap_strategy", None),
                                devices=mesh.size, processes=size)
        store = resume.ChunkStore(out_dir, fp, process=rank, resume=bool(getattr(args, "resume", False)),
                                  sweep_file=getattr(args, "file", sweep.source))
        note = store.check()
    except ValueError as exc:
        problem = str(exc)
    if comm is not None and size > 1:  # the same verdict everywhere (no process left waiting)
        views = comm.allgather({"problem": problem, "fp": None if problem else store.fp})
        bad = [(i, v["problem"]) for i, v in enumerate(views) if v["problem"]]
        if bad:
            i, msg = bad[0]
            raise ValueError(msg if i == rank else f"process {i}: {msg}")
        ref = views[0]["fp"]
        for i, v in enumerate(views):
            if v["fp"] != ref:
                diff = sorted(k for k in ref if ref.get(k) != v["fp"].get(k))
                raise ValueError(f"--distributed: process {i} differs from process 0 in {', '.join(diff)} "
                                 "(every process must run the same sweep file with the same options and device count)")
    elif problem:
        raise ValueError(problem)
    if note and rank == 0:
        _note(note)
    ex = Executor(mesh if mesh.size > 1 else None, store, comm)
    ex.quiet = bool(getattr(args, "quiet", False))
    return ex
