"""What the sweep engine asks of a stage, and the phases and batches a stage hands it (light:
numpy only, no JAX import).

A stage (``stage:`` in the YAML; :mod:`qcar_jax.sweep.registry` maps the name to a runner)
turns a validated :class:`~qcar_jax.sweep.config.Sweep` into :class:`Phase` s of
:class:`Batch` es. :func:`qcar_jax.sweep.engine.run_sweep` runs the phases in order (a phase's
batches are built only when the phase starts, so a later phase can use an earlier one's
results), then asks the stage for its ``rows``; :func:`qcar_jax.sweep.outputs.write_outputs`
asks it for full ``trace`` s of the best few configurations, the selected configuration's
``rig_settings`` (``best.yaml``) and any files of its own (``write_extra``).

Every stage implements :class:`Stage` (as every rig backend implements
:class:`qcar_jax.rig.backends.Backend`); :class:`StageBase` gives the optional parts their
defaults (no notes, no tap strategy, no ``best.yaml``, no extra files).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Protocol, runtime_checkable

import numpy as np

from qcar_jax.spec.rig_settings import RigSettings

__all__ = ["Batch", "Phase", "Stage", "StageBase", "missing_members"]


@dataclasses.dataclass
class Batch:
    """Jobs sharing one compiled scan (same run length, padded tap count, static options).

    ``run(jobs, g_max, on_segment) -> {name: (len(jobs), ...)}`` runs one chunk (``g_max``:
    the group count every chunk of the batch is padded to; ``on_segment(k, n)`` reports
    progress: segment k of n done). Jobs are sorted by signal ``groups`` (a chunk carries its
    groups' signals once); ``config_bytes`` / ``group_bytes`` estimate the memory of one
    configuration / one group's signals. ``max_chunk`` caps the chunk size (the plain scan is
    cache-bound: about 16k filter elements per chunk are fastest on CPU); ``group_pure`` asks
    for chunks of a single group (a runner that takes one shared signal); ``kernel`` names what
    runs it: ``scan`` (the plain scan: its chunks can be sharded over devices), ``fast`` (a
    block kernel), ``rig`` (the rig-like plant, one configuration after another), ``twr``.
    """

    label: str
    jobs: np.ndarray
    groups: np.ndarray
    n_samples: int
    config_bytes: int
    group_bytes: int
    run: Callable
    max_chunk: int = 1 << 30
    group_pure: bool = False
    kernel: str = "scan"


@dataclasses.dataclass
class Phase:
    """A list of batches (built lazily by ``make_batches``) over ``n_jobs`` jobs; ``work`` is
    its size for the progress bar (samples × configurations); ``done`` gets the collected
    per-job results ``{name: (n_jobs, ...)}``."""

    name: str
    n_jobs: int
    work: float
    make_batches: Callable[[], list[Batch]]
    done: Callable[[dict], None]


@runtime_checkable
class Stage(Protocol):
    """The experiment each configuration of a sweep runs (see the module docstring).

    Attributes:
      name: the ``stage:`` value.
      notes: lines for ``summary.json["notes"]`` (what the stage had to approximate).
      tap_strategy: how different ``n_taps`` share a scan (``masked`` | ``grouped``), or None
        where the stage has no FIR filters (``summary.json["engine"]["tap_strategy"]``).
    """

    name: str
    notes: list[str]
    tap_strategy: str | None

    def phases(self) -> list[Phase]:
        """The phases to run, in order."""
        ...

    def rows(self) -> dict[str, np.ndarray]:
        """The per-configuration columns of ``results.csv`` (after every phase is done)."""
        ...

    def trace(self, i: int) -> dict:
        """A full re-run of configuration ``i`` (time series for the plots and the outputs)."""
        ...

    def rig_settings(self, i: int, trace: dict) -> RigSettings | None:
        """Configuration ``i``'s ``best.yaml`` (a checked ``RigSettings``), or None where the
        stage has no on-line rig settings."""
        ...

    def write_extra(self, out_dir: str, best_i: int | None, trace: dict | None, metrics: dict) -> list[str]:
        """Write the stage's own files into ``out_dir`` (``best_i``: the selected row or
        None, ``trace`` its trace, ``metrics`` its row); returns their names."""
        ...


def missing_members(stage) -> list[str]:
    """The attributes and methods of :class:`Stage` that ``stage`` lacks (empty: it implements it)."""
    members = list(Stage.__annotations__) + [n for n, v in vars(Stage).items() if callable(v) and not n.startswith("_")]
    return [m for m in members if not hasattr(stage, m)]


class StageBase:
    """The parts of :class:`Stage` most stages share: the sweep, its precision, sample rate and
    ``engine`` section; no notes yet, no tap strategy, no rig settings, no extra files."""

    name = ""
    tap_strategy: str | None = None

    def __init__(self, sweep, dtype):
        self.sweep = sweep
        self.dtype = dtype
        self.fs = sweep.config["fs"]
        self.engine = sweep.engine_spec
        self.notes: list[str] = []

    def rig_settings(self, i: int, trace: dict) -> RigSettings | None:
        return None

    def write_extra(self, out_dir: str, best_i: int | None, trace: dict | None, metrics: dict) -> list[str]:
        return []
