"""What ``qcar tune FILE.yaml [--out DIR]`` does (its arguments: :mod:`qcar_jax.cli.tune`):
gradient-based tuning of a sweep's continuous settings.

FILE.yaml is a sweep file (``docs/sweeps.md``, loaded by :mod:`qcar_jax.sweep.config`)
with an optional top-level ``tune:`` section (:class:`qcar_jax.spec.tune.TuneSettings`), or
``{sweep: SWEEP.yaml, tune: {...}}`` (``docs/tuning.md``): :func:`load_tune_file`. The sweep's
base values — or, with ``tune.start``, a sweep's ``best.yaml`` — are the start; the data are the
sweep's own (same noise streams, plant, identification, run length) for every seed of its
``seed`` axis. Adam on log-parameters (:func:`qcar_jax.tune.gradients.multistart_adam`) minimises the
seed-averaged error-power metric from several starts at once, rejecting diverging steps
(:func:`tune_sweep`). ``control.init: wiener | file`` is honoured: FxLMS adapts from the warm
start the sweep's control stage would compute (:meth:`Problem.initial_weights`; held fixed while
Adam runs, recomputed for each evaluated setting), and ``best.yaml`` keeps that ``init``.

:func:`write_outputs` writes (atomically) into DIR: ``best.yaml`` (``qcar-rig-settings/1``) +
``best_models.npz``, ``tune_metric.png`` (metric vs iteration), ``comparison.md`` (tuned vs the
grid's best or the start, evaluated on the same data) and ``tune.json`` (the full history) —
staged and swapped in together (an earlier run's files never stay beside a new run's).

Sizes are bounded before anything is allocated: ``tune.starts``, ``tune.iterations`` and
``tune.seeds`` by :mod:`qcar_jax.spec.tune`'s bounds, the run by the sweep's ``MAX_RUN_SAMPLES``,
and the gradient's estimated memory (:func:`gradient_memory_bytes`) by ``--max-memory``.
"""

from __future__ import annotations

import copy
import dataclasses
import functools
import json
import math
import os
from typing import Any

import numpy as np

from qcar_jax.common import validation
from qcar_jax.common.io import (
    decode_text,
    did_you_mean,
    join_key,
    load_yaml_bounded,
    read_bytes_bounded,
    short_repr,
    staged_outputs,
)
from qcar_jax.spec.limits import MAX_RUN_SAMPLES
from qcar_jax.spec.schema import SpecError
from qcar_jax.spec.stepsize import StepSize
from qcar_jax.spec.tune import TUNABLE, TuneSettings, parse_tune
from qcar_jax.sweep import rig_export
from qcar_jax.sweep.config import run_length

PATHS = ("sprung", "unsprung")
OUTPUT_FILES = ("best.yaml", "best_models.npz", "tune_metric.png", "comparison.md", "tune.json")


# --------------------------------------------------------------------------- the tune file
def load_tune_file(path: str, start: str | None = None) -> tuple[Any, TuneSettings]:
    """``(Sweep, TuneSettings)`` from FILE.yaml; ``start`` (CLI ``--start``) overrides ``tune.start``.
    Every error names the file (the tune file, or the sweep file it names) and the key."""
    import hashlib

    from qcar_jax.sweep.config import SweepError, parse_sweep

    data = read_bytes_bounded(path, what="tune file")
    raw = load_yaml_bounded(decode_text(data, f"tune file {path}"), path)
    if not isinstance(raw, dict):
        raise SpecError("", "a tune file must be a YAML mapping (a sweep file with an optional tune: section)", source=path)
    raw = dict(raw)
    tune_raw = raw.pop("tune", None)
    base_dir = os.path.dirname(os.path.abspath(path))
    source = path
    if "sweep" in raw:  # form (b): {sweep: PATH, tune: {...}}
        extra = [k for k in raw if k != "sweep"]
        if extra:
            raise SpecError(join_key("", extra[0]), f"a tune file with 'sweep: FILE' has only the keys sweep and tune"
                            f"{did_you_mean(extra[0], ('sweep', 'tune'))}", source=path)
        if not isinstance(raw["sweep"], str):
            raise SpecError("sweep", f"must be the path of a sweep file, got {short_repr(raw['sweep'])}", source=path)
        source = raw["sweep"] if os.path.isabs(raw["sweep"]) else os.path.join(base_dir, raw["sweep"])
        try:
            data = read_bytes_bounded(source, what="sweep file")
            raw = load_yaml_bounded(decode_text(data, f"sweep file {source}"), source)
        except (ValueError, FileNotFoundError) as exc:
            raise SpecError("sweep", str(exc), source=path) from None
        base_dir = os.path.dirname(os.path.abspath(source))
    try:
        sweep = parse_sweep(raw, base_dir=base_dir, source=source, sha256=hashlib.sha256(data).hexdigest())
    except SweepError as exc:
        raise exc.in_file(source) from None
    if sweep.config["plant"]["preset"] == "full_car":
        raise SpecError("plant.preset", "qcar tune tunes the quarter car; tune the full car with qcar sweep (a grid)", source=source)
    if sweep.config["plant"].get("variants") is not None:
        raise SpecError("plant.variants", "qcar tune optimises on one plant; plant.variants is for a sweep's aggregate: robust", source=source)
    if sweep.stage not in TUNABLE:
        raise SpecError("stage", f"{sweep.stage} cannot be tuned; qcar tune handles stage id and stage control", source=source)
    try:
        settings = parse_tune(tune_raw, sweep.stage)
    except SpecError as exc:
        raise exc.in_file(path) from None
    start = settings.start if start is None else start
    duration_s = settings.duration_s
    if duration_s is not None and not duration_s * sweep.config["fs"] <= MAX_RUN_SAMPLES:
        raise SpecError("tune.duration_s", f"{duration_s:g} s at fs = {sweep.config['fs']:g} Hz is "
                        f"{duration_s * sweep.config['fs']:.3g} samples, more than the {MAX_RUN_SAMPLES} allowed per run",
                        source=path)
    if start == "sweep":  # this sweep's own result: output.dir/best.yaml
        start = os.path.join(sweep.output.dir, "best.yaml")
    if start is not None:
        start = os.path.abspath(start)  # relative to the current folder, like output.dir
    return sweep, dataclasses.replace(settings, start=start)


# --------------------------------------------------------------------------- start values
def start_config(sweep, start: str | None) -> tuple[dict, dict]:
    """The effective configuration to start from and a description of where it came from.

    Without ``start``: the sweep's base configuration. With a ``best.yaml``: its settings
    replace the structural and tuned settings (the full row from ``summary.json`` beside it
    when present, else the rig-settings fields mapped back).
    """
    from qcar_jax.spec import schedules
    from qcar_jax.spec.rig_settings import RigSettings, init_file_path

    cfg = copy.deepcopy(sweep.config)
    info = {"kind": "base", "path": None, "reported_metrics": None, "selection": None}
    if start is None:
        return cfg, info
    if not os.path.exists(start):
        raise FileNotFoundError(f"tune.start: {start} does not exist")
    if not os.path.isfile(start):
        raise ValueError(f"tune.start: {start} is not a regular file (give a sweep's best.yaml)")
    best = RigSettings.from_rig(start)
    info.update(kind="best.yaml", path=os.path.abspath(start), reported_metrics=best.metrics)
    summary_path = os.path.join(os.path.dirname(os.path.abspath(start)), "summary.json")
    full = None
    if os.path.exists(summary_path):
        try:
            summary = json.loads(read_bytes_bounded(summary_path, max_bytes=64 * 2**20, what="summary.json"))
        except ValueError as exc:  # (json.JSONDecodeError is a ValueError)
            raise ValueError(f"tune.start: {summary_path}: {str(exc)[:200]}") from None
        if not isinstance(summary, dict):
            raise ValueError(f"tune.start: {summary_path} is not a sweep summary (a JSON object)")
        sel = summary.get("selected") or {}
        info["selection"] = summary.get("selection")
        info["summary"] = summary_path
        if summary.get("stage") != sweep.stage:
            raise ValueError(f"tune.start: {summary_path} is from a stage {summary.get('stage')} sweep, "
                             f"this file is stage {sweep.stage}")
        full = sel.get("settings_full")
    if full is not None:
        for key in ("plant", "id", "control"):
            if key in full:
                cfg[key] = _merge_section(cfg[key], full[key], key)
        info["from"] = "summary.json settings_full"
    else:
        ident, ctrl = best.identification, best.control
        cfg["id"].update(n_taps=ident.n_taps, mu_normalized=ident.step.to_mapping(), normalized=ident.normalized,
                         leakage=ident.leakage)
        if sweep.stage == "control":
            pn = ctrl.power_normalization
            cfg["control"].update(
                variant=ctrl.variant, reference=ctrl.reference if isinstance(ctrl.reference, str) else list(ctrl.reference),
                n_taps=ctrl.n_taps, delay=ctrl.delay, mu_normalized=ctrl.step.to_mapping(), mu_ratio_sprung=None,
                mu_ratio_sprung_raw=None, leakage=ctrl.leakage, power_normalization=None if pn is None else pn.to_rig(),
                drive_limit=ctrl.drive_limit, mu_schedule=schedules.sweep_form(ctrl.mu_schedule), init=ctrl.init,
                init_file=None if ctrl.init_file is None else init_file_path(start, ctrl.init_file))
        info["from"] = "best.yaml"
    return cfg, info


def _merge_section(base: dict, new: dict, where: str) -> dict:
    out = copy.deepcopy(base)
    for k, v in new.items():
        if k in out:
            out[k] = copy.deepcopy(v)
    return out


# --------------------------------------------------------------------------- the problem
class Problem:
    """Signals of every seed and the map θ ↔ settings for one stage (see module docstring)."""

    def __init__(self, sweep, cfg: dict, settings: TuneSettings, dtype):
        import jax.numpy as jnp

        from qcar_jax.spec.plant import PlantSpec
        from qcar_jax.spec.signals import desired_spec
        from qcar_jax.sweep import recorded, signals_np
        from qcar_jax.sweep import stages as sweep_stages

        self.sweep, self.cfg, self.settings, self.dtype = sweep, cfg, settings, dtype
        self.stage = sweep.stage
        self._powers: dict = {}  # reference -> (P_f, P̄) over the seeds (control.mu_ratio_sprung_raw)
        self.fs = fs = float(cfg["fs"])
        self.seeds = list(settings.seeds) if settings.seeds is not None else self._sweep_seeds()
        plant_spec = PlantSpec.from_mapping(cfg["plant"])
        if plant_spec.drift is not None:
            raise SpecError("plant.drift", "qcar tune runs on a constant plant (its gradient is through the LTI loop); remove plant.drift to tune")
        self.plant_params = signals_np.plant_params(plant_spec)
        mats = signals_np.rig_matrices(plant_spec, fs)
        from qcar_jax.plant import StateSpace

        self.dss = StateSpace(*(jnp.asarray(m, dtype) for m in mats), 1.0 / fs)
        idc = cfg["id"]
        self.id_n = run_length(idc["duration_s"], idc["excitation"], fs, 60.0)
        if self.stage == "id" and settings.duration_s is not None:
            self.id_n = int(round(settings.duration_s * fs))
        self.id_mu = StepSize.of(idc["mu_normalized"]).values
        self.id_schedule = sweep_stages.schedule_fn(idc["mu_schedule"], fs)
        xs, ys = [], []
        need_id = self.stage == "id" or cfg["control"]["models"] is None
        if need_id:
            val = sweep_stages.id_validation_spec(idc, fs)
            self.validation_sets = []  # per seed: the models held fixed on fresh excitation
            for s in self.seeds:
                spec = {"seed": s, "plant": cfg["plant"], "excitation": idc["excitation"], "n": self.id_n, "validation": val}
                x, d = sweep_stages.id_signals(spec, fs)
                xs.append(x)
                ys.append(d)
                self.validation_sets.append(sweep_stages.id_validation_signals(spec, fs, x))
            self.x_id = np.stack(xs)
            self.y_id = np.stack(ys)
            self.excitation_power = float(np.mean(self.x_id**2))
        else:
            self.x_id = self.y_id = None
            self.excitation_power = None
        if self.stage == "id":
            return
        c = cfg["control"]
        self.n = run_length(cfg["duration_s"], c["desired"], fs, 600.0)
        if settings.duration_s is not None:
            self.n = int(round(settings.duration_s * fs))
        if not self.n > c["n_taps"]:
            raise SpecError("control.n_taps", f"must be shorter than the control run ({self.n} samples), got {c['n_taps']}")
        des = desired_spec(c["desired"])
        desired = []
        for s in self.seeds:
            d = signals_np.desired_response(des, plant_spec, s, self.n, fs)
            if d.shape[0] < self.n:  # (a recorded file shorter than the run)
                raise SpecError("tune.duration_s", f"longer than control.desired.file ({d.shape[0]} samples)")
            desired.append(d)
        self.desired = np.stack(desired)
        if c["models"] is not None:
            m = recorded.load_models(c["models"]["file"], "control.models.file")
            self.models = np.stack([m] * len(self.seeds))
        else:  # identify per seed with the ID settings (as the sweep does); not differentiated
            import jax

            from qcar_jax.tune import gradients as tune

            h_id = {"log_mu_n": jnp.log(jnp.asarray(self.id_mu, dtype)), "leakage": jnp.asarray(idc["leakage"], dtype)}
            ident = jax.jit(lambda x_, y_: tune.id_run(h_id, x_, y_, idc["n_taps"], normalized=idc["normalized"],
                                                       eps=idc["eps"], mu_schedule=self.id_schedule)[0])
            self.models = np.stack([np.asarray(ident(jnp.asarray(x, dtype), jnp.asarray(y, dtype)), float)
                                    for x, y in zip(self.x_id, self.y_id)])
        self.schedule = sweep_stages.schedule_fn(c["mu_schedule"], fs)
        self.w0 = self.initial_weights(cfg)  # control.init at the start: held fixed while Adam runs

    def initial_weights(self, cfg: dict) -> np.ndarray | None:
        """``(n_seeds, n_taps)`` W₀ of ``cfg``'s ``control.init`` per seed (None for zeros), as the
        sweep's control stage computes it (:func:`qcar_jax.common.warmstart.initial_controller`):
        ``wiener`` from the seed's models and desired record with the path weights of its raw steps
        (:func:`qcar_jax.common.warmstart.step_path_weights`), ``file`` the ``init_file``'s weights."""
        from qcar_jax.common import warmstart

        c = cfg["control"]
        init = c.get("init", "zeros")
        if init == "zeros":
            return None
        step = self.step("control", c)
        ref = c["reference"] if isinstance(c["reference"], str) else list(c["reference"])
        out = []
        for d, m in zip(self.desired, self.models):
            pf, pbar = self._seed_powers(d, m, c["reference"])
            mu = np.asarray(step.raw(c["n_taps"], pf, None if c["power_normalization"] is None else pbar), float)
            pw = warmstart.step_path_weights(mu, d, c["power_normalization"] is not None)
            out.append(warmstart.initial_controller(init, c["n_taps"], init_file=c.get("init_file"), models=m, desired=d,
                                                    delay=c["delay"], reference=ref, path_weights=pw))
        return np.stack([np.asarray(w, float) for w in out])

    @staticmethod
    def _seed_powers(d, m, reference) -> tuple[np.ndarray, np.ndarray]:
        """``(P_f (2,), P̄ (2,))`` of one seed: mean squares of P̂_i ∗ r and of the desired response."""
        from qcar_jax.sweep import signals_np

        r = signals_np.reference(d, reference)
        return np.array([np.mean(np.convolve(r, m[i])[: r.shape[0]] ** 2) for i in range(2)]), np.mean(d**2, axis=0)

    def step(self, section: str, sec: dict) -> StepSize:
        """μ_n per path of the ``section`` (``id`` / ``control``) settings ``sec`` by the sweep's
        rule (:meth:`StepSize.of`); ``control.mu_ratio_sprung_raw`` with the filtered-reference (and,
        power-normalised, desired) powers of this problem's models and desired responses over its seeds."""
        if section == "id":
            return StepSize.of(sec["mu_normalized"])
        rule = rig_export.control_rule(sec)
        if not rule.needs_powers or isinstance(sec["mu_normalized"], dict):
            return StepSize.of(sec["mu_normalized"], rule)
        pf, pbar = self._control_powers(sec["reference"])
        return StepSize.of(sec["mu_normalized"], rule, n_taps=sec["n_taps"], power=pf,
                           normalization_power=None if sec["power_normalization"] is None else pbar)

    def _control_powers(self, reference) -> tuple[np.ndarray, np.ndarray]:
        """``(P_f (2,), P̄ (2,))``: mean squares of the filtered reference and of the desired response, over the seeds."""
        key = repr(reference)
        if key not in self._powers:
            pf, pbar = zip(*(self._seed_powers(d, m, reference) for d, m in zip(self.desired, self.models)))
            self._powers[key] = (np.mean(pf, axis=0), np.mean(pbar, axis=0))
        return self._powers[key]

    def _sweep_seeds(self):
        for a in self.sweep.axes:
            if a.path == "seed":
                return [int(v) for v in a.values]
        return [int(self.cfg["seed"])]

    # ---- θ <-> settings
    def theta_layout(self) -> list[tuple[str, int]]:
        return [(p, 2 if p.endswith("mu_normalized") else 1) for p in self.settings.params]

    def theta_names(self) -> list[str]:
        names = []
        for p, size in self.theta_layout():
            if size == 2:
                names += [f"log {p}.{q}" for q in PATHS]
            elif p.endswith("reference"):
                names.append(f"{p} angle [rad]")
            else:
                names.append(f"log {p}")
        return names

    def theta_from_cfg(self, cfg: dict) -> np.ndarray:
        out = []
        for p, _ in self.theta_layout():
            sec = cfg[p.split(".")[0]]
            if p.endswith("mu_normalized"):
                out += list(np.log(self.step(p.split(".")[0], sec).values))
            elif p.endswith("leakage"):
                if not sec["leakage"] > 0:
                    raise SpecError(p, "must be > 0 to be tuned (it is tuned on a log scale); start from a small positive value")
                out.append(math.log(sec["leakage"]))
            elif p.endswith("floor"):
                pn = sec["power_normalization"]
                if pn is None:
                    raise SpecError("control.power_normalization", "is off (null): set {floor: ...} to tune its floor")
                out.append(math.log(pn["floor"]))
            else:  # reference -> angle: [w_s, w_u] = [sin φ, cos φ]
                w = _reference_weights(sec["reference"])
                out.append(math.atan2(w[0], w[1]))
        return np.asarray(out, float)

    def cfg_from_theta(self, theta) -> dict:
        cfg = copy.deepcopy(self.cfg)
        i = 0
        for p, size in self.theta_layout():
            sec = cfg[p.split(".")[0]]
            v = np.asarray(theta[i : i + size], float)
            i += size
            if p.endswith("mu_normalized"):
                sec["mu_normalized"] = {q: float(x) for q, x in zip(PATHS, np.exp(v))}
                for key in ("mu_ratio_sprung", "mu_ratio_sprung_raw"):  # (control: per path now)
                    if key in sec:
                        sec[key] = None
            elif p.endswith("leakage"):
                sec["leakage"] = float(np.exp(v[0]))
            elif p.endswith("floor"):
                sec["power_normalization"] = {**sec["power_normalization"], "floor": float(np.exp(v[0]))}
            else:
                sec["reference"] = [float(np.sin(v[0])), float(np.cos(v[0]))]
        return cfg

    def hyper(self, theta, cfg=None):
        """The hyperparameter dict of :mod:`qcar_jax.tune.gradients` (traceable in ``theta``)."""
        import jax.numpy as jnp

        cfg = self.cfg if cfg is None else cfg
        sec = cfg["control"] if self.stage == "control" else cfg["id"]
        dt = self.dtype
        h = {"log_mu_n": jnp.log(jnp.asarray(self.step(self.stage, sec).values, dt)), "leakage": jnp.asarray(sec["leakage"], dt)}
        if self.stage == "control":
            h["reference"] = jnp.asarray(_reference_weights(sec["reference"]), dt)
            if sec["power_normalization"] is not None:
                h["log_power_floor"] = jnp.log(jnp.asarray(sec["power_normalization"]["floor"], dt))
        if theta is None:
            return h
        i = 0
        for p, size in self.theta_layout():
            v = theta[i : i + size]
            i += size
            if p.endswith("mu_normalized"):
                h["log_mu_n"] = v
            elif p.endswith("leakage"):
                h["leakage"] = jnp.exp(v[0])
            elif p.endswith("floor"):
                h["log_power_floor"] = v[0]
            else:
                h["reference"] = jnp.stack([jnp.sin(v[0]), jnp.cos(v[0])])
        return h

    # ---- metrics
    def loss_fn(self):
        """``(loss(theta, *args) -> seed-mean metric [dB], args)`` for
        :func:`qcar_jax.tune.gradients.multistart_adam` (the signals travel as ``args``)."""
        import jax.numpy as jnp

        from qcar_jax.tune import gradients as tune

        o = self.settings
        window = self.sweep.engine_spec.final_window
        if self.stage == "id":
            idc = self.cfg["id"]
            x, y = jnp.asarray(self.x_id, self.dtype), jnp.asarray(self.y_id, self.dtype)

            def loss(theta, x_, y_):
                return tune.id_metric(self.hyper(theta), x_, y_, idc["n_taps"], metric=o.metric, window=window,
                                      path_weights=list(o.path_weights), normalized=idc["normalized"], eps=idc["eps"],
                                      chunk=self.settings.chunk, mu_schedule=self.id_schedule)

            return loss, (x, y)
        c = self.cfg["control"]
        d, m = jnp.asarray(self.desired, self.dtype), jnp.asarray(self.models, self.dtype)

        def loss(theta, d_, m_, dss_, w0_=None):
            return tune.control_metric(self.hyper(theta), d_, dss_, m_, n_taps=c["n_taps"], delay=c["delay"],
                                       fs=self.fs, metric=o.metric, window=window, path_weights=list(o.path_weights),
                                       w0=w0_, **self._control_static(c))

        if self.w0 is None:
            return loss, (d, m, self.dss)
        return loss, (d, m, self.dss, jnp.asarray(self.w0, self.dtype))

    def _control_static(self, c):
        return {"variant": c["variant"], "drive_limit": c["drive_limit"], "dac_delay": int(c["dac_delay"]),
                "mu_schedule": self.schedule, "chunk": self.settings.chunk}

    def _runner(self, cfg: dict):
        """Jitted forward run of ``cfg`` (cached by its static settings): ``(hyper, a, b) ->
        (error, reference signal, extra)`` for one seed."""
        import jax

        from qcar_jax.tune import gradients as tune

        if not hasattr(self, "_runners"):
            self._runners = {}
        if self.stage == "id":
            idc = cfg["id"]
            key = ("id", idc["n_taps"], idc["normalized"], idc["eps"])
            if key not in self._runners:
                def run(h, x, y):
                    w, e = tune.id_run(h, x, y, idc["n_taps"], normalized=idc["normalized"], eps=idc["eps"],
                                       mu_schedule=self.id_schedule)
                    return e, y, w
                self._runners[key] = jax.jit(run)
        else:
            c = cfg["control"]
            key = ("control", c["n_taps"], c["delay"], c["variant"], c["drive_limit"], int(c["dac_delay"]))
            if key not in self._runners:
                def run(h, d, m, w0=None):
                    e, d_del, _, p_f = tune.control_run(h, d, self.dss, m, n_taps=c["n_taps"], delay=c["delay"],
                                                        fs=self.fs, w0=w0, **self._control_static(c))
                    return e, d_del, p_f
                self._runners[key] = jax.jit(run)
        return self._runners[key]

    def evaluate(self, cfg: dict) -> dict:
        """Sweep-style metrics of ``cfg`` on every seed (forward runs), means over seeds."""
        import jax.numpy as jnp

        window = self.sweep.engine_spec.final_window
        run = self._runner(cfg)
        h = self.hyper(None, cfg)
        pairs = zip(self.x_id, self.y_id) if self.stage == "id" else zip(self.desired, self.models)
        w0 = None if self.stage == "id" else self.initial_weights(cfg)  # control.init of cfg, as the sweep computes it
        rows, third = [], []
        for i, (a, b) in enumerate(pairs):
            extra_args = () if w0 is None else (jnp.asarray(w0[i], self.dtype),)
            e, ref, x3 = run(h, jnp.asarray(a, self.dtype), jnp.asarray(b, self.dtype), *extra_args)
            rows.append(_row(e, ref, window, self.fs))
            third.append(np.asarray(x3, float))
            if self.x_id is not None:  # the ID models (tuned, or the control stage's) on fresh data
                models = third[-1] if self.stage == "id" else self.models[i]
                xv, yv = self.validation_sets[i]
                val = validation.validation_rms_error_pct(models, xv, yv)
                prefix = "" if self.stage == "id" else "id_"
                if self.stage == "id":  # the ID's rms_error_pct is the running error (the sweep's alias)
                    rows[-1].update({f"running_rms_error_pct_{p}": rows[-1][f"rms_error_pct_{p}"] for p in PATHS})
                for k, p in enumerate(PATHS):
                    rows[-1][f"{prefix}validation_rms_error_pct_{p}"] = float(val[k])
                rows[-1][f"{prefix}validation_rms_error_pct_max"] = float(np.max(val))
        extra = {"excitation_power": self.excitation_power}
        if self.stage == "id":
            extra["models"] = third[0]
        else:
            extra["filtered_reference_power"] = np.mean(third, axis=0)
            extra["desired_power"] = np.mean(self.desired**2, axis=(0, 1))
            extra["models"] = self.models[0]
        out = {k: float(np.mean([r[k] for r in rows])) for k in rows[0] if k != "diverged"}
        out["db_reduction_min"] = min(out["db_reduction_sprung"], out["db_reduction_unsprung"])
        out["rms_error_pct_max_over_seeds"] = float(np.max([r["rms_error_pct_max"] for r in rows]))
        out["diverged"] = any(r["diverged"] for r in rows)
        out["per_seed"] = rows
        out["_extra"] = extra
        return out


@functools.lru_cache(maxsize=4)
def _metrics_fn(window: int, fs: float):
    """Jitted per-path metrics of one run, as the sweep reports them (:mod:`qcar_jax.metrics`)."""
    import jax

    from qcar_jax import metrics as qm

    def fn(e, d):
        return (qm.rms_error_pct(e, d, window), qm.db_reduction(e, d, fs, window), qm.diverged(e, d, window))

    return jax.jit(fn)


def _row(e, d, window: int, fs: float) -> dict:
    """Per-path metrics of one run: ``e``/``d`` ``(n, 2)`` error and desired (delayed desired for
    control) [G] → rms_error_pct, db_reduction, convergence_time_s per path, diverged."""
    from qcar_jax import metrics as qm

    rms, dbr, div = (np.asarray(v) for v in _metrics_fn(int(window), float(fs))(e, d))
    try:
        conv = np.asarray(qm.convergence_time_s(np.asarray(e, float), fs, final_window=window), float)
    except ValueError:  # run shorter than the convergence window
        conv = np.full(2, np.nan)
    r = {}
    for k, p in enumerate(PATHS):
        r[f"rms_error_pct_{p}"] = float(rms[k])
        r[f"db_reduction_{p}"] = float(dbr[k])
        r[f"convergence_time_s_{p}"] = float(conv[k])
    r["rms_error_pct_max"] = float(np.max(rms))
    r["diverged"] = bool(np.any(div))
    return r


def _reference_weights(ref) -> list[float]:
    if ref == "unsprung":
        return [0.0, 1.0]
    if ref == "sprung":
        return [1.0, 0.0]
    return [float(ref[0]), float(ref[1])]


def gradient_memory_bytes(*, starts: int, seeds: int, n: int, n_taps: int, model_taps: int, chunk: int,
                          itemsize: int) -> int:
    """Estimated bytes of one multi-start value-and-gradient call (the peak of ``qcar tune``).

    Per start and seed, reverse mode keeps the scan's per-step residuals — about
    ``4·(n_taps + model_taps) + 32`` numbers a step (measured ≈ 3.8·n_taps for the thesis
    FxLMS, docs/tuning.md) — for every step (``chunk = 0``), or, checkpointed, one state per
    block of ``chunk`` samples plus one block of residuals; plus ≈ 8 numbers a sample of
    outputs and their cotangents. The signals of every seed come on top. An upper estimate
    (≈ 1.5× the measured XLA temp size without checkpointing), used to refuse a run that
    cannot fit before anything is allocated.
    """
    step = 4 * (int(n_taps) + int(model_taps)) + 32
    n = int(n)
    kept = n * step if chunk <= 0 or chunk >= n else (n // chunk + 1) * step + chunk * step
    per_run = kept + 8 * n
    return int(itemsize) * (int(starts) * int(seeds) * per_run + int(seeds) * n * 4)


def check_memory(sweep, cfg: dict, settings: TuneSettings, budget: int, where: str) -> None:
    """Refuse (ValueError naming the settings) a tune whose gradient would not fit ``budget`` [bytes]."""
    fs = float(cfg["fs"])
    idc, c = cfg["id"], cfg["control"]
    if sweep.stage == "id":
        n = run_length(idc["duration_s"], idc["excitation"], fs, 60.0)
        taps, model_taps = 2 * int(idc["n_taps"]), 0
    else:
        n = run_length(cfg["duration_s"], c["desired"], fs, 600.0)
        taps = int(c["n_taps"])
        model_taps = int(c["models"]["n_taps"]) if c["models"] is not None else int(idc["n_taps"])
    if settings.duration_s is not None:
        n = int(round(settings.duration_s * fs))
    seeds = len(settings.seeds) if settings.seeds is not None else next(
        (len(a.values) for a in sweep.axes if a.path == "seed"), 1)
    itemsize = 8 if sweep.config["precision"] == "float64" else 4
    need = gradient_memory_bytes(starts=settings.starts, seeds=seeds, n=n, n_taps=taps, model_taps=model_taps,
                                 chunk=settings.checkpoint_chunk, itemsize=itemsize)
    if need > budget:
        raise ValueError(
            f"{where}: tune: the gradient needs about {need / 1e9:.3g} GB ({settings.starts} starts x {seeds} seeds x {n} samples, "
            f"checkpoint_chunk {settings.checkpoint_chunk}), more than --max-memory {budget / 1e9:.3g} GB; lower "
            "tune.starts, tune.seeds or tune.duration_s, set tune.checkpoint_chunk (e.g. 1000), or raise --max-memory")


def initial_points(theta0: np.ndarray, names: list[str], n_starts: int, spread: float) -> np.ndarray:
    """``(n_starts, P)``: the start, then deterministic perturbations (numpy seed 0) of up to
    ±log(spread) in each log-parameter and ±0.5 rad in an angle."""
    rng = np.random.default_rng(0)
    scale = np.array([0.5 if "angle" in n else math.log(spread) for n in names])
    extra = rng.uniform(-1.0, 1.0, (n_starts - 1, theta0.size)) * scale
    return np.concatenate([theta0[None], theta0[None] + extra])


# --------------------------------------------------------------------------- outputs
def rig_settings(sweep, cfg: dict, evaluation: dict, loss_db: float, start_db: float, control_step=None):
    """``best.yaml`` of a tuned configuration (a :class:`~qcar_jax.spec.rig_settings.RigSettings`):
    ``control_step`` its control μ_n per path (:meth:`Problem.step`; None: stage id, the file's
    control section). ``control.init`` / ``init_file`` are ``cfg``'s (the warm start tune adapted from)."""
    from qcar_jax.spec.rig_settings import TunedAt

    ex = evaluation["_extra"]
    fr = ex.get("filtered_reference_power")
    tuned = TunedAt(None if ex.get("excitation_power") is None else float(ex["excitation_power"]),
                    None if fr is None else tuple(float(v) for v in fr),
                    None if fr is None else tuple(float(v) for v in ex["desired_power"]))
    m = {k: v for k, v in evaluation.items() if isinstance(v, float) and math.isfinite(v)}
    m["diverged"] = bool(evaluation["diverged"])
    m["tune_metric_db"] = float(loss_db)
    m["tune_start_metric_db"] = float(start_db)
    return rig_export.rig_settings(cfg, provenance=rig_export.provenance(f"{sweep.name} (qcar tune)", sweep.sha256),
                                   notes=[], control_step=control_step, tuned_at=tuned, metrics=m)


def metric_figure(res, names: list[str]):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 4.5))
    it = np.arange(res.history.shape[0])
    for k in range(res.history.shape[1]):
        line, = ax.plot(it, res.history[:, k], marker=".", lw=1.2, label=f"start {k}")
        rej = np.flatnonzero(~res.accepted[:, k]) + 1 if res.accepted.size else np.array([], int)
        if rej.size:
            ax.plot(rej, res.history[rej, k], "x", color=line.get_color(), ms=7)
    ax.plot([], [], "kx", label="rejected step (lr halved)")
    ax.set_xlabel("iteration")
    ax.set_ylabel("metric [dB] (seed mean)")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title("qcar tune: Adam on " + ", ".join(names), fontsize=9)
    fig.tight_layout()
    return fig


def comparison_markdown(rows: list[tuple[str, dict]], loss_label: str, info: dict, seeds, n_samples: int, fs: float) -> str:
    keys = ["tune_metric_db", "rms_error_pct_sprung", "rms_error_pct_unsprung", "rms_error_pct_max",
            "rms_error_pct_max_over_seeds", "db_reduction_sprung", "db_reduction_unsprung",
            "convergence_time_s_sprung", "convergence_time_s_unsprung"]
    quality = [k for k in ("validation_rms_error_pct_sprung", "validation_rms_error_pct_unsprung",
                           "id_validation_rms_error_pct_sprung", "id_validation_rms_error_pct_unsprung")
               if all(k in r for _, r in rows)]
    keys = keys[:1] + quality + keys[1:]
    lines = [
        "# qcar tune: tuned vs start",
        "",
        (f"Same data for every row: seeds {list(seeds)}, {n_samples} samples at {fs:g} Hz; metrics are means "
         f"over the seeds (the `max_over_seeds` column is the worst seed). `tune_metric_db` = {loss_label}. "
         "Identification: `rms_error_pct_*` is the running a-priori error while adapting; "
         "`validation_rms_error_pct_*` the final models held fixed on fresh excitation (`id.validation_s`)."),
        "",
        "| settings | " + " | ".join(keys) + " | diverged |",
        "|---" * (len(keys) + 2) + "|",
    ]
    for label, ev in rows:
        vals = []
        for k in keys:
            v = ev.get(k)
            vals.append("" if v is None else f"{v:.4g}")
        lines.append(f"| {label} | " + " | ".join(vals) + f" | {'yes' if ev.get('diverged') else 'no'} |")
    rep = info.get("reported_metrics")
    if rep:
        lines += ["", f"As reported by the sweep for its best row ({info['path']}; one seed):", ""]
        show = {k: v for k, v in rep.items() if k.startswith(("rms_error_pct", "db_reduction"))}
        lines.append("| " + " | ".join(show) + " |")
        lines.append("|---" * len(show) + "|")
        lines.append("| " + " | ".join(f"{v:.4g}" if isinstance(v, (int, float)) else str(v) for v in show.values()) + " |")
    if info.get("selection"):
        s = info["selection"]
        lines += ["", f"Sweep selection: {s.get('metric')} ({s.get('aggregate')}) = {s.get('value')}"]
    return "\n".join(lines) + "\n"


# --------------------------------------------------------------------------- the pipeline
@dataclasses.dataclass
class TuneResult:
    """What one tune found (:func:`tune_sweep`), everything :func:`write_outputs` writes.

    Attributes:
      sweep: the sweep tuned; settings: its tune settings; info: where the start came from
        (:func:`start_config`); problem: the :class:`Problem` (seeds, sample rate, stage).
      names: the parameters' names; starts: ``(n_starts, P)`` start points; adam: the
        :func:`qcar_jax.tune.gradients.multistart_adam` result; best_start: the start whose
        final metric is lowest.
      start_evaluation, tuned_evaluation: :meth:`Problem.evaluate` of the start and of the
        tuned settings; rig_settings: ``best.yaml`` of the tuned settings.
      loss_label: what the metric is (in words); n_samples: the tuned stage's run length.
    """

    sweep: Any
    settings: TuneSettings
    info: dict
    problem: Problem
    names: list
    starts: np.ndarray
    adam: Any
    best_start: int
    start_evaluation: dict
    tuned_evaluation: dict
    rig_settings: Any
    loss_label: str
    n_samples: int

    def comparison_markdown(self) -> str:
        """``comparison.md``: the tuned settings against the start, on the same data."""
        p = self.problem
        return comparison_markdown([(_start_label(self.info), self.start_evaluation), ("tuned", self.tuned_evaluation)],
                                   self.loss_label, self.info, p.seeds, self.n_samples, p.fs)


def default_out_dir(sweep) -> str:
    """Where a tune of ``sweep`` writes when no folder is named: ``<output.dir>-tune``."""
    return sweep.output.dir.rstrip("/") + "-tune"


def tune_sweep(sweep, settings: TuneSettings, *, max_memory: int, where: str, say=None) -> TuneResult:
    """Tune ``sweep`` as ``settings`` say (the module docstring): the start point, the memory
    check against ``max_memory`` [bytes] (before any signal is made), the :class:`Problem`,
    multi-start Adam, and the start's and the tuned settings' evaluations. ``where`` (the tune
    file) is named in errors; ``say(line)``, when given, gets the progress lines.

    A float64 sweep needs JAX's x64 mode on (``qcar tune`` sets it): a ``ValueError`` says so.
    """
    cfg0, info = start_config(sweep, settings.start)
    check_memory(sweep, cfg0, settings, max_memory, where)  # before any signal or start point is made

    import jax

    if sweep.config["precision"] == "float64" and not jax.config.jax_enable_x64:  # a global flag: the command's to set
        raise ValueError("precision float64 needs jax_enable_x64: call jax.config.update('jax_enable_x64', True) "
                         "before any array, or run `qcar tune`")
    import jax.numpy as jnp

    from qcar_jax.tune import gradients as tune

    dtype = jnp.float64 if sweep.config["precision"] == "float64" else jnp.float32
    try:
        prob = Problem(sweep, cfg0, settings, dtype)
        theta0 = prob.theta_from_cfg(cfg0)
    except SpecError as exc:  # the run its settings give
        raise exc.in_file(where) from None
    names = prob.theta_names()
    starts = initial_points(theta0, names, settings.starts, settings.spread)
    n_samples = prob.id_n if prob.stage == "id" else prob.n
    loss_label = (f"10·log10 of the {'final-window' if settings.metric == 'final_window' else 'time-weighted'} "
                  f"error power / desired power, weights {list(settings.path_weights)} [sprung, unsprung]")
    if say is not None:
        say(f"qcar tune {sweep.name!r} (stage {prob.stage}): {len(names)} parameters ({', '.join(names)}), "
            f"{settings.starts} starts, seeds {prob.seeds}, {n_samples} samples, {settings.iterations} iterations")

    def progress(it, loss, ok):
        if say is not None:
            say(f"  iteration {it:3d}: metric " + " ".join(f"{v:8.3f}" for v in loss)
                + "  accepted " + "".join("+" if a else "x" for a in ok) + " dB")

    loss, loss_args = prob.loss_fn()
    res = tune.multistart_adam(loss, jnp.asarray(starts, dtype), args=loss_args, iterations=settings.iterations,
                               learning_rate=settings.learning_rate, explode=settings.explode_db,
                               lr_decay=settings.lr_decay, min_learning_rate=settings.min_learning_rate,
                               callback=progress)
    finite = np.isfinite(res.loss)
    if not finite.any():
        raise ValueError("every start diverged (non-finite metric); lower the starting step sizes")
    k_best = int(np.nanargmin(np.where(finite, res.loss, np.inf)))
    cfg_best = prob.cfg_from_theta(res.theta[k_best])
    ev_start = prob.evaluate(cfg0)
    ev_best = prob.evaluate(cfg_best)
    ev_start["tune_metric_db"] = float(res.start_loss[0])
    ev_best["tune_metric_db"] = float(res.loss[k_best])
    best = rig_settings(sweep, cfg_best, ev_best, res.loss[k_best], res.start_loss[0],
                        prob.step("control", cfg_best["control"]) if prob.stage == "control" else None)
    return TuneResult(sweep, settings, info, prob, names, starts, res, k_best, ev_start, ev_best, best, loss_label, n_samples)


def _start_label(info: dict) -> str:
    return "grid best (tune.start, re-evaluated here)" if info["kind"] == "best.yaml" else "start (the file's values)"


def write_outputs(out_dir: str, result: TuneResult) -> None:
    """Write :data:`OUTPUT_FILES` of ``result`` into ``out_dir``: staged and swapped in together
    (``tune.json`` last), so an earlier run's files never stay beside a new run's."""
    from qcar_jax.common.io import atomic_path, write_json_atomic, write_text_atomic
    from qcar_jax.common.model_files import dump_models

    r, prob = result, result.problem
    with staged_outputs(out_dir, owned=lambda nm: nm in OUTPUT_FILES, last="tune.json") as stage_dir:
        r.rig_settings.dump(os.path.join(stage_dir, "best.yaml"))
        dump_models(os.path.join(stage_dir, "best_models.npz"), r.tuned_evaluation["_extra"]["models"])
        fig = metric_figure(r.adam, r.names)
        with atomic_path(os.path.join(stage_dir, "tune_metric.png")) as tmp:
            fig.savefig(tmp, dpi=110, format="png")
        write_text_atomic(os.path.join(stage_dir, "comparison.md"), r.comparison_markdown())
        strip = lambda ev: {k: v for k, v in ev.items() if k != "_extra"}
        res = r.adam
        write_json_atomic(os.path.join(stage_dir, "tune.json"), {
            "sweep": r.sweep.name, "sweep_file": r.sweep.source, "stage": prob.stage, "start": r.info,
            "options": r.settings.to_dict(), "parameters": r.names, "seeds": prob.seeds, "n_samples": r.n_samples,
            "starts": r.starts, "theta": res.theta, "loss_db": res.loss, "start_loss_db": res.start_loss,
            "history_db": res.history, "accepted": res.accepted.astype(int), "learning_rate": res.learning_rate,
            "best_start": r.best_start, "start_evaluation": strip(r.start_evaluation),
            "tuned_evaluation": strip(r.tuned_evaluation),
        })
