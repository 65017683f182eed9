"""``stage: id`` / ``stage: control`` on the rig-like plant (``plant.effects``, issue 11).

:func:`id_stage` and :func:`control_stage` are the registry's runners of those stages. With no
``plant.effects`` section, or with every effect off in every configuration, they return the
vectorised :class:`~qcar_jax.sweep.stages.IdStage` / :class:`~qcar_jax.sweep.stages.ControlStage`
unchanged (so an effects-off sweep is the ideal sweep, bit for bit). When any configuration
turns an effect on, every configuration runs closed around :func:`qcar_jax.sim.effects.make_rig`:

* identification: the excitation is played through :func:`qcar_jax.sim.effects.simulate_rig`
  (sensor-noise key from the configuration's seed) and both paths are identified by LMS
  (the same call as the ideal stage's trace, :func:`qcar_jax.lms.identify_plant`); the final
  models are then held fixed on a validation segment played through the same rig;
* control: :func:`qcar_jax.sim.loop.control_on_rig` (variants ``fxlms`` / ``modified``)
  with the models identified *on that rig variant*.

Configurations run one after another (the rig's RK4 plant is a per-configuration scan; its
effect parameters are pytree leaves, so a new value does not recompile). Metrics are
:mod:`qcar_jax.metrics` on the full traces, over the same windows as the vectorised stages
(``engine.final_window``; convergence: ``engine.convergence_window_s`` / ``window_s``).
The Wiener floors assume a linear plant and are NaN here. ``plant.input_delay_samples`` adds
to ``plant.effects.delay_samples`` (one transport delay).

With ``plant.drift`` the quarter car of the rig-like plant drifts over rig time from the start of
identification (:class:`qcar_jax.sim.drift.EffectsRig`: per drift segment its parameters, the rig
state carried across segment edges; the effects stay): the identification record from rig time
0, its validation segment right after it, control from the end of both (as on the linear plant),
with the same sensor-noise streams as the constant rig's.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from qcar_jax.spec.plant import PlantSpec
from qcar_jax.spec.sweep import EngineSpec
from qcar_jax.sweep.config import Sweep, SweepError
from qcar_jax.sweep.protocol import Batch, Phase
from qcar_jax.sweep.stages import (
    ControlStage,
    IdStage,
    id_signals,
    id_validation_excitation,
    identify_full,
    schedule_fn,
    smooth_s_of,
)

__all__ = ["RigControlStage", "RigIdStage", "control_stage", "effects_on", "id_stage", "plant_effects_on", "rig_like_rig"]

STREAM_ID_NOISE, STREAM_CONTROL_NOISE = 2, 3  # sensor-noise key = fold_in(PRNGKey(seed), stream)
STREAM_VALIDATION_NOISE = 5  # the ID validation segment's sensor noise
STREAM_TWR_NOISE = 6  # stage twr on the rig-like plant: its rig-time sensor noise (sweep/twr_stage.py)


def effects_on(sweep: Sweep) -> bool:
    """True when any configuration turns a rig effect on."""
    return any(plant_effects_on(p) for p in sweep.column("plant"))


def id_stage(sweep: Sweep, dtype, tap_strategy: str | None = None):
    """The quarter car's ``id`` stage: :class:`RigIdStage` when effects are on, else
    ``stages.IdStage`` (the full car's is chosen before, by :mod:`qcar_jax.sweep.stage_select`)."""
    return (RigIdStage if effects_on(sweep) else IdStage)(sweep, dtype, tap_strategy)


def control_stage(sweep: Sweep, dtype, tap_strategy: str | None = None):
    """The quarter car's ``control`` stage: :class:`RigControlStage` when effects are on, else
    ``stages.ControlStage`` (the full car's is chosen before, by :mod:`qcar_jax.sweep.stage_select`)."""
    if not effects_on(sweep):
        return ControlStage(sweep, dtype, tap_strategy)
    from qcar_jax.sim.loop import LOOP_VARIANTS

    bad = sorted({v for v in sweep.column("control.variant") if v not in LOOP_VARIANTS})
    if bad:
        raise SweepError("control.variant", f"{bad[0]!r} has no rig-like-plant loop; with plant.effects use one of {list(LOOP_VARIANTS)}")
    return RigControlStage(sweep, dtype, tap_strategy)


def _rig_of(plant_spec: dict):
    """``(QuarterCarParams, RigEffects)`` of a validated ``plant`` section with effects."""
    from qcar_jax.sim.effects import rig_of_plant

    return rig_of_plant(PlantSpec.from_mapping(plant_spec))


def plant_effects_on(plant_spec: dict) -> bool:
    """True when a validated ``plant`` section turns a rig effect on."""
    from qcar_jax.common import effects_numpy

    return plant_spec.get("effects") is not None and not effects_numpy.is_linear(plant_spec["effects"])


def rig_like_rig(plant_spec: dict, fs: float, key=None):
    """The rig-like plant of a validated ``plant`` section as a :class:`qcar_jax.sim.drift.EffectsRig`
    (with ``plant.drift``: its quarter car per drift segment; else constant); ``key``: its sensor
    noise as a function of rig time (None: give ``noise=`` to its ``simulate`` / ``fxlms_block``)."""
    from qcar_jax.sim.drift import EffectsRig
    from qcar_jax.spec.drift import check_drift

    pp, eff = _rig_of(plant_spec)
    drift = plant_spec.get("drift")
    return EffectsRig(pp, eff, fs, key, drift=check_drift(dict(drift), "plant.drift") if drift else None)


def _drifting_rig_like(plant_spec: dict, fs: float):
    """:func:`rig_like_rig` with ``plant.drift``, or None: constant."""
    return rig_like_rig(plant_spec, fs) if plant_spec.get("drift") else None


def _rig_response(plant_spec: dict, x, fs: float, dtype, key, t0_s: float) -> np.ndarray:
    """The rig-like plant's measured response ``(n, 2)`` [G] to ``x (n,)`` [m/s] from rest, with
    the sensor noise of ``key`` (:func:`qcar_jax.sim.effects.simulate_rig`); with ``plant.drift``
    played from rig time ``t0_s`` [s] on the plant of each sample's time (the same noise)."""
    from qcar_jax.sim.effects import sensor_noise, simulate_rig

    u = jnp.asarray(x, dtype)
    rig = _drifting_rig_like(plant_spec, fs)
    if rig is None:
        pp, eff = _rig_of(plant_spec)
        return np.asarray(simulate_rig(pp, eff, u, fs, key), float)
    return np.asarray(rig.simulate(u, t0_s, noise=sensor_noise(rig.effects, u.shape[0], u.dtype, key)), float)


def _key(seed: int, stream: int):
    return jax.random.fold_in(jax.random.PRNGKey(int(seed)), stream)


def _metrics(error: np.ndarray, signal: np.ndarray, fs: float, engine: EngineSpec) -> dict:
    """RMS error %, dB reduction, convergence time (each (2,)) and divergence (bool)."""
    from qcar_jax import metrics

    n = error.shape[0]
    w = min(int(engine.final_window), n)
    e, s = jnp.asarray(error), jnp.asarray(signal)  # float64 only when jax x64 is on
    smooth = min(smooth_s_of(engine), 0.4 * n / fs)  # (a short record: the window must fit)
    block = min(float(engine.window_s), smooth)
    div = bool(np.any(np.asarray(metrics.diverged(e, s, w))))
    with np.errstate(all="ignore"):
        conv = np.asarray(metrics.convergence_time_s(e, fs, window_s=smooth, final_window=w, block_s=block), float)
    return {"rms_error_pct": np.asarray(metrics.rms_error_pct(e, s, w), float),
            "db_reduction": np.asarray(metrics.db_reduction(e, s, fs, w), float),
            "convergence_time_s": np.where(div, np.nan, conv), "diverged": div}


def _one_batch(label: str, n_jobs: int, n_samples: int, run) -> Batch:
    return Batch(label, np.arange(n_jobs), np.zeros(n_jobs, int), int(n_samples), 64 * int(n_samples), 0, run,
                 max_chunk=1 << 30, kernel="rig")


def _collect(outs: list[dict]) -> dict:
    return {k: np.stack([np.asarray(o[k]) for o in outs]) for k in outs[0]}


class _RigIdentifier:
    """Rig identification of :class:`~qcar_jax.sweep.stages.IdJob` s (shared by both stages)."""

    def __init__(self, runner, fs: float, dtype, engine: dict):
        self.runner, self.fs, self.dtype, self.engine = runner, fs, dtype, engine

    def identify(self, job) -> dict:
        spec = self.runner.group_specs[job.group]
        x, _ = id_signals(spec, self.fs)
        y = _rig_response(spec["plant"], x, self.fs, self.dtype, _key(spec["seed"], STREAM_ID_NOISE), 0.0)
        px = float(np.mean(x**2))
        mun = np.asarray(job.mu_normalized, float)
        mu = job.raw_steps(px)
        res = identify_full(x, y, mu, job, self.fs, self.dtype)
        return {"x": x, "y": y, "px": px, "mu": mu, "mu_normalized": mun, "res": res}

    def validate(self, job, weights: np.ndarray, x_id: np.ndarray) -> dict:
        """The final models held fixed on a validation segment played through the same rig
        (its own sensor-noise stream; drifting: right after identification, on the plant of its time);
        misalignment is NaN (the rig-like plant has no impulse response)."""
        from qcar_jax.common import validation

        spec = self.runner.group_specs[job.group]
        xv = id_validation_excitation(spec, self.fs, x_id)
        yv = _rig_response(spec["plant"], xv, self.fs, self.dtype, _key(spec["seed"], STREAM_VALIDATION_NOISE), spec["n"] / self.fs)
        return {"validation_rms_error_pct": validation.validation_rms_error_pct(weights, xv, yv),
                "misalignment_db": np.full(2, np.nan)}

    def run(self, jobs: np.ndarray, want_weights: bool) -> dict:
        outs = []
        l_max = max(j.n_taps for j in self.runner.jobs)
        for j in jobs:
            r = self.identify(self.runner.jobs[int(j)])
            err = np.asarray(r["res"].error, float)
            o = _metrics(err, r["y"], self.fs, self.engine)
            o.update(mu=r["mu"], mu_normalized=r["mu_normalized"], excitation_power=r["px"])
            o.update(self.validate(self.runner.jobs[int(j)], np.asarray(r["res"].weights, float), r["x"]))
            if want_weights:
                w = np.asarray(r["res"].weights, float)
                o["weights"] = np.pad(w, ((0, 0), (0, l_max - w.shape[1])))
            outs.append(o)
        return _collect(outs)


_NOTE = ("plant effects on: every configuration ran on the rig-like plant (qcar_jax.sim.effects / qcar_jax.sim.loop), "
         "one after another; the Wiener floors assume a linear plant and are NaN")


class RigIdStage(IdStage):
    """``stage: id`` with ``plant.effects``: LMS identification of the rig-like plant."""

    def __init__(self, sweep: Sweep, dtype, tap_strategy: str | None = None):
        super().__init__(sweep, dtype, tap_strategy)
        self.rig = _RigIdentifier(self.runner, self.fs, dtype, self.engine)
        self.runner.wiener = lambda: np.full((len(self.runner.jobs), 2), np.nan)
        self.notes.append(_NOTE)

    def phases(self) -> list[Phase]:
        jobs = self.runner.jobs
        n_max = max(j.n for j in jobs)

        def batches():
            return [_one_batch("identification on the rig-like plant", len(jobs), n_max, lambda jb, g, cb: self.rig.run(jb, False))]

        return [Phase("identification", len(jobs), float(sum(j.n for j in jobs)), batches, self._done)]

    def trace(self, i: int) -> dict:
        r = self.rig.identify(self.runner.jobs[i])
        res = r["res"]
        return {"kind": "id", "fs": self.fs, "input": r["x"], "desired": r["y"], "error": np.asarray(res.error, float),
                "output": np.asarray(res.output, float), "models": np.asarray(res.weights, float),
                "excitation_power": r["px"], "mu": r["mu"], "mu_normalized": r["mu_normalized"]}


class RigControlStage(ControlStage):
    """``stage: control`` with ``plant.effects``: identification and FxLMS on the rig-like plant."""

    def __init__(self, sweep: Sweep, dtype, tap_strategy: str | None = None):
        super().__init__(sweep, dtype, tap_strategy)
        self.rig = _RigIdentifier(self.id_runner, self.fs, dtype, self.engine)
        self.notes.append(_NOTE)

    def phases(self) -> list[Phase]:
        out = []
        if self.id_runner.jobs:
            ids = self.id_runner.jobs
            n_id = max(j.n for j in ids)

            def id_batches():
                return [_one_batch("identification on the rig-like plant", len(ids), n_id, lambda jb, g, cb: self.rig.run(jb, True))]

            out.append(Phase("identification", len(ids), float(sum(j.n for j in ids)), id_batches, self._id_done))
        n_max = max(j.n for j in self.jobs)

        def batches():
            return [_one_batch("control on the rig-like plant", len(self.jobs), n_max, lambda jb, g, cb: self._run_jobs(jb))]

        out.append(Phase("control", len(self.jobs), float(sum(j.n for j in self.jobs)), batches, self._done))
        return out

    def _control(self, i: int):
        from qcar_jax.sim.loop import control_on_rig

        job = self.jobs[i]
        spec = self.group_specs[job.group]
        s = self.signals(job.group)
        mu, mun = job.steps(s["f_power"], s["desired_power"])
        pp, eff = _rig_of(spec["plant"])
        dt = self.dtype
        w0 = self.initial_weights(i, mu)  # control.init: from the models identified on the rig-like plant
        args = (jnp.asarray(s["desired"], dt), jnp.asarray(s["models"], dt), job.n_taps, job.delay, jnp.asarray(mu, dt))
        kw = {"reference": spec["reference"], "leakage": job.leakage, "power_normalization": job.pn,
              "drive_limit": None if math.isinf(job.drive_limit) else job.drive_limit, "dac_delay": job.dac_delay,
              "variant": job.variant, "mu_schedule": schedule_fn(job.schedule, self.fs),
              "key": _key(spec["seed"], STREAM_CONTROL_NOISE), "w0": None if w0 is None else jnp.asarray(w0, dt)}
        rig = _drifting_rig_like(spec["plant"], self.fs)
        if rig is None:
            res = control_on_rig(args[0], pp, eff, *args[1:], fs=self.fs, **kw)
        else:  # plant.drift: from the rig time control starts at, each drift segment with its quarter car
            from qcar_jax.sim.drift import control_on_effects_rig

            res = control_on_effects_rig(rig, *args, t0=spec["t0_s"], **kw)
        return res, s, mu, mun

    def _run_jobs(self, jobs: np.ndarray) -> dict:
        outs = []
        for j in jobs:
            res, s, mu, mun = self._control(int(j))
            d = np.asarray(s["desired"], float)
            delay = self.jobs[int(j)].delay
            dd = np.concatenate([np.zeros((delay, 2)), d[: d.shape[0] - delay]])
            o = _metrics(np.asarray(res.error, float), dd, self.fs, self.engine)
            o.update(mu=mu, mu_normalized=mun, f_power=np.asarray(s["f_power"], float), desired_power=np.asarray(s["desired_power"], float))
            outs.append(o)
        return _collect(outs)

    def _wiener(self, r: dict):
        nan = np.full((len(self.jobs), 2), np.nan)
        return nan, nan.copy()

    def trace(self, i: int) -> dict:
        res, s, _mu, mun = self._control(i)
        return self._control_trace(i, res, s, mun)
