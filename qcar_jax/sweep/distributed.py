"""Multi-process sweeps (``qcar sweep FILE --distributed``) over :mod:`jax.distributed`.

:func:`initialize` calls :func:`jax.distributed.initialize` with the coordinator address,
process count and process id from the flags (``--coordinator``, ``--num-processes``,
``--process-id``), else the environment (``JAX_COORDINATOR_ADDRESS``, ``JAX_NUM_PROCESSES``,
``JAX_PROCESS_ID``), else JAX's cluster auto-detection (SLURM, Open MPI, ...). With all three
given, auto-detection is off and the process keeps every local device (auto-detection under
SLURM or Open MPI gives each process the one GPU of its local rank).

Every process plans the same chunks; chunk ``k`` of a phase belongs to process
``k mod P``. At the end of each phase the processes exchange their chunks' results with
:class:`Comm` (``multihost_utils.process_allgather`` of a serialised buffer: no shared file
system needed), so every process holds the whole phase (the control phase needs the
identified models of all), and process 0 writes the outputs.
"""

from __future__ import annotations

import os
import pickle

import numpy as np

__all__ = ["Comm", "initialize", "resolve_args"]

ENV = {"coordinator": "JAX_COORDINATOR_ADDRESS", "num_processes": "JAX_NUM_PROCESSES", "process_id": "JAX_PROCESS_ID"}


def resolve_args(coordinator=None, num_processes=None, process_id=None, environ=None) -> dict:
    """The :func:`jax.distributed.initialize` arguments from flags, else the environment
    (None where neither gives one: JAX's cluster auto-detection fills it). ValueError on
    malformed values."""
    env = os.environ if environ is None else environ
    out = {"coordinator_address": coordinator or env.get(ENV["coordinator"]) or None}
    for key, flag, val in (("num_processes", "--num-processes", num_processes), ("process_id", "--process-id", process_id)):
        src = flag
        if val is None and env.get(ENV[key]):
            val, src = env[ENV[key]], ENV[key]
        if val is not None:
            try:
                val = int(val)
            except (TypeError, ValueError):
                raise ValueError(f"{src} must be an integer, got {val!r}") from None
        out[key] = val
    if out["num_processes"] is not None and out["num_processes"] < 1:
        raise ValueError(f"--num-processes must be >= 1, got {out['num_processes']}")
    if out["process_id"] is not None and out["process_id"] < 0:
        raise ValueError(f"--process-id must be >= 0, got {out['process_id']}")
    if None not in (out["num_processes"], out["process_id"]) and out["process_id"] >= out["num_processes"]:
        raise ValueError(f"--process-id {out['process_id']} must be < --num-processes {out['num_processes']}")
    a = out["coordinator_address"]
    if a is not None and (":" not in a or not a.rsplit(":", 1)[1].isdigit()):
        raise ValueError(f"--coordinator must be HOST:PORT, got {a!r}")
    return out


def initialize(coordinator=None, num_processes=None, process_id=None, timeout_s: int = 300) -> tuple[int, int]:
    """Join the distributed run; returns ``(process_id, process_count)``.

    ``timeout_s`` bounds the wait for the other processes at start-up; a process that dies
    later is detected by JAX's heartbeat (``min(timeout_s, 100)`` s) and the others stop.
    """
    import jax

    kw = resolve_args(coordinator, num_processes, process_id)
    if None not in kw.values():
        # all three given: no cluster auto-detection, so every local device stays visible (under
        # SLURM/Open MPI auto-detection JAX gives each process one GPU, by its local rank)
        kw["cluster_detection_method"] = "deactivate"
    try:
        jax.distributed.initialize(**kw, initialization_timeout=int(timeout_s),
                                   heartbeat_timeout_seconds=int(max(10, min(100, timeout_s))))
    except (ValueError, TypeError) as exc:
        missing = [f for f, k in (("--coordinator", "coordinator_address"), ("--num-processes", "num_processes"),
                                  ("--process-id", "process_id")) if kw[k] is None]
        hint = f" (give {', '.join(missing)} or their JAX_* variables)" if missing else ""
        raise ValueError(f"--distributed: {exc}{hint}") from None
    except RuntimeError as exc:  # e.g. the coordinator did not answer within timeout_s
        raise ValueError(f"--distributed: could not join the run at {kw['coordinator_address'] or '(auto-detected)'} "
                         f"within {timeout_s} s (--distributed-timeout): {str(exc).splitlines()[0]}") from None
    return jax.process_index(), jax.process_count()


class Comm:
    """Collectives between the processes of a distributed run (all must call each in turn)."""

    def __init__(self):
        import jax

        self.rank = jax.process_index()
        self.size = jax.process_count()

    def allgather(self, obj) -> list:
        """``obj`` of every process (index = process id); ``obj`` is pickled (the processes
        are one job running the same code)."""
        from jax.experimental import multihost_utils as mu

        data = np.frombuffer(pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL), np.uint8)
        sizes = np.asarray(mu.process_allgather(np.array([data.size], np.int64))).reshape(-1)
        buf = np.zeros(int(sizes.max()), np.uint8)
        buf[: data.size] = data
        allb = np.asarray(mu.process_allgather(buf)).reshape(self.size, -1)
        return [pickle.loads(allb[i, : int(sizes[i])].tobytes()) for i in range(self.size)]

    def barrier(self, name: str) -> None:
        from jax.experimental import multihost_utils as mu

        mu.sync_global_devices(name)
