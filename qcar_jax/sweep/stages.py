"""The experiments a sweep runs: identification (``id``) and inverse control (``control``).

A stage turns a validated :class:`~qcar_jax.sweep.config.Sweep` into *phases* of *batches*
(:mod:`qcar_jax.sweep.protocol`). A batch is a set of jobs that share one compiled scan (same
run length, padded tap count, static options); the engine chunks each batch to fit the
memory budget and calls ``batch.run(jobs, g_max, on_segment)``, which returns per-job arrays.
Jobs of a batch are sorted by signal *group* (seed × plant × signal settings): a chunk
carries its groups' signals once and every job names its group.

* :class:`IdStage` — one phase: LMS identification of both paths per configuration.
* :class:`ControlStage` — phase 1 identifies every distinct (seed, plant, ID settings)
  once (skipped when ``control.models`` gives a file), phase 2 runs FxLMS per configuration
  with those models.

Both implement :class:`qcar_jax.sweep.protocol.Stage`: ``rows()`` (the per-configuration
columns of ``results.csv``), ``trace(i)`` (a full re-run of configuration ``i`` with the
algorithms module's one-call functions, for plots and ``best_models.npz``) and
``rig_settings(i, trace)`` (its ``best.yaml``, a
:class:`~qcar_jax.spec.rig_settings.RigSettings` built by :mod:`qcar_jax.sweep.rig_export`). A new stage (e.g. ``twr``)
implements the same protocol and registers in :mod:`qcar_jax.sweep.registry`.
"""

from __future__ import annotations

import collections
import dataclasses
import functools
import math
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from qcar_jax import fxlms, lms, signals
from qcar_jax.common import validation, warmstart, wiener
from qcar_jax.spec import stepsize
from qcar_jax.spec.rig_settings import RigSettings, TunedAt
from qcar_jax.spec.schema import SpecError
from qcar_jax.spec.stepsize import EQUAL, ScalarRule, StepSize
from qcar_jax.sweep import recorded, rig_export, scan, sharding, signals_np
from qcar_jax.spec.plant import PlantSpec
from qcar_jax.spec.signals import desired_spec, excitation_spec
from qcar_jax.spec.sweep import EngineSpec
from qcar_jax.sweep.accumulate import Accumulator, desired_window_sums, finish
from qcar_jax.sweep.config import SCHEDULES, Sweep, freeze, new_recording, run_samples
from qcar_jax.sweep.protocol import Batch, Phase, StageBase
from qcar_jax.sweep.registry import ID_QUALITY_METRICS

PATHS = ("sprung", "unsprung")
__all__ = ["TAP_STRATEGY_DEFAULT", "ControlStage", "IdStage", "schedule_fn"]

# Measured (docs/sweeps.md, "n_taps: masked or grouped"): padding every length to the longest
# and masking (one compiled scan) beat one scan per length (3 compilations, and the short
# lengths' scans are per-step-overhead bound) in wall time: 10.4 s vs 17.8 s (60 s runs) and
# 24.6 s vs 32.1 s (240 s runs) for n_taps 350/700/1500 x 4 on 2 cores.
TAP_STRATEGY_DEFAULT = "masked"

# the plain scan runs fastest with chunks of about this many filter elements (C · n_taps) on
# CPU (measured: per-configuration cost rises ~2.5x from 8 to 64 configurations of 1500 taps)
SCAN_CHUNK_ELEMENTS = 16384
# engine.kernel: auto uses the fast block kernels (qcar_jax.kernels) for an eligible batch of
# at least this many tap-samples (configs × samples × taps): their compilation (~15 s on
# 2 cores) is then repaid by a ~10x faster run at 64 configurations
KERNEL_MIN_TAP_SAMPLES = 5e9


def _kernel_block(fn, window: int) -> int:
    """A fast kernel's own block size (measured per kernel; ``engine.block`` sizes the plain
    scan's blocks), at most the accumulator's window."""
    import inspect

    return min(int(inspect.signature(fn).parameters["block"].default), int(window))


def _kernels():
    from qcar_jax import kernels

    return kernels


@functools.lru_cache(maxsize=16)
def _fx_slab(n_taps: int, block: int, acc: Accumulator, dt: float, n_active, shared_delay: int | None, leaky: bool):
    """One slab's :func:`qcar_jax.kernels.fxlms_sweep` (its accumulator) as a function of
    arrays (see :meth:`ControlStage._run_kernel`); the same object for the same static
    options, so :func:`qcar_jax.sweep.sharding.slab_map` compiles it once. ``n_active``:
    None (every filter ``n_taps`` long), a tuple (the static lengths of every slab) or
    ``"traced"``; ``shared_delay``: the one delay of every configuration, or None."""
    from qcar_jax.plant import StateSpace

    k = _kernels()
    static_lengths = None if n_active in (None, "traced") else np.array(n_active)

    def fx_slab(reference, desired, A, B, C, D, models, mu, delay, leakage, taps):
        _, a = k.fxlms_sweep(
            reference, desired, StateSpace(A, B, C, D, dt), models, n_taps,
            delay if shared_delay is None else shared_delay, mu, leakage=leakage if leaky else 0.0,
            n_active=taps if n_active == "traced" else static_lengths, block=block,
            accumulate=acc, acc0=acc.init(mu.shape[0], mu.dtype), devices=1)
        return a

    return fx_slab


@functools.lru_cache(maxsize=16)
def _lms_slab(n_taps: int, block: int, acc: Accumulator, n_active, leaky: bool, normalized: bool, eps: float):
    """One slab's :func:`qcar_jax.kernels.lms_sweep` of both paths (``(weights (C, 2, L), acc)``)
    as a function of arrays; cached as :func:`_fx_slab`."""
    k = _kernels()
    static_lengths = None if n_active in (None, "traced") else np.array(n_active)
    one = _OnePath(acc)

    def lms_slab(x, d, mu, leakage, taps):
        out = [k.lms_sweep(x, d[:, i], mu[:, i], n_taps, leakage=leakage if leaky else 0.0,
                           n_active=taps if n_active == "traced" else static_lengths, normalized=normalized, eps=eps,
                           block=block, accumulate=one, acc0=one.init(mu.shape[0], mu.dtype), devices=1) for i in range(2)]
        return jnp.stack([w for w, _ in out], axis=1), _merge_paths([a for _, a in out])

    return lms_slab


class _Slabs:
    """How a kernel chunk's configurations are laid out as *slabs* (see
    :meth:`ControlStage._run_kernel`) from the runner's group of every job (``gid``) and the
    chunk's filter ``lengths`` (one per position in ``jobs``): ``index (S, cs)`` positions in ``jobs``,
    ``take (len(jobs),)`` each job's row in the flattened ``(S·cs)`` results, ``lengths``
    ``(S, cs)`` filter lengths and ``n_active`` (None: all ``L`` long; a tuple: the static
    pattern every slab has; ``"traced"``)."""

    def __init__(self, jobs: np.ndarray, gid: np.ndarray, lengths: np.ndarray, L: int, g_max: int, slab_size: int,
                 uniform: bool, devices):
        n_dev = 1 if isinstance(devices, (int, np.integer)) else len(devices)
        parts = -(-n_dev // g_max) if g_max < n_dev else 1  # fewer groups than devices: split them
        cs = -(-slab_size // parts)
        uniq = np.unique(jobs)  # the engine's padding repeats jobs
        first = {int(j): c for c, j in reversed(list(enumerate(jobs)))}
        slabs = []
        for g in dict.fromkeys(gid[uniq].tolist()):
            pos = sorted((first[int(j)] for j in uniq[gid[uniq] == g]), key=lambda c: (lengths[c], int(jobs[c])))
            slabs += [pos[p::parts] for p in range(parts) if pos[p::parts]] if len(pos) > cs else [pos]
        S = sharding.slab_count(max(len(slabs), g_max * parts), devices)
        slabs = [sl + sl[-1:] * (cs - len(sl)) for sl in slabs]
        slabs += [slabs[0]] * (S - len(slabs))  # empty slabs: copies of the first (discarded)
        self.index = np.array(slabs)
        row = {c: r for r, c in reversed(list(enumerate(self.index.ravel())))}
        self.take = np.array([row[first[int(j)]] for j in jobs])
        self.lengths = np.asarray(lengths)[self.index]
        t = self.lengths
        self.n_active = None if np.all(t == L) else \
            (tuple(int(v) for v in t[0]) if uniform and np.all(t == t[:1]) else "traced")

    def first_jobs(self, jobs: np.ndarray) -> np.ndarray:
        """``(S,)`` a job of each slab (its group's)."""
        return jobs[self.index[:, 0]]

    def results(self, out):
        """A slab result tree ``(S, cs, ...)`` as per-job ``(len(jobs), ...)`` numpy arrays."""
        return jax.tree_util.tree_map(lambda a: np.asarray(a).reshape((-1,) + a.shape[2:])[self.take], out)


def _use_kernel(mode: str, eligible: bool, tap_samples: float) -> bool:
    if mode == "scan" or not eligible:
        return False
    return mode == "fast" or tap_samples >= KERNEL_MIN_TAP_SAMPLES


def _scan_cap(L: int) -> int:
    return max(1, SCAN_CHUNK_ELEMENTS // max(1, L))


# --------------------------------------------------------------------------- schedules
def schedule_fn(spec, fs: float):
    """The optax schedule (a multiplier of μ, ``k -> factor``) of a validated ``mu_schedule``; None for constant."""
    if spec == "constant" or spec is None:
        return None
    return _optax_schedule(freeze(spec), float(fs))


@functools.lru_cache(maxsize=None)
def _optax_schedule(frozen_spec: tuple, fs: float):
    """The one schedule object per (schedule, fs): it is a static argument of the jitted runs
    (:func:`qcar_jax.fxlms.control`), so a new object per call would compile them anew."""
    import optax

    (name, args), = frozen_spec
    args = dict(args)
    kw = {"init_value": 1.0}
    for k, v in args.items():
        if k == "boundaries_s":
            continue
        if k == "scales":
            kw["boundaries_and_scales"] = {round(b * fs): float(s) for b, s in zip(args["boundaries_s"], v)}
        elif k.endswith("_s"):
            stem = {"transition_s": "transition_steps", "decay_s": "decay_steps", "warmup_s": "warmup_steps",
                    "transition_begin_s": "transition_begin"}[k]
            kw[stem] = round(v * fs)
        elif k in ("transition_steps", "decay_steps", "warmup_steps", "transition_begin"):
            kw[k] = round(v)
        else:
            kw[k] = v
    return getattr(optax, SCHEDULES[name])(**kw)


def schedule_table(specs: list, n: int, fs: float, dtype) -> jax.Array:
    """``(len(specs), n)`` multipliers of μ at samples 0…n−1, one row per schedule."""
    k = jnp.arange(n, dtype=jnp.int32)
    rows = []
    for spec in specs:
        fn = schedule_fn(spec, fs)
        rows.append(jnp.ones((n,), dtype) if fn is None else jnp.broadcast_to(jnp.asarray(fn(k), dtype), (n,)))
    return jnp.stack(rows)


class Keyed:
    """Unique-value index: ``add(value) -> int`` (values compared frozen)."""

    def __init__(self):
        self.values, self._index = [], {}

    def add(self, value) -> int:
        key = freeze(value)
        if key not in self._index:
            self._index[key] = len(self.values)
            self.values.append(value)
        return self._index[key]


class _Lazy(dict):
    """A dict whose entries named in ``make`` (name -> zero-argument function) are computed on
    first access and kept."""

    def __init__(self, make: dict, values: dict):
        super().__init__(values)
        self._make = make

    def __missing__(self, key):
        if key not in self._make:
            raise KeyError(key)
        self[key] = value = self._make.pop(key)()
        return value


def _pad_groups(arrs: list[np.ndarray], g_max: int) -> np.ndarray:
    out = np.stack(arrs)
    if out.shape[0] < g_max:
        out = np.concatenate([out, np.zeros((g_max - out.shape[0],) + out.shape[1:], out.dtype)])
    return out


class _LRU:
    def __init__(self, size: int, make: Callable):
        self.size, self.make, self.data = max(1, size), make, collections.OrderedDict()

    def __call__(self, key):
        if key in self.data:
            self.data.move_to_end(key)
            return self.data[key]
        v = self.make(key)
        self.data[key] = v
        while len(self.data) > self.size:
            self.data.popitem(last=False)
        return v


def _tap_batches(lengths: np.ndarray, strategy: str) -> list[tuple[int, np.ndarray]]:
    """``[(padded length, job mask), ...]``: one per distinct length (grouped) or one (masked)."""
    if strategy == "masked":
        return [(int(lengths.max()), np.ones(lengths.shape, bool))]
    return [(int(L), lengths == L) for L in np.unique(lengths)]


# --------------------------------------------------------------------------- identification jobs
@dataclasses.dataclass(frozen=True)
class IdJob:
    """One identification: signal group key, filter length, normalised steps (2,), options."""

    group: tuple
    n: int
    n_taps: int
    mu_normalized: tuple
    normalized: bool
    eps: float
    leakage: float
    schedule: object

    def raw_steps(self, excitation_power) -> np.ndarray:
        """Raw steps ``(2,)`` for the excitation's mean square (the NLMS step itself when normalized)."""
        return np.asarray(StepSize(self.mu_normalized).raw(self.n_taps, excitation_power, nlms=self.normalized), float)


class _IdRunner:
    """Runs a list of :class:`IdJob` as batches; results per job."""

    def __init__(self, jobs: list[IdJob], group_specs: dict, fs: float, dtype, engine: dict, tap_strategy: str, want_weights: bool):
        self.jobs, self.group_specs, self.fs, self.dtype = jobs, group_specs, fs, dtype
        self.engine, self.strategy, self.want_weights = engine, tap_strategy, want_weights
        self.signals = _LRU(64, self._make_signals)
        self.scheds = Keyed()
        self.sched_idx = np.array([self.scheds.add(j.schedule) for j in jobs], int)
        self.group_ids = Keyed()
        self.gid = np.array([self.group_ids.add(j.group) for j in jobs], int)
        self.validation_data = _LRU(64, self._make_validation)

    def _make_signals(self, gkey):
        spec = self.group_specs[gkey]
        x, d = id_signals(spec, self.fs)
        return x, d, float(np.mean(x**2))

    def _make_validation(self, gkey):
        """``(x_v (n_v,), measured (n_v, 2), h (2, L_max))`` of a group: fresh excitation, the
        plant's response to it, and the plant's true impulse response."""
        spec = self.group_specs[gkey]
        xv, yv = id_validation_signals(spec, self.fs, self.signals(gkey)[0])
        l_max = max(j.n_taps for j in self.jobs)
        return xv, yv, validation.impulse_response(_id_plant_matrices(spec, self.fs), l_max)

    def validate(self, weights: np.ndarray, jobs: np.ndarray) -> dict:
        """Final ``weights (C, 2, L)`` of ``jobs`` held fixed on their groups' validation
        segments: ``validation_rms_error_pct`` and ``misalignment_db`` ``(C, 2)``."""
        w = np.asarray(weights, float)
        L = w.shape[-1]
        val = np.full(w.shape[:2], np.nan)
        mis = np.full(w.shape[:2], np.nan)
        gids = self.gid[jobs]
        lengths = np.array([self.jobs[j].n_taps for j in jobs])
        for g in np.unique(gids):
            sel = gids == g
            xv, yv, h = self.validation_data(self.group_ids.values[g])
            val[sel] = validation.validation_rms_error_pct(w[sel], xv, yv)
            mask = np.arange(L)[None, None, :] < lengths[sel][:, None, None]
            mis[sel] = validation.misalignment_db(w[sel], h[None, :, :L] * mask)
        return {"validation_rms_error_pct": val, "misalignment_db": mis}

    def power(self, job: IdJob) -> float:
        return self.signals(job.group)[2]

    def batches(self) -> list[Batch]:
        out = []
        n_arr = np.array([j.n for j in self.jobs])
        L_arr = np.array([j.n_taps for j in self.jobs])
        item = jnp.dtype(self.dtype).itemsize
        norm = np.array([j.normalized for j in self.jobs])
        const = np.array([j.schedule == "constant" for j in self.jobs])
        for n in np.unique(n_arr):
            for nz in np.unique(norm):
                sel_n = (n_arr == n) & (norm == nz)
                if not sel_n.any():
                    continue
                for L, sel_L in _tap_batches(L_arr[sel_n], self.strategy):
                    idx = np.flatnonzero(sel_n)[sel_L]
                    idx = idx[np.argsort(self.gid[idx], kind="stable")]
                    acc = self._accumulator(int(n))
                    work = float(np.sum(L_arr[idx])) * n * 2
                    kern = _use_kernel(self.engine.kernel, bool(const[idx].all()), work)
                    cb = item * (20 * 2 * L + 3 * acc.n_blocks * 2 + 64 * 8) + 256
                    gb = item * 3 * int(n) + 8 * 3 * int(n)
                    lab = f"identification n_taps={L}" if self.strategy != "masked" else f"identification n_taps<={L}"
                    # the kernel: chunks over several groups, each group a slab of one batched call
                    slab = int(np.bincount(self.gid[idx]).max())
                    uniform = len({tuple(sorted(L_arr[idx][self.gid[idx] == g])) for g in np.unique(self.gid[idx])}) == 1
                    out.append(Batch(lab + (" [kernel]" if kern else ""), idx, self.gid[idx], int(n), cb, gb,
                                     self._make_run(int(n), int(L), acc, kern, slab, uniform),
                                     max_chunk=1 << 30 if kern else _scan_cap(2 * L), kernel="fast" if kern else "scan"))
        return out

    def _accumulator(self, n: int) -> Accumulator:
        return _make_accumulator(n, self.engine, self.fs)

    def _make_run(self, n: int, L: int, acc: Accumulator, use_kernel: bool = False, slab_size: int = 1,
                  uniform: bool = True):
        def run(jobs: np.ndarray, g_max: int, on_segment) -> dict:
            dtype = self.dtype
            gids = list(dict.fromkeys(self.gid[jobs].tolist()))
            local = {g: i for i, g in enumerate(gids)}
            sig = [self.signals(self.group_ids.values[g]) for g in gids]
            C = len(jobs)
            mu = np.empty((C, 2))
            for c, j in enumerate(jobs):
                mu[c] = self.jobs[j].raw_steps(sig[local[self.gid[j]]][2])
            jl = [self.jobs[j] for j in jobs]
            if use_kernel:  # every group of the chunk in one call (ControlStage._run_kernel)
                state, accv = self._run_kernel(jobs, jl, sig, local, mu, L, acc, g_max, slab_size, uniform)
            else:
                x = _pad_groups([s[0] for s in sig], g_max)
                d = _pad_groups([s[1] for s in sig], g_max)
                groups = scan.IdGroups(jnp.asarray(x, dtype), jnp.asarray(d, dtype))
                sched_rows = sorted(set(self.sched_idx[jobs].tolist()))
                table = schedule_table([self.scheds.values[s] for s in sched_rows], n, self.fs, dtype)
                srow = {s: i for i, s in enumerate(sched_rows)}
                params = lms.LMSParams(
                    mu=jnp.asarray(mu, dtype),
                    leakage=jnp.asarray(np.repeat([[j.leakage] for j in jl], 2, axis=1), dtype),
                    eps=jnp.asarray(np.repeat([[j.eps] for j in jl], 2, axis=1), dtype),
                    normalized=jnp.asarray(np.repeat([[j.normalized] for j in jl], 2, axis=1), bool),
                    mask=jnp.asarray((np.arange(L)[None, None, :] < np.array([j.n_taps for j in jl])[:, None, None]) * np.ones((1, 2, 1)), dtype),
                )
                cfg = scan.IdConfigs(
                    group=jnp.asarray([local[g] for g in self.gid[jobs]], jnp.int32),
                    sched=jnp.asarray([srow[s] for s in self.sched_idx[jobs]], jnp.int32),
                    params=params,
                )
                T, S = scan.plan_blocks(n, acc.window, self.engine.block, int(self.engine.segment_s * self.fs))
                state = scan.id_init(C, L, dtype)
                state, accv = scan.run_segments(scan.id_segment, state, acc.init(C, dtype), n, S, on_segment,
                                                groups=groups, cfg=cfg, table=table, T=T, accumulate=acc)
            sums = {g: desired_window_sums(sig[local[g]][1], n, acc.final, self.fs) for g in set(self.gid[jobs].tolist())}
            fin_d2 = np.stack([sums[g][0] for g in self.gid[jobs]])
            fin_env = np.stack([sums[g][1] for g in self.gid[jobs]])
            m = finish(accv, acc, fin_d2, fin_env, smooth_s=smooth_s_of(self.engine))
            res = {k: m[k] for k in ("rms_error_pct", "db_reduction", "convergence_time_s", "diverged")}
            res.update(self.validate(state.weights, jobs))
            res["mu"] = mu
            res["mu_normalized"] = np.array([self.jobs[j].mu_normalized for j in jobs], float)  # NLMS: the NLMS step
            res["excitation_power"] = np.array([sig[local[g]][2] for g in self.gid[jobs]])
            if self.want_weights:  # padded to the longest model of the runner (one results array)
                w = np.asarray(state.weights, float)
                Lmax = max(j.n_taps for j in self.jobs)
                res["weights"] = np.pad(w, ((0, 0), (0, 0), (0, Lmax - w.shape[2])))
            return res

        return run

    def _run_kernel(self, jobs: np.ndarray, jl: list, sig: list, local: dict, mu: np.ndarray, L: int, acc: Accumulator,
                    g_max: int, slab_size: int, uniform: bool):
        """Both paths of every group of a chunk through :func:`qcar_jax.kernels.lms_sweep` in one
        call: the groups' excitation and responses are the slabs' batched arguments (laid out as
        in :meth:`ControlStage._run_kernel`)."""
        dtype = self.dtype
        devices = sharding.kernel_devices()
        lay = _Slabs(jobs, self.gid, np.array([j.n_taps for j in jl]), L, g_max, slab_size, uniform, devices)
        gs = [sig[local[g]] for g in self.gid[lay.first_jobs(jobs)]]
        leak = np.array([j.leakage for j in jl])[lay.index]
        fn = _lms_slab(L, _kernel_block(_kernels().lms_sweep, acc.window), acc, lay.n_active, bool(np.any(leak != 0)),
                       bool(jl[0].normalized), float(jl[0].eps))
        weights, acc_both = lay.results(sharding.slab_map(fn, devices)(
            jnp.asarray(np.stack([s[0] for s in gs]), dtype), jnp.asarray(np.stack([s[1] for s in gs]), dtype),
            jnp.asarray(mu[lay.index], dtype), jnp.asarray(leak, dtype), jnp.asarray(lay.lengths, jnp.int32)))
        return lms.LMSState(weights=weights, taps=weights), acc_both

    def wiener(self) -> np.ndarray:
        """``(n_jobs, 2)`` identification floors (cached per group and length)."""
        out = np.full((len(self.jobs), 2), np.nan)
        cache = {}
        cur, floors = None, None
        for j in np.argsort(self.gid, kind="stable"):
            job = self.jobs[j]
            if self.gid[j] != cur:
                cur = self.gid[j]
                x, d, _ = self.signals(job.group)
                floors = wiener.Floors(np.stack([x, x], 1), d, self.engine.final_window)
            key = (cur, job.n_taps)
            if key not in cache:
                cache[key] = floors.per_path(job.n_taps)
            out[j] = cache[key]
        return out


def _id_plant_matrices(spec: dict, fs: float):
    """The rig's matrices of an ID group; drifting (``plant.drift``): those it has at the end of identification."""
    rig = _drifting_rig(spec, fs)
    if rig is not None:
        return rig.matrices_at((spec["n"] - 0.5) / fs)
    return signals_np.rig_matrices(PlantSpec.from_mapping(spec["plant"]), fs)


def _drifting_rig(spec: dict, fs: float):
    """:func:`qcar_jax.sweep.signals_np.drifting_rig` of a group spec's plant (None: constant)."""
    return signals_np.drifting_rig(PlantSpec.from_mapping(spec["plant"]), fs) if spec["plant"].get("drift") else None


def _excitation(exc: dict, seed: int, stream: int, n: int, fs: float, where: str) -> np.ndarray:
    return signals_np.excitation(excitation_spec(exc), seed, stream, n, fs, where)


def id_signals(spec: dict, fs: float):
    """``(x (n,), d (n, 2))`` float64 for an ID group spec ``{seed, plant, excitation, n, validation}``."""
    x = _excitation(spec["excitation"], spec["seed"], signals_np.STREAM_EXCITATION, spec["n"], fs, "id.excitation.file")
    rig = _drifting_rig(spec, fs)
    if rig is not None:  # plant.drift: the record on the rig of each sample's time, from rig time 0
        return x, rig.simulate_numpy(x, 0.0)
    return x, signals_np.simulate(_id_plant_matrices(spec, fs), x)


def id_validation_spec(idc: dict, fs: float) -> dict:
    """The ``validation`` part of an ID group spec from a validated ``id`` section:
    ``{n: samples, excitation: id.validation_excitation}``."""
    return {"n": max(1, round(idc["validation_s"] * fs)), "excitation": idc["validation_excitation"]}


def id_validation_excitation(spec: dict, fs: float, x_id: np.ndarray) -> np.ndarray:
    """The validation excitation ``(n_v,)`` of an ID group: ``id.validation_excitation`` when
    given, else a new realisation of ``id.excitation``'s shaping (noise stream
    ``STREAM_VALIDATION``; a recorded excitation ``x_id``: phase-randomised)."""
    v = spec["validation"]
    exc = v["excitation"] if v["excitation"] is not None else spec["excitation"]
    if v["excitation"] is None and "file" in exc:
        return validation.phase_randomized(x_id, spec["seed"])[: v["n"]]
    return _excitation(exc, spec["seed"], signals_np.STREAM_VALIDATION, v["n"], fs, "id.validation_excitation.file")


def id_validation_signals(spec: dict, fs: float, x_id: np.ndarray):
    """``(x_v (n_v,), measured (n_v, 2))``: the validation segment on the linear plant, from rest
    (drifting: played right after identification, on the rig of its time)."""
    xv = id_validation_excitation(spec, fs, x_id)
    rig = _drifting_rig(spec, fs)
    if rig is not None:
        return xv, rig.simulate_numpy(xv, spec["n"] / fs)
    return xv, signals_np.simulate(_id_plant_matrices(spec, fs), xv)


def _id_jobs(sweep: Sweep, rows: list[int] | None = None):
    """IdJob per configuration (or per given row) and the group specs."""
    cols = {p: sweep.column(p) for p in ("seed", "plant", "id")}
    fs = sweep.config["fs"]
    jobs, specs = [], {}
    rows = range(len(sweep)) if rows is None else rows
    for i in rows:
        idc = cols["id"][i]
        n = run_samples(sweep, i, "id")
        val = id_validation_spec(idc, fs)
        gspec = {"seed": cols["seed"][i], "plant": cols["plant"][i], "excitation": idc["excitation"], "n": n,
                 "validation": val}
        gkey = freeze(gspec)
        specs[gkey] = gspec
        jobs.append(IdJob(gkey, n, idc["n_taps"], StepSize.of(idc["mu_normalized"]).values, bool(idc["normalized"]),
                          float(idc["eps"]), float(idc["leakage"]), idc["mu_schedule"]))
    return jobs, specs, fs


# --------------------------------------------------------------------------- stage base
class _StageBase(StageBase):
    """:class:`~qcar_jax.sweep.protocol.StageBase` with the FIR stages' tap strategy."""

    def __init__(self, sweep: Sweep, dtype, tap_strategy: str | None = None):
        super().__init__(sweep, dtype)
        strat = tap_strategy or self.engine.tap_strategy
        self.tap_strategy = TAP_STRATEGY_DEFAULT if strat == "auto" else strat


def smooth_s_of(engine: EngineSpec) -> float:
    from qcar_jax.sweep.accumulate import SMOOTH_S

    return SMOOTH_S if engine.convergence_window_s is None else float(engine.convergence_window_s)


def _make_accumulator(n: int, engine: EngineSpec, fs: float) -> Accumulator:
    w = max(1, round(engine.window_s * fs))
    return Accumulator(n=n, window=min(w, n), final=engine.final_window, fs=float(fs))


def put_per_path(res: dict, prefix: str, name: str, arr) -> None:
    arr = np.asarray(arr, float)
    for k, p in enumerate(PATHS):
        res[f"{prefix}{name}_{p}"] = arr[:, k]


def derive_columns(rows: dict, quality: str = "rms_error_pct") -> None:
    """Worst-path and ratio columns (``wiener_ratio`` = the ``quality`` column over the floor)."""
    for p in PATHS:
        with np.errstate(divide="ignore", invalid="ignore"):
            rows[f"wiener_ratio_{p}"] = rows[f"{quality}_{p}"] / rows[f"wiener_rms_error_pct_{p}"]
    for m in ID_QUALITY_METRICS + tuple(f"id_{q}" for q in ID_QUALITY_METRICS):
        if f"{m}_sprung" in rows:
            rows[f"{m}_max"] = np.fmax(rows[f"{m}_sprung"], rows[f"{m}_unsprung"]) if m.endswith("misalignment_db") \
                else np.maximum(rows[f"{m}_sprung"], rows[f"{m}_unsprung"])
    for m in ("rms_error_pct", "wiener_ratio", "convergence_time_s"):
        rows[f"{m}_max"] = np.fmax(rows[f"{m}_sprung"], rows[f"{m}_unsprung"]) if m == "convergence_time_s" else np.maximum(rows[f"{m}_sprung"], rows[f"{m}_unsprung"])
    rows["db_reduction_min"] = np.minimum(rows["db_reduction_sprung"], rows["db_reduction_unsprung"])


def new_recording_columns(rows: dict, r: dict) -> None:
    """``new_recording_<metric>_<path>`` (and ``_max``) of recording B from the run's ``nr_<metric>``
    arrays; B diverging marks the row ``diverged``."""
    for m in ("rms_error_pct", "db_reduction", "convergence_time_s"):
        put_per_path(rows, "new_recording_", m, r[f"nr_{m}"])
    rows["new_recording_rms_error_pct_max"] = np.maximum(rows["new_recording_rms_error_pct_sprung"], rows["new_recording_rms_error_pct_unsprung"])
    rows["new_recording_diverged"] = np.asarray(r["nr_diverged"], bool)


# --------------------------------------------------------------------------- ID stage
class IdStage(_StageBase):
    """``stage: id`` — LMS identification of both paths per configuration."""

    name = "id"

    def __init__(self, sweep: Sweep, dtype, tap_strategy: str | None = None):
        super().__init__(sweep, dtype, tap_strategy)
        jobs, specs, fs = _id_jobs(sweep)
        self.runner = _IdRunner(jobs, specs, fs, dtype, self.engine, self.tap_strategy, want_weights=False)
        self._results = None

    def phases(self) -> list[Phase]:
        jobs = self.runner.jobs
        work = float(sum(j.n for j in jobs))
        return [Phase("identification", len(jobs), work, self.runner.batches, self._done)]

    def _done(self, results: dict) -> None:
        self._results = results

    def rows(self) -> dict[str, np.ndarray]:
        r = self._results
        rows: dict[str, np.ndarray] = {}
        put_per_path(rows, "", "mu", r["mu"])
        put_per_path(rows, "", "mu_normalized", r["mu_normalized"])
        rows["excitation_power"] = r["excitation_power"]
        put_per_path(rows, "", "validation_rms_error_pct", r["validation_rms_error_pct"])
        put_per_path(rows, "", "misalignment_db", r["misalignment_db"])
        put_per_path(rows, "", "running_rms_error_pct", r["rms_error_pct"])
        for m in ("rms_error_pct", "db_reduction", "convergence_time_s"):  # rms_error_pct: the running error's alias
            put_per_path(rows, "", m, r[m])
        put_per_path(rows, "", "wiener_rms_error_pct", self.runner.wiener())
        rows["diverged"] = r["diverged"].astype(bool)
        derive_columns(rows, quality="validation_rms_error_pct")
        return rows

    def trace(self, i: int) -> dict:
        """Full re-run of configuration ``i`` with :func:`qcar_jax.lms.identify_plant`."""
        job = self.runner.jobs[i]
        x, d, px = self.runner.signals(job.group)
        mun = np.asarray(job.mu_normalized)
        mu = job.raw_steps(px)
        res = identify_full(x, d, mu, job, self.fs, self.dtype)
        fs = self.fs
        return {"kind": "id", "fs": fs, "input": x, "desired": d, "error": np.asarray(res.error, float),
                "output": np.asarray(res.output, float), "models": np.asarray(res.weights, float),
                "excitation_power": px, "mu": mu, "mu_normalized": mun}

    def rig_settings(self, i: int, trace: dict) -> RigSettings:
        """``best.yaml`` of configuration ``i`` (its control section: the file's, untuned)."""
        return rig_export.rig_settings(self.sweep.settings(i), provenance=rig_export.provenance(self.sweep.name, self.sweep.sha256),
                                       notes=self.notes, tuned_at=TunedAt(float(trace["excitation_power"])))


@dataclasses.dataclass(frozen=True)
class _OnePath:
    """An :class:`Accumulator` for single-path error blocks ``(C, T)`` (the LMS kernel)."""

    acc: Accumulator

    def init(self, C: int, dtype):
        return dataclasses.replace(self.acc, paths=1).init(C, dtype)

    def __call__(self, a, k0, error_block, aux=None):
        a = dataclasses.replace(self.acc, paths=1)(a, k0, error_block[..., None] if error_block.ndim == 2 else error_block, aux)
        return a


def _merge_paths(accs: list):
    from qcar_jax.sweep.accumulate import Acc

    return Acc(
        block_e2=jnp.concatenate([a.block_e2 for a in accs], axis=-1),
        final_e2=jnp.concatenate([a.final_e2 for a in accs], axis=-1),
        final_env=jnp.concatenate([a.final_env for a in accs], axis=-1),
        finite=accs[0].finite & accs[1].finite,
    )


def identify_full(x, d, mu, job: IdJob, fs, dtype):
    fn = schedule_fn(job.schedule, fs)
    xj = jnp.asarray(x, dtype)
    dj = jnp.asarray(d, dtype)
    if fn is None:
        return lms.identify_plant(xj, dj, jnp.asarray(mu, dtype), job.n_taps, normalized=job.normalized,
                                  eps=job.eps, leakage=job.leakage)
    # scheduled step: the same per-sample step, μ_k = μ·schedule(k)
    L = job.n_taps
    params = jax.vmap(lambda m: lms.make_params(m, L, normalized=job.normalized, eps=job.eps, leakage=job.leakage, dtype=dtype))(jnp.asarray(mu, dtype))
    mult = jnp.asarray(fn(jnp.arange(x.shape[0], dtype=jnp.int32)), dtype)
    state = jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (2,) + a.shape), lms.init(L, dtype))

    def body(s, inp):
        xk, dk, mk = inp
        s, out = jax.vmap(lms.step, in_axes=(0, (None, 0), 0))(s, (xk, dk), params._replace(mu=params.mu * mk))
        return s, out

    final, out = jax.lax.scan(body, state, (xj, dj, mult))
    return lms.LMSResult(final.weights, out.error, out.output, params.mu, params.mu, jnp.mean(xj**2))


# --------------------------------------------------------------------------- control stage
@dataclasses.dataclass(frozen=True)
class FxJob:
    """One control configuration. ``mu_normalized`` (2,) [sprung, unsprung]: ``control.mu_normalized``
    made per path by the section's ``rule`` (:meth:`StepSize.of`); a raw-ratio rule
    (``control.mu_ratio_sprung_raw``) needs the run's powers: its sprung entry is NaN until
    :meth:`step` resolves it."""

    group: tuple
    n: int
    n_taps: int
    delay: int
    mu_normalized: tuple
    leakage: float
    power_normalization: tuple | None  # None, ("floor", G²) or ("floor_ratio", x)
    drive_limit: float
    schedule: object
    variant: str
    dac_delay: int
    rule: ScalarRule = EQUAL
    init: str = "zeros"  # control.init (qcar_jax.common.warmstart)
    init_file: str | None = None
    drifting: bool = False  # plant.drift: the plant in the loop changes over rig time (the scan, not the kernels)

    @property
    def pn(self) -> dict | None:
        """``power_normalization`` as the mapping :func:`qcar_jax.fxlms.control` takes."""
        return None if self.power_normalization is None else dict([self.power_normalization])

    def floors(self, desired_power) -> np.ndarray:
        """``(2,)`` absolute envelope floors [G²] (0 = power normalisation off)."""
        if self.pn is None:
            return np.zeros(2)
        return np.broadcast_to(np.asarray(stepsize.power_floor(self.pn, np.asarray(desired_power, float)), float), (2,))

    def step(self, f_power, desired_power) -> StepSize:
        """μ_n per path on a run with filtered-reference powers ``f_power (2,)`` (and the desired
        responses' mean squares, which a power-normalised step refers to)."""
        if not self.rule.needs_powers:
            return StepSize(self.mu_normalized)
        return StepSize.of(self.mu_normalized[1], self.rule, n_taps=self.n_taps, power=f_power,
                           normalization_power=None if self.pn is None else desired_power)

    def steps(self, f_power, desired_power) -> tuple[np.ndarray, np.ndarray]:
        """``(raw μ (2,), normalised μ_n (2,))`` on that run (:meth:`step`, then its one conversion)."""
        fp = np.asarray(f_power, float)
        pbar = None if self.pn is None else np.asarray(desired_power, float)
        step = self.step(fp, pbar)
        return np.asarray(step.raw(self.n_taps, fp, pbar), float), step.array()


FLOOR_SIGNAL_KEYS = ("seed", "plant", "desired", "n", "reference")


def floor_signal_spec(group_spec: dict) -> dict:
    """The part of a control group's spec its Wiener floors depend on: the desired signal
    (seed, plant, desired, length), the reference and, on a drifting rig, the rig time control
    starts at (``t0_s``: the floors are the plant's of that time) — not the ID models nor the variant."""
    return {k: group_spec[k] for k in FLOOR_SIGNAL_KEYS + ("t0_s",) if k in group_spec}


class ControlStage(_StageBase):
    """``stage: control`` — identification (unless ``control.models``), then FxLMS per configuration."""

    name = "control"

    def __init__(self, sweep: Sweep, dtype, tap_strategy: str | None = None):
        super().__init__(sweep, dtype, tap_strategy)
        cols = {p: sweep.column(p) for p in ("seed", "plant", "control")}
        self.models_from_file = [c["models"] is not None for c in cols["control"]]
        need_id = [i for i, f in enumerate(self.models_from_file) if not f]
        id_jobs, id_specs, _ = _id_jobs(sweep, need_id)
        # unique ID jobs -> one identification each
        self.id_unique = Keyed()
        self.id_of_row = np.full(len(sweep), -1)
        uniq_jobs = []
        for i, job in zip(need_id, id_jobs):
            before = len(self.id_unique.values)
            k = self.id_unique.add(job)
            if k == before:
                uniq_jobs.append(job)
            self.id_of_row[i] = k
        self.id_runner = _IdRunner(uniq_jobs, id_specs, self.fs, dtype, self.engine, self.tap_strategy, want_weights=True)
        self.models: dict[int, np.ndarray] = {}
        self.id_results = None
        # control jobs
        self.jobs: list[FxJob] = []
        self.group_specs: dict = {}
        self.new_recording = new_recording(sweep)  # (qcar_jax.spec.compare.NewRecording, or None)
        self.group_b: dict = {}  # group key -> its recording B's group key
        for i in range(len(sweep)):
            c = cols["control"][i]
            n = run_samples(sweep, i, "control")
            model_key = ("file", c["models"]["file"]) if c["models"] is not None else ("id", int(self.id_of_row[i]))
            gspec = {"seed": cols["seed"][i], "plant": cols["plant"][i], "desired": c["desired"], "n": n,
                     "reference": c["reference"], "models": model_key, "variant": c["variant"]}
            drifting = bool(cols["plant"][i].get("drift"))
            if drifting:  # control starts after identification and its validation segment (rig time from 0)
                gspec["t0_s"] = 0.0 if c["models"] is not None else \
                    (run_samples(sweep, i, "id") + id_validation_spec(sweep.value(i, "id"), self.fs)["n"]) / self.fs
            gkey = freeze(gspec)
            self.group_specs[gkey] = gspec
            if self.new_recording is not None:  # recording B of this group (evaluated after A, from A's weights)
                self.group_b[gkey] = self._recording_b(gspec, i)
            rule = rig_export.control_rule(c)
            mun = (math.nan, float(c["mu_normalized"])) if rule.needs_powers and not isinstance(c["mu_normalized"], dict) \
                else StepSize.of(c["mu_normalized"], rule).values
            pn = c["power_normalization"]
            self.jobs.append(FxJob(gkey, n, c["n_taps"], c["delay"], mun, float(c["leakage"]),
                                   None if pn is None else next((k, float(v)) for k, v in pn.items() if v is not None),
                                   float(c["drive_limit"]) if c["drive_limit"] is not None else math.inf,
                                   c["mu_schedule"], c["variant"], int(c["dac_delay"]), rule,
                                   c.get("init", "zeros"), c.get("init_file"), drifting))
        self.group_ids = Keyed()
        self.gid = np.array([self.group_ids.add(j.group) for j in self.jobs], int)
        # Wiener floors depend on the desired signal, the true plant and the reference only (not
        # on the ID models or the variant): groups that share those share their floors
        self.floor_ids = Keyed()
        self.fid = np.array([self.floor_ids.add(floor_signal_spec(self.group_specs[j.group])) for j in self.jobs], int)
        self.scheds = Keyed()
        self.sched_idx = np.array([self.scheds.add(j.schedule) for j in self.jobs], int)
        self.signals = _LRU(4, self._make_signals)  # host float64 copies: ~100 MB per group at 600 s
        self._w0_cache: dict = {}
        self._results = None

    def _recording_b(self, gspec: dict, i: int):
        """The group key of recording B for the group ``gspec`` of configuration ``i``: ``new_recording.desired``
        (default ``control.desired``) with noise seed ``new_recording.seed`` (default seed + 1); drifting, played
        after the ``prepare_playbacks`` passes of A."""
        nr = self.new_recording
        b = {**gspec, "desired": nr.desired if nr.desired is not None else gspec["desired"],
             "seed": int(nr.seed) if nr.seed is not None else int(gspec["seed"]) + 1, "recording": "B"}
        if "t0_s" in gspec:
            b["t0_s"] = gspec["t0_s"] + nr.prepare_playbacks * gspec["n"] / self.fs
        key = freeze(b)
        self.group_specs[key] = b
        return key

    # ---- signals of a control group
    def _models(self, key) -> np.ndarray:
        kind, v = key
        if kind == "file":
            return recorded.load_models(v, "control.models.file")
        return self.models[v]

    def _floor_signals(self, spec: dict) -> tuple[np.ndarray, tuple, np.ndarray]:
        """``(desired (n, 2) G, true plant matrices, reference r (n,) float64)`` of a group spec
        (numpy only: everything a control Wiener floor needs)."""
        plant_spec = PlantSpec.from_mapping(spec["plant"])
        n = spec["n"]
        d = signals_np.desired_response(desired_spec(spec["desired"]), plant_spec, spec["seed"], n, self.fs)
        if d.shape[0] < n:
            raise SpecError("new_recording.desired.file", f"has {d.shape[0]} samples, fewer than the run's {n} (recording B is played as long as A)")
        rig = signals_np.drifting_rig(plant_spec, self.fs) if "t0_s" in spec else None
        mats = signals_np.rig_matrices(plant_spec, self.fs) if rig is None else rig.matrices_at(spec["t0_s"])
        return d, mats, signals_np.reference(d, spec["reference"])

    def _make_signals(self, gkey) -> dict:
        spec = self.group_specs[gkey]
        fs, n, dtype = self.fs, spec["n"], self.dtype
        d, mats, r64 = self._floor_signals(spec)
        tv = None
        if "t0_s" in spec:  # plant.drift: the loop's plant per sample (mats: the plant at the start of control)
            rig = signals_np.drifting_rig(PlantSpec.from_mapping(spec["plant"]), fs)
            tv = (rig, *rig.schedule(spec["t0_s"], n), spec["t0_s"])
        models = self._models(spec["models"])
        ref = spec["reference"]
        inputs, f, wh = fxlms.prepare(jnp.asarray(d, dtype), jnp.asarray(models, dtype), 0, reference=ref,
                                      variant=spec["variant"], fs=fs, dtype=dtype)
        # the desired power envelope only the plain scan reads (power normalisation): made on
        # first use (an eager sosfilt scan, most of a group's set-up; the kernels never need it)
        return _Lazy({"env": lambda: signals.power_envelope(jnp.asarray(d, dtype), fs, 0.3, 2)}, {
            "desired": d, "mats": mats, "models": models,
            "reference": inputs.reference, "regressor": inputs.regressor, "target": inputs.target,
            "whitening": wh, "f": np.asarray(f, float),
            "f_power": np.asarray(jnp.mean(f.astype(jnp.float64 if dtype == jnp.float64 else f.dtype) ** 2, axis=0), float),
            "r64": r64, "desired_power": np.mean(d**2, axis=0), "tv": tv,
        })

    def phases(self) -> list[Phase]:
        out = []
        if self.id_runner.jobs:
            work = float(sum(j.n for j in self.id_runner.jobs))
            out.append(Phase("identification", len(self.id_runner.jobs), work, self.id_runner.batches, self._id_done))
        work = float(sum(j.n for j in self.jobs))
        out.append(Phase("control", len(self.jobs), work, self._batches, self._done))
        return out

    def _id_done(self, results: dict) -> None:
        self.id_results = results
        for k, job in enumerate(self.id_runner.jobs):
            self.models[k] = np.asarray(results["weights"][k][:, : job.n_taps], float)

    def _batches(self) -> list[Batch]:
        out = []
        item = jnp.dtype(self.dtype).itemsize
        L_arr = np.array([j.n_taps for j in self.jobs])
        eligible = np.array([j.variant == "fxlms" and j.schedule == "constant" and j.pn is None
                             and math.isinf(j.drive_limit) and j.dac_delay == 0 and j.init == "zeros" and not j.drifting
                             and self.new_recording is None for j in self.jobs])
        keys = [(j.n, j.variant, j.dac_delay, bool(e)) for j, e in zip(self.jobs, eligible)]
        for key in dict.fromkeys(keys):
            sel = np.array([k == key for k in keys])
            j0 = self.jobs[int(np.flatnonzero(sel)[0])]
            work = float(np.sum(L_arr[sel])) * j0.n
            kern = _use_kernel(self.engine.kernel, key[3], work)
            # the kernel groups exact lengths itself: one batch over every length
            tap_sets = [(int(L_arr[sel].max()), np.ones(int(sel.sum()), bool))] if kern else _tap_batches(L_arr[sel], self.tap_strategy)
            for L, selL in tap_sets:
                idx = np.flatnonzero(sel)[selL]
                idx = idx[np.argsort(self.gid[idx], kind="stable")]
                acc = self._accumulator(j0.n)
                pad = int(max(self.jobs[i].delay for i in idx))
                l_id = int(max(self._l_id(self.jobs[i]) for i in idx))
                cb = item * (16 * L + 6 * l_id + 3 * acc.n_blocks * 2 + 128 * 12) + 512
                gb = item * (12 * (j0.n + pad)) + 8 * 14 * j0.n
                lab = f"control {j0.variant} n_taps={L}" if (self.tap_strategy != "masked" and not kern) else f"control {j0.variant} n_taps<={L}"
                # the kernel: chunks over several groups, each group a slab of one batched call
                slab = int(np.bincount(self.gid[idx]).max())
                uniform = len({tuple(sorted(L_arr[idx][self.gid[idx] == g])) for g in np.unique(self.gid[idx])}) == 1
                out.append(Batch(lab + (" [kernel]" if kern else ""), idx, self.gid[idx], j0.n, cb, gb,
                                 self._make_run(j0, L, pad, l_id, acc, kern, slab, uniform),
                                 max_chunk=1 << 30 if kern else _scan_cap(L), kernel="fast" if kern else "scan"))
        return out

    def initial_weights(self, i: int, mu) -> np.ndarray | None:
        """W₀ ``(n_taps,)`` of configuration ``i`` (``control.init``; None for zeros): the Wiener
        controller on its identified models and desired record, path weights its raw steps ``mu``
        (:func:`qcar_jax.common.warmstart.step_path_weights`), or the ``init_file``'s. Cached."""
        job = self.jobs[i]
        if job.init == "zeros":
            return None
        mu = np.asarray(mu, float)
        key = (job.group, job.init, job.init_file, job.n_taps, job.delay, job.pn is not None, tuple(np.round(mu / max(np.max(np.abs(mu)), 1e-300), 12)))
        if key not in self._w0_cache:
            s = self.signals(job.group)
            ref = self.group_specs[job.group]["reference"]
            c = warmstart.step_path_weights(mu, s["desired"], job.pn is not None)
            self._w0_cache[key] = np.asarray(warmstart.initial_controller(
                job.init, job.n_taps, init_file=job.init_file, models=s["models"], desired=s["desired"], delay=job.delay,
                reference=ref if isinstance(ref, str) else list(ref), path_weights=c), float)
        return self._w0_cache[key]

    def _l_id(self, job: FxJob) -> int:
        mk = self.group_specs[job.group]["models"]
        if mk[0] == "file":
            return recorded.load_models(mk[1], "control.models.file").shape[1]
        return self.id_runner.jobs[mk[1]].n_taps

    def _accumulator(self, n: int) -> Accumulator:
        return _make_accumulator(n, self.engine, self.fs)

    def _make_run(self, j0: FxJob, L: int, pad: int, l_id: int, acc: Accumulator, use_kernel: bool = False,
                  slab_size: int = 1, uniform: bool = True):
        n, variant, dac = j0.n, j0.variant, j0.dac_delay

        def run(jobs: np.ndarray, g_max: int, on_segment) -> dict:
            dtype = self.dtype
            gids = list(dict.fromkeys(self.gid[jobs].tolist()))
            local = {g: i for i, g in enumerate(gids)}
            sig = [self.signals(self.group_ids.values[g]) for g in gids]
            wh_len = max(int(s["whitening"].shape[1]) for s in sig)

            def fx_groups(sig):
                def padded(name):
                    return _pad_groups([np.concatenate([np.zeros((pad,) + np.shape(s[name])[1:]), np.asarray(s[name], float)]) for s in sig], g_max)

                return scan.FxGroups(
                    reference=jnp.asarray(_pad_groups([np.asarray(s["reference"]) for s in sig], g_max), dtype),
                    regressor=jnp.asarray(_pad_groups([np.asarray(s["regressor"]) for s in sig], g_max), dtype),
                    dpad=jnp.asarray(padded("desired"), dtype),
                    tpad=jnp.asarray(padded("target"), dtype),
                    envpad=jnp.asarray(padded("env"), dtype),
                )

            C = len(jobs)
            jl = [self.jobs[j] for j in jobs]
            mu = np.empty((C, 2))
            mun = np.empty((C, 2))
            for c, j in enumerate(jobs):
                mu[c], mun[c] = jl[c].steps(sig[local[self.gid[j]]]["f_power"], sig[local[self.gid[j]]]["desired_power"])

            def gather(name, shape_len=None):
                arrs = []
                for g in self.gid[jobs]:
                    a = np.asarray(sig[local[g]][name], float)
                    arrs.append(a)
                return np.stack(arrs)

            if use_kernel:  # the signals are the slabs' batched arguments: one call, one compilation
                accv = self._run_kernel(jobs, jl, sig, local, mu, L, l_id, acc, g_max, slab_size, uniform)
            else:
                groups = fx_groups(sig)
                models = np.zeros((C, 2, l_id))
                wh = np.zeros((C, 2, wh_len))
                # plants of different state counts (plant.input_delay_samples) share one scan,
                # zero-padded: the padding states start at zero and stay there
                ns = max(sig[local[g]]["mats"][0].shape[0] for g in self.gid[jobs])
                A = np.zeros((C, ns, ns))
                B = np.zeros((C, ns, 1))
                Cm = np.zeros((C, 2, ns))
                D = np.zeros((C, 2, 1))
                for c, g in enumerate(self.gid[jobs]):
                    s = sig[local[g]]
                    models[c, :, : s["models"].shape[1]] = s["models"]
                    wh[c, :, : s["whitening"].shape[1]] = np.asarray(s["whitening"], float)
                    a_, b_, c_, d_ = s["mats"]
                    k = a_.shape[0]
                    A[c, :k, :k], B[c, :k], Cm[c, :, :k], D[c] = a_, b_, c_, d_
                # the per-run pieces of fxlms.setup, one per configuration (the signals are the
                # groups': their delay and power scaling are applied block by block in scan.fx_segment)
                plants = signals_np.state_space((A, B, Cm, D), self.fs)
                per_config = {"leakage": np.array([j.leakage for j in jl]), "drive_limit": np.array([j.drive_limit for j in jl]),
                              "n_active": np.array([j.n_taps for j in jl]), "whitening": wh}
                params = jax.vmap(functools.partial(fxlms.make_params, n_taps=L, dtype=dtype))(plants, models, mu, **per_config)
                sched_rows = sorted(set(self.sched_idx[jobs].tolist()))
                table = schedule_table([self.scheds.values[s] for s in sched_rows], n, self.fs, dtype)
                srow = {s: i for i, s in enumerate(sched_rows)}
                cfg = scan.FxConfigs(
                    group=jnp.asarray([local[g] for g in self.gid[jobs]], jnp.int32),
                    sched=jnp.asarray([srow[s] for s in self.sched_idx[jobs]], jnp.int32),
                    delay=jnp.asarray([j.delay for j in jl], jnp.int32),
                    floor=jnp.asarray([j.floors(sig[local[g]]["desired_power"]) for j, g in zip(jl, self.gid[jobs])], dtype),
                    params=params,
                )
                T, S = scan.plan_blocks(n, acc.window, self.engine.block, int(self.engine.segment_s * self.fs))
                state = jax.vmap(functools.partial(fxlms.init, L, dac_delay=dac, whitening_len=wh_len, dtype=dtype))(plants, models)
                if any(j.init != "zeros" for j in jl):
                    W0 = np.zeros((C, L))
                    for c, j in enumerate(jobs):
                        w0 = self.initial_weights(int(j), mu[c])
                        if w0 is not None:
                            W0[c, : w0.shape[0]] = w0
                    state = state._replace(weights=jnp.asarray(W0, dtype))
                tv = self._time_varying(sig, g_max, ns, dtype) if any(s["tv"] is not None for s in sig) else None
                seg_kw = {"cfg": cfg, "table": table, "T": T, "pad": pad, "variant": variant, "accumulate": acc}
                rest = state  # every configuration at rest, with its initial weights
                state, accv = scan.run_segments(scan.fx_segment, state, acc.init(C, dtype), n, S, on_segment,
                                                groups=groups, **seg_kw, **({} if tv is None else {"tv": tv}))
                if self.new_recording is not None:  # A's further passes, then B: each from rest with the weights so far
                    for p in range(1, self.new_recording.prepare_playbacks):
                        tv_p = None if tv is None else self._time_varying(sig, g_max, ns, dtype, offset_s=p * n / self.fs)
                        state, accv = scan.run_segments(scan.fx_segment, rest._replace(weights=state.weights), acc.init(C, dtype), n, S,
                                                        None, groups=groups, **seg_kw, **({} if tv_p is None else {"tv": tv_p}))
                    sig_b = [self.signals(self.group_b[self.group_ids.values[g]]) for g in gids]
                    tv_b = self._time_varying(sig_b, g_max, ns, dtype) if tv is not None else None
                    _, acc_b = scan.run_segments(scan.fx_segment, rest._replace(weights=state.weights), acc.init(C, dtype), n, S,
                                                 None, groups=fx_groups(sig_b), **seg_kw, **({} if tv_b is None else {"tv": tv_b}))
            fin_d2 = np.empty((C, 2))
            fin_env = np.empty((C, 2))
            sums = {}
            for c, (g, j) in enumerate(zip(self.gid[jobs], jl)):
                if (g, j.delay) not in sums:
                    sums[(g, j.delay)] = desired_window_sums(sig[local[g]]["desired"], n, acc.final, self.fs, j.delay)
                fin_d2[c], fin_env[c] = sums[(g, j.delay)]
            m = finish(accv, acc, fin_d2, fin_env, smooth_s=smooth_s_of(self.engine))
            res = {k: m[k] for k in ("rms_error_pct", "db_reduction", "convergence_time_s", "diverged")}
            if self.new_recording is not None:
                fb = [desired_window_sums(sig_b[local[g]]["desired"], n, acc.final, self.fs, j.delay) for g, j in zip(self.gid[jobs], jl)]
                mb = finish(acc_b, acc, np.stack([f[0] for f in fb]), np.stack([f[1] for f in fb]), smooth_s=smooth_s_of(self.engine))
                res.update({f"nr_{k}": mb[k] for k in ("rms_error_pct", "db_reduction", "convergence_time_s", "diverged")})
            res["mu"] = mu
            res["mu_normalized"] = mun
            res["f_power"] = gather("f_power")
            res["desired_power"] = gather("desired_power")
            return res

        return run

    def _run_kernel(self, jobs: np.ndarray, jl: list, sig: list, local: dict, mu: np.ndarray, L: int, l_id: int,
                    acc: Accumulator, g_max: int, slab_size: int, uniform: bool = True):
        """The streaming accumulator ``(len(jobs), ...)`` of a chunk through
        :func:`qcar_jax.kernels.fxlms_sweep`, every signal group of the chunk in ONE call.

        A *slab* is (a part of) one group's configurations: its reference, desired signal,
        plant and models are the slab's batched arguments (:func:`qcar_jax.sweep.sharding.slab_map`:
        vmapped, the slabs split over the kernel devices), steps, delays, leakages and
        lengths its configurations'. The slab count (``g_max`` groups, each in ``parts``
        slabs when there are fewer groups than devices) and the slab size are the batch's,
        so every chunk has one shape and the batch compiles once. Padding — repeats of a
        slab's last configuration, empty slabs as copies of the first — is discarded. Within
        a slab the configurations are sorted by length (a group split in ``parts`` slabs deals
        them out in turn); when every group of the batch has the same lengths (``uniform``)
        and every slab of the chunk the same pattern, the pattern is static (one exact filter
        per length, as a one-group call), otherwise the lengths are traced (masked taps, the
        same result): at most two compilations per batch.
        """
        dtype = self.dtype
        devices = sharding.kernel_devices()
        lay = _Slabs(jobs, self.gid, np.array([j.n_taps for j in jl]), L, g_max, slab_size, uniform, devices)
        index, S = lay.index, lay.index.shape[0]
        gs = [sig[local[g]] for g in self.gid[lay.first_jobs(jobs)]]
        ns = max(s["mats"][0].shape[0] for s in gs)
        mats = [np.zeros((S, ns, ns)), np.zeros((S, ns, 1)), np.zeros((S, 2, ns)), np.zeros((S, 2, 1))]
        models = np.zeros((S, 2, l_id))
        for i, s in enumerate(gs):  # zero-padded states start at zero and stay there; zero taps add nothing
            a_, b_, c_, d_ = s["mats"]
            k = a_.shape[0]
            mats[0][i, :k, :k], mats[1][i, :k], mats[2][i, :, :k], mats[3][i] = a_, b_, c_, d_
            models[i, :, : s["models"].shape[1]] = s["models"]
        delays = np.array([j.delay for j in jl], np.int32)[index]
        leak = np.array([j.leakage for j in jl])[index]
        shared = int(delays.flat[0]) if np.all(delays == delays.flat[0]) else None
        fn = _fx_slab(L, _kernel_block(_kernels().fxlms_sweep, acc.window), acc, 1.0 / self.fs, lay.n_active, shared,
                      bool(np.any(leak != 0)))
        out = sharding.slab_map(fn, devices)(
            jnp.asarray(np.stack([np.asarray(s["reference"]) for s in gs]), dtype),
            jnp.asarray(np.stack([s["desired"] for s in gs]), dtype),
            *(jnp.asarray(m, dtype) for m in mats), jnp.asarray(models, dtype),
            jnp.asarray(mu[index], dtype), jnp.asarray(delays), jnp.asarray(leak, dtype), jnp.asarray(lay.lengths, jnp.int32))
        return lay.results(out)

    @staticmethod
    def _time_varying(sig: list, g_max: int, ns: int, dtype, offset_s: float = 0.0) -> scan.FxPlants:
        """The chunk's plants per sample (:class:`qcar_jax.sweep.scan.FxPlants`): a drifting group's
        segments (:meth:`qcar_jax.sim.drift.DriftingRig.schedule` from the start of control, plus
        ``offset_s``), a constant group's one plant; states zero-padded to ``ns``, segments to the chunk's most."""
        scheds = []
        for s in sig:
            if s["tv"] is not None:
                rig, t0 = s["tv"][0], s["tv"][3]
                scheds.append(rig.schedule(t0 + offset_s, s["reference"].shape[0]) if offset_s else s["tv"][1:3])
            else:
                scheds.append((np.zeros(s["reference"].shape[0], np.int32), tuple(np.asarray(m, float)[None] for m in s["mats"])))
        n_seg = max(m[0].shape[0] for _, m in scheds)
        G = g_max
        A = np.zeros((G, n_seg, ns, ns))
        B = np.zeros((G, n_seg, ns))
        Cm = np.zeros((G, n_seg, 2, ns))
        D = np.zeros((G, n_seg, 2))
        seg = np.zeros((G, scheds[0][0].shape[0]), np.int32)
        for g, (sg, (a_, b_, c_, d_)) in enumerate(scheds):
            k, S_g = a_.shape[1], a_.shape[0]
            A[g, :S_g, :k, :k], B[g, :S_g, :k], Cm[g, :S_g, :, :k], D[g, :S_g] = a_, b_[..., 0], c_, d_[..., 0]
            seg[g] = sg
        return scan.FxPlants(jnp.asarray(seg), jnp.asarray(A, dtype), jnp.asarray(B, dtype), jnp.asarray(Cm, dtype),
                             jnp.asarray(D, dtype))

    def _done(self, results: dict) -> None:
        self._results = results

    def _wiener(self, r: dict) -> tuple[np.ndarray, np.ndarray]:
        """``(per_path, joint)`` floors ``(n_jobs, 2)`` each, computed once per signal set
        (:func:`floor_signal_spec`), DAC delay, length, delay and path weighting."""
        per = np.full((len(self.jobs), 2), np.nan)
        joint = np.full((len(self.jobs), 2), np.nan)
        cache_p, cache_j = {}, {}
        cur, floors = None, None
        for j in np.lexsort((np.array([job.dac_delay for job in self.jobs]), self.fid)):
            job = self.jobs[j]
            if (self.fid[j], job.dac_delay) != cur:
                cur = (self.fid[j], job.dac_delay)
                d, mats, r_in = self._floor_signals(self.floor_ids.values[self.fid[j]])
                if job.dac_delay:
                    r_in = np.concatenate([np.zeros(job.dac_delay), r_in[: r_in.shape[0] - job.dac_delay]])
                g_true = signals_np.simulate(mats, r_in)  # the TRUE plant's response to r
                floors = wiener.Floors(g_true, d, self.engine.final_window)
            kp = cur + (job.n_taps, job.delay)
            if kp not in cache_p:
                cache_p[kp] = floors.per_path(job.n_taps, job.delay)
            per[j] = cache_p[kp]
            lam = np.asarray(r["mu"][j], float)
            if not np.all(np.isfinite(lam)) or lam.max() <= 0:
                lam = np.ones(2)
            kj = kp + (tuple(np.round(lam / lam.max(), 9)),)
            if kj not in cache_j:
                cache_j[kj] = floors.joint(job.n_taps, job.delay, lam)
            joint[j] = cache_j[kj]
        return per, joint

    def rows(self) -> dict[str, np.ndarray]:
        r = self._results
        rows: dict[str, np.ndarray] = {}
        put_per_path(rows, "", "mu", r["mu"])
        put_per_path(rows, "", "mu_normalized", r["mu_normalized"])
        put_per_path(rows, "", "filtered_reference_power", r["f_power"])
        for m in ("rms_error_pct", "db_reduction", "convergence_time_s"):
            put_per_path(rows, "", m, r[m])
        per, joint = self._wiener(r)
        put_per_path(rows, "", "wiener_rms_error_pct", per)
        put_per_path(rows, "", "wiener_joint_rms_error_pct", joint)
        for name, key in (("validation_rms_error_pct", "validation_rms_error_pct"), ("misalignment_db", "misalignment_db"),
                          ("running_rms_error_pct", "rms_error_pct")):
            idr = np.full((len(self.jobs), 2), np.nan)
            if self.id_results is not None:
                for i in range(len(self.jobs)):
                    k = self.id_of_row[i]
                    if k >= 0:
                        idr[i] = self.id_results[key][k]
            put_per_path(rows, "", f"id_{name}", idr)
        rows["diverged"] = r["diverged"].astype(bool)
        derive_columns(rows)
        if self.new_recording is not None:
            new_recording_columns(rows, r)
        return rows

    def trace(self, i: int) -> dict:
        """Full re-run of configuration ``i`` with :func:`qcar_jax.fxlms.control` (with
        ``new_recording``: its last pass of A, each pass from rest with the weights so far)."""
        job = self.jobs[i]
        s = self.signals(job.group)
        mu, mun = job.steps(s["f_power"], s["desired_power"])
        w0 = self.initial_weights(i, mu)
        passes = 1 if self.new_recording is None else self.new_recording.prepare_playbacks
        for p in range(passes):
            res = self._one_pass(i, s, mu, w0, p)
            w0 = np.asarray(res.weights, float)
        return self._control_trace(i, res, s, mun)

    def _one_pass(self, i: int, s: dict, mu, w0, p: int = 0):
        """One run of configuration ``i`` over its group's record ``s`` from rest with weights ``w0``
        (pass ``p``: a drifting rig's time advanced by p records)."""
        job = self.jobs[i]
        spec = self.group_specs[job.group]
        dt = self.dtype
        if s["tv"] is not None:
            return self._drifting_run(i, s, mu, w0, p)
        plant_ss = signals_np.state_space(tuple(np.asarray(m) for m in s["mats"]), self.fs)
        plant_ss = plant_ss._replace(A=jnp.asarray(plant_ss.A, dt), B=jnp.asarray(plant_ss.B, dt),
                                     C=jnp.asarray(plant_ss.C, dt), D=jnp.asarray(plant_ss.D, dt))
        return fxlms.control(
            jnp.asarray(s["desired"], dt), plant_ss, jnp.asarray(s["models"], dt), job.n_taps, job.delay,
            jnp.asarray(mu, dt), reference=spec["reference"], leakage=job.leakage,
            power_normalization=job.pn,
            drive_limit=None if math.isinf(job.drive_limit) else job.drive_limit, dac_delay=job.dac_delay,
            variant=job.variant, mu_schedule=schedule_fn(job.schedule, self.fs),
            w0=None if w0 is None else jnp.asarray(w0, dt),
        )

    def _drifting_run(self, i: int, s: dict, mu, w0, p: int = 0):
        """Configuration ``i`` on its drifting rig (:func:`qcar_jax.sim.drift.fxlms_run` from the start
        of control): an object with the fields of an FxLMS result that :meth:`_control_trace` reads."""
        import types

        from qcar_jax.sim import drift

        job = self.jobs[i]
        spec = self.group_specs[job.group]
        rig = s["tv"][0]
        dt = self.dtype
        plant0 = signals_np.state_space(tuple(jnp.asarray(m, dt) for m in rig.matrices_at(spec["t0_s"])), self.fs)
        st = fxlms.setup(jnp.asarray(s["desired"], dt), plant0, jnp.asarray(s["models"], dt), job.n_taps, job.delay,
                         jnp.asarray(mu, dt), reference=spec["reference"], leakage=job.leakage, power_normalization=job.pn,
                         drive_limit=None if math.isinf(job.drive_limit) else job.drive_limit, dac_delay=job.dac_delay,
                         variant=job.variant, w0=None if w0 is None else jnp.asarray(w0, dt), fs=self.fs, dtype=dt)
        final, out = drift.fxlms_run(rig, st.inputs, st.params, st.state, t0=spec["t0_s"] + p * job.n / self.fs, variant=job.variant,
                                     mu_schedule=schedule_fn(job.schedule, self.fs))
        return types.SimpleNamespace(error=out.error, response=out.response, drive=out.drive, weights=final.weights,
                                     filtered_reference_power=st.filtered_reference_power, mu=st.params.mu)

    def _control_trace(self, i: int, res, s: dict, mun) -> dict:
        """The trace of configuration ``i`` from its control run ``res`` (an FxLMS result) on
        its group's signals ``s``; ``mun`` its normalised steps."""
        k = self.id_of_row[i]
        id_px = self.id_runner.power(self.id_runner.jobs[k]) if k >= 0 else None
        return {"kind": "control", "fs": self.fs, "desired": s["desired"], "delay": self.jobs[i].delay,
                "error": np.asarray(res.error, float), "response": np.asarray(res.response, float),
                "drive": np.asarray(res.drive, float), "weights": np.asarray(res.weights, float),
                "models": s["models"], "filtered_reference_power": np.asarray(res.filtered_reference_power, float),
                "mu": np.asarray(res.mu, float), "mu_normalized": mun,
                "desired_power": s["desired_power"], "excitation_power": id_px}

    def rig_settings(self, i: int, trace: dict) -> RigSettings:
        """``best.yaml`` of configuration ``i``: its control μ_n per path as run (``trace``)."""
        px = trace.get("excitation_power")
        tuned = TunedAt(None if px is None else float(px), tuple(float(v) for v in trace["filtered_reference_power"]),
                        tuple(float(v) for v in trace["desired_power"]))
        return rig_export.rig_settings(self.sweep.settings(i), provenance=rig_export.provenance(self.sweep.name, self.sweep.sha256),
                                       notes=self.notes, control_step=StepSize(tuple(trace["mu_normalized"])), tuned_at=tuned)
