"""Resumable sweeps: every finished chunk recorded in the run directory.

Layout (one folder per process, so processes never write the same file)::

    RUN_DIR/resume/process-<i>/manifest.json      what the records belong to
    RUN_DIR/resume/process-<i>/<phase>-<chunk>.npz one finished chunk: its job indices
                                                   (``__jobs__``) and per-job results

Every file is written atomically (temp file + rename), so a killed run leaves only whole
records. A chunk is identified by its phase number and its index in the phase's
deterministic chunk plan; the record also holds the chunk's job indices, checked on load.

The manifest is a fingerprint of everything that decides the chunk plan and the numbers:
the sweep file's SHA-256 (and of the data files it names), precision, tap strategy, memory
budget, devices per process, process count, package version and source code, JAX version. ``--resume`` with a
different fingerprint is refused (:class:`ResumeMismatch`, a ``ValueError``: exit status 2).
A fresh run (no ``--resume``) discards the old records when it records its first chunk;
a run that wrote its outputs removes its records. A record that cannot be read (a damaged
file: not a zip archive, truncated, wrong contents) is reported on stderr, set aside as
``<phase>-<chunk>.npz.corrupt`` (removed with the other records when the run completes)
and its chunk computed again, so ``--resume`` goes on.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import os
import re
import shutil
import sys

import numpy as np

from qcar_jax.common.io import atomic_path, write_json_atomic

__all__ = ["SCHEMA", "ChunkStore", "ResumeMismatch", "fingerprint"]

SCHEMA = "qcar-sweep-resume/1"
_RECORD = re.compile(r"^(\d+)-(\d+)\.npz$")
_JOBS = "__jobs__"
_PHASE = "__phase__"


class ResumeMismatch(ValueError):
    """``--resume`` of a run directory whose records belong to another sweep or options."""


def _file_hashes(sweep) -> dict:
    """SHA-256 of every existing data file the sweep names (``...file:`` keys, axes included)."""
    paths = set()

    def walk(o):
        if isinstance(o, dict):
            for k, v in o.items():
                if k == "file" and isinstance(v, str):
                    paths.add(v)
                else:
                    walk(v)
        elif isinstance(o, (list, tuple)):
            for v in o:
                walk(v)

    walk(sweep.config)
    for a in sweep.axes:
        walk(list(a.values))
    out = {}
    for p in sorted(paths):
        if os.path.isfile(p):
            h = hashlib.sha256()
            with open(p, "rb") as fh:
                for block in iter(lambda: fh.read(1 << 20), b""):
                    h.update(block)
            out[p] = h.hexdigest()
    return out


def _source_hash() -> str:
    """SHA-256 over the qcar_jax package's Python sources (a code change can change the numbers)."""
    import qcar_jax

    root = os.path.dirname(os.path.abspath(qcar_jax.__file__))
    h = hashlib.sha256()
    for folder, dirs, files in sorted(os.walk(root)):
        dirs.sort()
        for nm in sorted(files):
            if nm.endswith(".py"):
                path = os.path.join(folder, nm)
                h.update(os.path.relpath(path, root).encode() + b"\0")
                with open(path, "rb") as fh:
                    h.update(hashlib.sha256(fh.read()).digest())
    return h.hexdigest()


def fingerprint(sweep, *, max_memory: int, tap_strategy, devices: int, processes: int) -> dict:
    """The manifest fields that must match for records to be reused (see the module docstring)."""
    import jax

    from qcar_jax import __version__

    return {
        "sweep_sha256": sweep.sha256,
        "data_files_sha256": _file_hashes(sweep),
        "precision": sweep.config["precision"],
        "tap_strategy": tap_strategy or sweep.engine_spec.tap_strategy,
        "max_memory": int(max_memory),
        "devices": int(devices),
        "processes": int(processes),
        "qcar_jax": __version__,
        "qcar_jax_source_sha256": _source_hash(),
        "jax": jax.__version__,
    }


_OPTION_NAMES = {
    "data_files_sha256": "the data files the sweep reads",
    "precision": "--precision",
    "tap_strategy": "--tap-strategy",
    "max_memory": "--max-memory (bytes)",
    "devices": "--devices (devices per process)",
    "processes": "the number of processes (--distributed)",
    "qcar_jax": "the qcar-jax version",
    "qcar_jax_source_sha256": "the qcar-jax source code (sha256 of its .py files)",
    "jax": "the JAX version",
}


class ChunkStore:
    """The records of one process of one run directory.

    ``resume=True`` reuses existing records (after :meth:`check`); otherwise the first
    :meth:`save` discards whatever an earlier run left. Nothing is written before the first
    :meth:`save` (bad input leaves the run directory untouched).
    """

    def __init__(self, run_dir: str, fp: dict, *, process: int = 0, resume: bool = False, sweep_file: str | None = None,
                 note=None):
        self.run_dir = run_dir
        self.root = os.path.join(run_dir, "resume")
        self.dir = os.path.join(self.root, f"process-{process}")
        self.fp = dict(fp)
        self.sweep_file = sweep_file
        self.resume = resume
        self._started = False
        self._made_run_dir = False
        self.loaded = 0
        self.saved = 0
        self.set_aside: list[str] = []  # unreadable records moved out of the way
        self._note = note or (lambda msg: print(f"qcar sweep: {msg}", file=sys.stderr, flush=True))

    # ---- checking
    def manifest(self) -> dict | None:
        path = os.path.join(self.dir, "manifest.json")
        try:
            with open(path, encoding="utf-8") as fh:
                man = json.load(fh)
        except (OSError, ValueError):
            return None
        return man if isinstance(man, dict) and isinstance(man.get("fingerprint", {}), dict) else None

    def records(self) -> dict[tuple[int, int], str]:
        try:
            names = os.listdir(self.dir)
        except OSError:
            return {}
        out = {}
        for nm in names:
            m = _RECORD.match(nm)
            if m:
                out[(int(m.group(1)), int(m.group(2)))] = os.path.join(self.dir, nm)
        return out

    def check(self) -> str | None:
        """With ``resume``: raise :class:`ResumeMismatch` when the recorded run differs;
        return a note when there is nothing to resume (the run then starts over)."""
        if not self.resume:
            return None
        man = self.manifest()
        if man is None or man.get("schema") != SCHEMA:
            self.resume = False
            return f"--resume: nothing recorded in {self.dir}; starting from the beginning"
        old = man.get("fingerprint", {})
        n = len(self.records())
        if old.get("sweep_sha256") != self.fp["sweep_sha256"]:
            raise ResumeMismatch(
                f"--resume: the sweep file {self.sweep_file or ''} changed since the interrupted run in {self.run_dir} "
                f"(sha256 {str(old.get('sweep_sha256'))[:12]}... recorded, {self.fp['sweep_sha256'][:12]}... now), so its "
                f"{n} recorded chunk(s) do not apply; run without --resume to start over")
        for k, what in _OPTION_NAMES.items():
            if old.get(k) != self.fp.get(k):
                raise ResumeMismatch(
                    f"--resume: {what} was {old.get(k)!r} in the interrupted run in {self.run_dir}, {self.fp.get(k)!r} now; "
                    "resume with the same options, or run without --resume to start over")
        self._started = True  # keep the records
        return None

    # ---- records
    def load(self, phase: int, chunk: int, jobs: np.ndarray, phase_name: str) -> dict | None:
        """The recorded results of a chunk (``{name: (len(jobs), ...)}``), or None."""
        if not self.resume:
            return None
        path = os.path.join(self.dir, f"{phase}-{chunk}.npz")
        if not os.path.exists(path):
            return None
        try:
            with np.load(path, allow_pickle=False) as z:
                data = {k: z[k] for k in z.files}
        except Exception as exc:  # noqa: BLE001 - BadZipFile, a truncated member, an object array, ...
            self._set_aside(path, f"{type(exc).__name__}: {str(exc)[:100]}")
            return None
        got = data.pop(_JOBS, None)
        name = data.pop(_PHASE, None)
        if got is None or not np.array_equal(got, np.asarray(jobs)) or (name is not None and str(name) != phase_name):
            return None
        if not all(v.ndim >= 1 and v.shape[0] == len(jobs) for v in data.values()):
            self._set_aside(path, f"its arrays do not hold {len(jobs)} jobs")
            return None
        self.loaded += 1
        return data

    def _set_aside(self, path: str, why: str) -> None:
        """Move an unreadable record out of the way (its chunk is computed again) and say so."""
        aside = path + ".corrupt"
        try:
            os.replace(path, aside)
        except OSError as exc:
            raise ValueError(f"--resume: the record {path} is unreadable ({why}) and cannot be set aside "
                             f"({exc.strerror}); delete it, or run without --resume to start over") from None
        self.set_aside.append(aside)
        self._note(f"--resume: the record {path} is unreadable ({why}); set aside as {os.path.basename(aside)}, "
                   "its chunk is computed again")

    def _start(self) -> None:
        if self._started:
            return
        self._made_run_dir = not os.path.exists(self.run_dir)
        os.makedirs(self.dir, exist_ok=True)
        for nm in os.listdir(self.dir):  # a fresh run: drop an earlier run's records
            if _RECORD.match(nm) or nm == "manifest.json" or nm.endswith((".tmp", ".npz.corrupt")):
                with contextlib.suppress(FileNotFoundError):
                    os.remove(os.path.join(self.dir, nm))
        write_json_atomic(os.path.join(self.dir, "manifest.json"),
                          {"schema": SCHEMA, "sweep_file": self.sweep_file, "fingerprint": self.fp})
        self._started = True

    def save(self, phase: int, chunk: int, jobs: np.ndarray, phase_name: str, results: dict) -> None:
        """Record a finished chunk atomically (``results``: ``{name: (len(jobs), ...)}`` arrays)."""
        self._start()
        arrays = {k: np.asarray(v) for k, v in results.items()}
        bad = [k for k in arrays if k in (_JOBS, _PHASE)]
        if bad:
            raise ValueError(f"result name {bad[0]!r} is reserved by the resume records")
        buf = io.BytesIO()
        np.savez(buf, **{_JOBS: np.asarray(jobs), _PHASE: np.asarray(phase_name)}, **arrays)
        with atomic_path(os.path.join(self.dir, f"{phase}-{chunk}.npz")) as tmp, open(tmp, "wb") as fh:
            fh.write(buf.getvalue())
        self.saved += 1

    @property
    def wrote(self) -> bool:
        """Whether this run has written (or kept) records in the run directory."""
        return self._started

    def discard(self) -> None:
        """Remove this process's records (the run finished, or failed before any useful work)."""
        shutil.rmtree(self.dir, ignore_errors=True)
        with contextlib.suppress(OSError):
            os.rmdir(self.root)  # only when empty (other processes' folders stay)
        if self._made_run_dir:
            with contextlib.suppress(OSError):
                os.rmdir(self.run_dir)  # a run that failed before writing anything leaves no folder
        self._started = False
