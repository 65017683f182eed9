"""``stage: twr`` — FRF-inverse iterative drive correction (:mod:`qcar_jax.twr`) as a sweep.

The ``twr:`` section holds the fields of :class:`qcar_jax.spec.twr.TwrSettings` (every one may
be an axis, ``twr.alpha``, ``twr.nperseg``, …); ``twr.seed: null`` (the default) uses the
configuration's ``seed`` for the identification noise. The desired response is the control
stage's: ``control.desired`` (shaped road noise through the plant, or a recorded file), of
``duration_s`` (default 600 s; give it). The rig is the linear ``plant`` (discretised with
``plant.method`` and ``plant.input_delay_samples``), or with ``plant.effects`` (an effect on) the
rig-like plant (:class:`qcar_jax.sim.drift.EffectsRig`: the identification record and every
playback through :func:`qcar_jax.sim.effects.simulate_rig`, its sensor noise a function of rig time,
stream ``STREAM_TWR_NOISE`` of the configuration's seed; configurations run one by one); with ``plant.drift`` it changes over rig time
from the start of identification (:mod:`qcar_jax.sim.drift`): the identification record and each
playback see the plant of their time (configurations then run one by one). ``twr.frf_update: true``
(sweepable like every ``twr`` key) re-estimates the FRF from each playback, bins whose coherence is
at least ``twr.update_min_coherence``, as commercial RPC iterations do — the one update of
:func:`qcar_jax.sim.drift.twr_playbacks` that ``qcar compare`` runs too (such configurations run one
by one); with ``new_recording`` the preparation's playbacks of A are then played and B starts from
the FRF they leave.

Configurations are batched by desired-response group (seed × plant × desired × length) and
:func:`qcar_jax.twr.static_signature` (one compilation each); each batch is one
:func:`qcar_jax.twr.twr_sweep` call (a ``vmap`` over the rest) for its configurations on a
constant plant without the FRF update.

Columns (``results.csv``): ``rms_error_pct_<path>`` / ``db_reduction_<path>`` of the last
playback (over the last ``engine.final_window`` samples), ``convergence_time_s_<path>`` = the
*rig time* (identification + n × (playback + overhead)) at the playback from which the error
stays within ±3 dB of its final value (:func:`qcar_jax.twr.convergence_iteration`),
``wiener_*`` NaN (no FIR floor applies), ``diverged``, ``rig_time_s`` (all playbacks),
``n_iter``, ``drive_rms`` (last drive, m/s), ``coherence_band_mean_<path>``. Per-playback
metrics go to ``twr_iterations.csv``. TWR has no online rig settings: instead of
``best.yaml`` the selected configuration is written to ``best_twr.yaml`` (its validated TWR
settings and metrics) and its final drive to ``best_drive.npy`` ((n,) road velocity, m/s).
"""

from __future__ import annotations

import csv
import datetime
import io
import os

import jax.numpy as jnp
import numpy as np

from qcar_jax.spec.plant import PlantSpec
from qcar_jax.spec.signals import desired_spec
from qcar_jax.spec.twr import TwrSettings, parse_twr
from qcar_jax.sweep import signals_np
from qcar_jax.sweep.config import Sweep, new_recording, run_samples
from qcar_jax.sweep.protocol import Batch, Phase, StageBase
from qcar_jax.sweep.stages import PATHS, Keyed, derive_columns, new_recording_columns, put_per_path

__all__ = ["TwrStage", "twr_settings"]


def twr_settings(sweep: Sweep, i: int) -> TwrSettings:
    """The TWR settings of configuration ``i`` (``twr.seed: null``: the configuration's seed);
    a :class:`~qcar_jax.spec.schema.SpecError` names ``twr.<key>``."""
    c = dict(sweep.value(i, "twr"))
    if c.get("seed") is None:
        c["seed"] = int(sweep.value(i, "seed"))
    return parse_twr(c, sweep.config["fs"], where="twr")


class TwrStage(StageBase):
    """``stage: twr`` (see the module docstring): a :class:`~qcar_jax.sweep.protocol.Stage`
    with no rig settings (no ``best.yaml``); :meth:`write_extra` writes ``best_twr.yaml`` /
    ``best_drive.npy`` instead. ``tap_strategy`` is None (no FIR filters; the argument is the
    engine's, unused)."""

    name = "twr"

    def __init__(self, sweep: Sweep, dtype, tap_strategy: str | None = None):
        from qcar_jax import twr

        super().__init__(sweep, dtype)
        self.cfgs = [twr_settings(sweep, i) for i in range(len(sweep))]
        cols = {p: sweep.column(p) for p in ("seed", "plant", "control")}
        self.groups = Keyed()
        self.specs = []
        gid = []
        for i in range(len(sweep)):
            spec = {"seed": cols["seed"][i], "plant": cols["plant"][i], "desired": cols["control"][i]["desired"],
                    "n": run_samples(sweep, i, "control")}
            gid.append(self.groups.add(spec))
        self.gid = np.array(gid, int)
        self.sig = [twr.static_signature(c) for c in self.cfgs]
        self.n_iter_max = max(c.n_iter for c in self.cfgs)
        self.new_recording = new_recording(sweep)  # (qcar_jax.spec.compare.NewRecording, or None)
        self._cache: dict = {}
        self._cache_b: dict = {}
        self._playback_rigs: dict = {}
        self._results = None

    # ---- signals
    def signals(self, g: int):
        """``(dss, desired (n, 2) G)`` of desired-response group ``g`` (float64 host copies cached)."""
        if g not in self._cache:
            spec = self.groups.values[g]
            fs, n = self.fs, spec["n"]
            plant_spec = PlantSpec.from_mapping(spec["plant"])
            d = signals_np.desired_response(desired_spec(spec["desired"]), plant_spec, spec["seed"], n, fs)
            mats = signals_np.rig_matrices(plant_spec, fs)
            self._cache = {g: (mats, d, signals_np.drifting_rig(plant_spec, fs))}  # one group at a time (batches are sorted by group)
        mats, d, _ = self._cache[g]
        dss = signals_np.state_space(tuple(jnp.asarray(m, self.dtype) for m in mats), self.fs)
        return dss, jnp.asarray(d, self.dtype)

    def desired_b(self, g: int):
        """Recording B of group ``g`` (``new_recording``: its ``desired``, default ``control.desired``'s,
        with noise seed ``new_recording.seed``, default the group's seed + 1) as ``(n, 2)`` [G]."""
        if g not in self._cache_b:
            from qcar_jax.spec.schema import SpecError

            spec, nr = self.groups.values[g], self.new_recording
            des = nr.desired if nr.desired is not None else spec["desired"]
            seed = int(nr.seed) if nr.seed is not None else int(spec["seed"]) + 1
            d = signals_np.desired_response(desired_spec(des), PlantSpec.from_mapping(spec["plant"]), seed, spec["n"], self.fs)
            if d.shape[0] < spec["n"]:
                raise SpecError("new_recording.desired.file", f"has {d.shape[0]} samples, fewer than the run's {spec['n']} (B is played as long as A)")
            self._cache_b = {g: d}
        return jnp.asarray(self._cache_b[g], self.dtype)

    def _on_b(self, jobs, g: int) -> list[dict]:
        """Configurations ``jobs`` prepared on A (identification, ``prepare_playbacks`` playbacks of A:
        without an FRF update they leave B's start unchanged and only take rig time; with
        ``twr.frf_update`` they are played and B starts from the FRF they leave) and played on B;
        rig times from B's first playback."""
        from qcar_jax import twr

        d_b = self.desired_b(g)
        vec, one = self._split(jobs, g)
        out = {}
        if vec:
            dss, _ = self.signals(g)
            for j, r in zip(vec, twr.twr_sweep([self.cfgs[j] for j in vec], dss=dss, desired=d_b, metrics_window=self._window(g))):
                r["rig_time_s"] = r["rig_time_s"] - r["config"].id_duration_s
                r["convergence_rig_time_s"] = r["convergence_rig_time_s"] - r["config"].id_duration_s
                out[j] = r
        for j in one:
            out[j] = self._one_on_b(self.cfgs[j], g, d_b)
        return [out[int(j)] for j in jobs]

    def _one_on_b(self, c: TwrSettings, g: int, d_b) -> dict:
        """One configuration prepared on A and played on B, on the rig of each playback's time."""
        from qcar_jax import twr
        from qcar_jax.sim import drift

        rig = self.playback_rig(g)
        prep = self.new_recording.prepare_playbacks
        n = int(self.groups.values[g]["n"])
        est, _, _ = drift.twr_identify(rig, c, dtype=d_b.dtype)
        t0 = c.id_duration_s
        if c.frf_update and prep:  # the preparation's playbacks of A update the FRF B starts from
            _, d_a = self.signals(g)
            pa = drift.twr_playbacks(rig, d_a, est, c, t0=t0, n_iter=prep, metrics_window=self._window(g))
            est, t0 = pa["frf"], float(pa["rig_time_s"][-1])
        else:
            t0 += prep * (n / self.fs + c.overhead_s_per_iteration)
        r = drift.twr_playbacks(rig, d_b, est, c, t0=t0, n_iter=c.n_iter, metrics_window=self._window(g))
        conv = np.minimum(twr.convergence_iteration(r["rms_error_pct"]), c.n_iter - 1)
        return {"rms_error_pct": r["rms_error_pct"], "db_reduction": r["db_reduction"], "diverged": r["diverged"],
                "rig_time_s": r["rig_time_s"] - t0, "convergence_rig_time_s": r["rig_time_s"][conv] - t0}

    def rig(self, g: int):
        """Group ``g``'s :class:`qcar_jax.sim.drift.DriftingRig` (``plant.drift``), or None: constant."""
        self.signals(g)
        return self._cache[g][2]

    def rig_like(self, g: int) -> bool:
        """Whether group ``g`` plays on the rig-like plant (``plant.effects`` with an effect on)."""
        from qcar_jax.sweep.effects_stage import plant_effects_on

        return plant_effects_on(self.groups.values[g]["plant"])

    def playback_rig(self, g: int):
        """The rig the one-by-one runs play on: the rig-like plant (``plant.effects``:
        :func:`qcar_jax.sweep.effects_stage.rig_like_rig`, drifting with ``plant.drift``, its sensor
        noise a function of rig time from ``fold_in(PRNGKey(seed), STREAM_TWR_NOISE)``), else
        :meth:`rig`, or the constant plant's :class:`~qcar_jax.sim.drift.DriftingRig`
        (``twr.frf_update`` on a constant plant)."""
        if g not in self._playback_rigs:
            spec = self.groups.values[g]
            if self.rig_like(g):
                import jax

                from qcar_jax.sweep.effects_stage import STREAM_TWR_NOISE, rig_like_rig

                key = jax.random.fold_in(jax.random.PRNGKey(int(spec["seed"])), STREAM_TWR_NOISE)
                rig = rig_like_rig(spec["plant"], self.fs, key)
            else:
                rig = self.rig(g) or signals_np.drifting_rig(PlantSpec.from_mapping(spec["plant"]), self.fs, constant_too=True)
            self._playback_rigs = {g: rig}  # one group at a time (batches are sorted by group)
        return self._playback_rigs[g]

    def _split(self, jobs, g: int) -> tuple[list[int], list[int]]:
        """``jobs`` as (those :func:`qcar_jax.twr.twr_sweep` runs vectorised: a constant linear plant,
        no FRF update; those run one by one: a drifting or rig-like plant, or ``twr.frf_update``)."""
        jobs = [int(j) for j in jobs]
        if self.rig(g) is not None or self.rig_like(g):
            return [], jobs
        return [j for j in jobs if not self.cfgs[j].frf_update], [j for j in jobs if self.cfgs[j].frf_update]

    def _one_by_one(self, jobs, g: int) -> list[dict]:
        """Configurations ``jobs`` of group ``g``, one by one: identification from rig time 0
        (:func:`qcar_jax.sim.drift.twr_identify`), then the playbacks each on the plant of its time,
        with the FRF update where ``twr.frf_update`` (:func:`qcar_jax.sim.drift.twr_playbacks`);
        dicts as :func:`qcar_jax.twr.twr_sweep` gives."""
        from qcar_jax import twr
        from qcar_jax.sim import drift

        rig = self.playback_rig(g)
        _, d = self.signals(g)
        out = []
        for j in jobs:
            c = self.cfgs[int(j)]
            est, _, _ = drift.twr_identify(rig, c, dtype=d.dtype)
            r = drift.twr_playbacks(rig, d, est, c, t0=c.id_duration_s, n_iter=c.n_iter, metrics_window=self._window(g))
            f = np.asarray(est.freqs_hz)
            inb = (f >= c.band_hz[0]) & (f <= c.band_hz[1])
            conv = np.minimum(twr.convergence_iteration(r["rms_error_pct"]), c.n_iter - 1)
            out.append({"config": c, **{k: r[k] for k in ("rms_error_pct", "db_reduction", "drive_rms", "drive_peak",
                                                            "rig_time_s", "diverged", "final_drive")},
                        "convergence_rig_time_s": r["rig_time_s"][conv],
                        "coherence_band_mean": np.asarray(est.coherence)[inb].mean(axis=0) if inb.any() else np.full(2, np.nan)})
        return out

    def _results_of(self, jobs, g: int) -> list[dict]:
        from qcar_jax import twr

        vec, one = self._split(jobs, g)
        out = {}
        if vec:
            dss, d = self.signals(g)
            out.update(zip(vec, twr.twr_sweep([self.cfgs[j] for j in vec], dss=dss, desired=d, metrics_window=self._window(g))))
        out.update(zip(one, self._one_by_one(one, g)))
        return [out[int(j)] for j in jobs]

    def _window(self, g: int) -> int:
        return min(self.engine.final_window, int(self.groups.values[g]["n"]))

    def _run(self, jobs: np.ndarray, g: int) -> dict:
        res = self._results_of(jobs, g)
        N = self.n_iter_max

        def pad(a):
            a = np.asarray(a, float)
            return np.concatenate([a, np.full((N - a.shape[0],) + a.shape[1:], np.nan)])

        out = {}
        if self.new_recording is not None:
            rb = self._on_b(jobs, g)
            last = [r["rms_error_pct"].shape[0] - 1 for r in rb]
            out = {"nr_rms_error_pct": np.stack([r["rms_error_pct"][k] for r, k in zip(rb, last)]).astype(float),
                   "nr_db_reduction": np.stack([r["db_reduction"][k] for r, k in zip(rb, last)]).astype(float),
                   "nr_convergence_time_s": np.stack([r["convergence_rig_time_s"] for r in rb]).astype(float),
                   "nr_diverged": np.array([r["diverged"] for r in rb], bool),
                   "nr_rig_time_s": np.array([r["rig_time_s"][k] for r, k in zip(rb, last)], float)}
        return out | {
            "iter_rms_error_pct": np.stack([pad(r["rms_error_pct"]) for r in res]),
            "iter_db_reduction": np.stack([pad(r["db_reduction"]) for r in res]),
            "iter_drive_rms": np.stack([pad(r["drive_rms"]) for r in res]),
            "iter_rig_time_s": np.stack([pad(r["rig_time_s"]) for r in res]),
            "convergence_rig_time_s": np.stack([r["convergence_rig_time_s"] for r in res]).astype(float),
            "coherence_band_mean": np.stack([r["coherence_band_mean"] for r in res]).astype(float),
            "n_iter": np.array([r["config"].n_iter for r in res], int),
            "diverged": np.array([r["diverged"] for r in res], bool),
        }

    def phases(self) -> list[Phase]:
        def batches():
            out = []
            keys = [(int(g), s) for g, s in zip(self.gid, self.sig)]
            item = np.dtype(np.float64 if self.dtype == jnp.float64 else np.float32).itemsize
            for key in dict.fromkeys(keys):
                idx = np.array([i for i, k in enumerate(keys) if k == key], int)
                g = key[0]
                n = int(self.groups.values[g]["n"])
                c0 = self.cfgs[int(idx[0])]
                n_id = c0.id_samples_at(self.fs)
                cb = item * (12 * n + 4 * n_id + 8 * c0.nperseg) + 1024
                out.append(Batch(f"twr nperseg={c0.nperseg} n_iter={c0.n_iter}", idx, np.full(len(idx), g), n, cb,
                                 item * 4 * n, lambda jobs, g_max, cb_, g=g: self._run(jobs, g), kernel="twr"))
            return out

        work = float(sum(c.n_iter * self.groups.values[g]["n"] for c, g in zip(self.cfgs, self.gid)))
        return [Phase("twr", len(self.cfgs), work, batches, self._done)]

    def _done(self, results: dict) -> None:
        self._results = results

    def rows(self) -> dict[str, np.ndarray]:
        r = self._results
        n = len(self.cfgs)
        last = r["n_iter"] - 1
        rows: dict[str, np.ndarray] = {}
        put_per_path(rows, "", "rms_error_pct", r["iter_rms_error_pct"][np.arange(n), last])
        put_per_path(rows, "", "db_reduction", r["iter_db_reduction"][np.arange(n), last])
        put_per_path(rows, "", "convergence_time_s", r["convergence_rig_time_s"])
        put_per_path(rows, "", "wiener_rms_error_pct", np.full((n, 2), np.nan))
        put_per_path(rows, "", "coherence_band_mean", r["coherence_band_mean"])
        rows["rig_time_s"] = r["iter_rig_time_s"][np.arange(n), last]
        rows["n_iter"] = r["n_iter"].astype(int)
        rows["drive_rms"] = r["iter_drive_rms"][np.arange(n), last]
        rows["diverged"] = r["diverged"].astype(bool)
        derive_columns(rows)
        if self.new_recording is not None:
            new_recording_columns(rows, r)
            rows["new_recording_rig_time_s"] = r["nr_rig_time_s"]
        return rows

    def trace(self, i: int) -> dict:
        """Configuration ``i`` re-run by :func:`qcar_jax.twr.twr_sweep`: its last playback."""
        from qcar_jax import plant

        g = int(self.gid[i])
        dss, d = self.signals(g)
        res = self._results_of([i], g)[0]
        if self._split([i], g)[0]:
            y = np.asarray(plant.simulate(dss, jnp.asarray(res["final_drive"], d.dtype)), float)
        else:  # the last playback on the rig of its time (drifting; rig-like: its noise of that time)
            c = self.cfgs[i]
            t_last = c.id_duration_s + (c.n_iter - 1) * (d.shape[0] / self.fs + c.overhead_s_per_iteration)
            y = np.asarray(self.playback_rig(g).simulate(jnp.asarray(res["final_drive"], d.dtype), t_last), float)
        d = np.asarray(d, float)
        return {"kind": "control", "fs": self.fs, "delay": 0, "desired": d, "error": d - y, "response": y,
                "drive": np.asarray(res["final_drive"], float), "models": None, "twr": res}

    # ---- outputs
    def write_extra(self, out_dir: str, best_i, trace, metrics: dict) -> list[str]:
        """``twr_iterations.csv`` (every configuration, every playback) and, for the selected
        configuration, ``best_twr.yaml`` + ``best_drive.npy``. Returns the file names."""
        import yaml

        from qcar_jax import __version__
        from qcar_jax.common.io import atomic_path, write_text_atomic

        r = self._results
        buf = io.StringIO()
        w = csv.writer(buf, lineterminator="\n")
        w.writerow(["config", "iteration", "rig_time_s", *(f"rms_error_pct_{p}" for p in PATHS),
                    *(f"db_reduction_{p}" for p in PATHS), "drive_rms"])
        for i in range(len(self.cfgs)):
            for k in range(int(r["n_iter"][i])):
                w.writerow([i, k + 1, f"{r['iter_rig_time_s'][i, k]:.9g}",
                            *(f"{v:.9g}" for v in r["iter_rms_error_pct"][i, k]),
                            *(f"{v:.9g}" for v in r["iter_db_reduction"][i, k]), f"{r['iter_drive_rms'][i, k]:.9g}"])
        write_text_atomic(os.path.join(out_dir, "twr_iterations.csv"), buf.getvalue())
        files = ["twr_iterations.csv"]
        if best_i is None:
            return files
        c = self.cfgs[best_i]
        tw = trace["twr"]
        doc = {
            "schema": "qcar-twr-settings/1",
            "fs": float(self.fs),
            "twr": c.to_dict(),
            "playback_s": float(trace["desired"].shape[0] / self.fs),
            "per_iteration": {
                "rig_time_s": [float(v) for v in tw["rig_time_s"]],
                **{f"rms_error_pct_{p}": [float(v) for v in tw["rms_error_pct"][:, k]] for k, p in enumerate(PATHS)},
            },
            "metrics": metrics,
            "provenance": {"sweep": self.sweep.name, "sweep_sha256": self.sweep.sha256, "package_version": __version__,
                           "created": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")},
        }
        text = "# TWR settings of the selected configuration (no online rig settings; drive in best_drive.npy)\n"
        write_text_atomic(os.path.join(out_dir, "best_twr.yaml"), text + yaml.safe_dump(doc, sort_keys=False, default_flow_style=None, width=100))
        with atomic_path(os.path.join(out_dir, "best_drive.npy")) as tmp, open(tmp, "wb") as fh:
            np.save(fh, np.asarray(trace["drive"], float))
        return files + ["best_twr.yaml", "best_drive.npy"]

