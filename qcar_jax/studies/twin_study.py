"""The acceptance study of issue 20: tune on the twin, run on the rig — over several random rigs.

For each of K simulated rigs whose effect parameters are drawn at random within the documented
ranges (:func:`qcar_jax.studies.fit_rig.draw_effects`; the thesis quarter car), unknown to the
tools:

1. ``rig_k/rig_plant.yaml``: the true plant (the sweep's ``plant:`` schema, with effects);
2. a 60 s identification log (+ validation) from the numpy rig runner on the sim backend with
   that plant — what ``qcar rig --backend sim --plant rig_plant.yaml --fast`` does;
3. ``qcar fit-rig`` of the log (:func:`~qcar_jax.studies.fit_rig.fit_rig`, its defaults) →
   ``rig_k/twin.yaml``; every parameter's fit error against the truth;
4. the same small settings grid (``sweeps/twin_study.yaml``: μ_n × controller length) tuned on
   (a) the twin, (b) the true rig plant, (c) the ideal linear plant → three ``best.yaml``;
5. each ``best.yaml`` run on the TRUE rig (the rig runner, sim backend, the true plant file; its
   own identification, then control of the same desired response): RMS error per path, and
   whether it diverged (a fault stop, or a non-finite / runaway error).

Writes ``results.json`` and ``study.md`` into ``--out`` when the study is complete (progress in
``results.partial.json``, ``complete: false``, after every rig; an earlier results.json stays
until the new one replaces it). ``--refit`` fits an earlier run's identification logs again;
``--copy-to docs/twin_study`` writes a copy with relative paths. ``qcar study twin-study --rigs 3 --out runs/twin_study``.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time

import numpy as np

__all__ = ["DEFAULT_SWEEP", "TARGET_RATIO", "fit_errors", "run_on_rig", "run_study", "simulate_identification_log", "study_markdown", "tune"]

DEFAULT_SWEEP = os.path.join(os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))), "sweeps", "twin_study.yaml")
TARGET_RATIO = 1.2  # twin-tuned / true-tuned RMS error on the true rig (issue 20)
WITHIN = 0.10  # identifiable parameters within 10 % (issue 20)
#: an error this large on the rig is a runaway even when no fault stopped the run [% of the desired rms]
RUNAWAY_PCT = 100.0
PLANTS = ("twin", "true", "ideal")
RESULTS_NAME, PARTIAL_NAME = "results.json", "results.partial.json"


def true_plant(truth: dict) -> dict:
    """The true rig's ``plant:`` mapping: the thesis quarter car with the drawn effects."""
    return {"preset": "thesis", "effects": {"preset": "ideal", **truth}}


def simulate_identification_log(plant_file: str, log_dir: str, *, id_s: float, validation_s: float, seed: int) -> str:
    """An identification log of the true rig: the rig runner on the sim backend with the plant
    file (``qcar rig --backend sim --plant FILE --fast`` with the example settings, a 0.5 s
    control at a tiny step size: only the identification is used). Returns the log's folder."""
    from qcar_jax.common.plant_numpy import simulated_desired
    from qcar_jax.rig import backends
    from qcar_jax.rig.log import LOG_NAME
    from qcar_jax.rig.runner import RigOptions, Runner
    from qcar_jax.spec import rig_settings as settings

    s = settings.example()
    s["identification"].update(duration_s=float(id_s), validation_s=float(validation_s))
    s["control"].update(n_taps=32, delay=10, mu_normalized={"sprung": 0.001, "unsprung": 0.001})
    os.makedirs(log_dir, exist_ok=True)
    best = os.path.join(log_dir, "id_settings.yaml")
    settings.dump(settings.validate(s), best)
    fs = float(s["fs"])
    desired = simulated_desired(int(0.5 * fs), fs, np.random.default_rng(seed + 1), rms=0.05)
    backend = backends.SimBackend(backends.plant_from_file(plant_file, fs, 0.0, seed + 2), fs=fs, pacing="fast")
    runner = Runner(best, backend, desired, RigOptions(control_duration_s=0.5, max_silence_s=0.5, seed=seed),
                    log_path=os.path.join(log_dir, LOG_NAME), log_header={"command": "twin_study", "settings_file": best})
    summary = runner.run()
    if summary["stop_reason"] != "completed":
        raise RuntimeError(f"the identification run on {plant_file} stopped: {summary['stop_reason']}")
    return log_dir


def fit_errors(truth: dict, doc: dict) -> dict:
    """Per parameter of the twin (``doc``: a twin file's mapping): true value, twin value,
    relative error, status (fitted / fixed) and, fixed, the reason; ``within`` for fitted ones."""
    from qcar_jax.common.effects_numpy import resolve_effects
    from qcar_jax.common.plant_numpy import thesis_params

    p = thesis_params()
    ratios = {"k_s/m_s": p["k_s"] / p["m_s"], "c_s/m_s": p["c_s"] / p["m_s"], "m_u/m_s": p["m_u"] / p["m_s"], "k_u/m_s": p["k_u"] / p["m_s"]}
    eff = resolve_effects({"preset": "ideal", **truth})
    out = {}
    for name, v in doc["uncertainty"].items():
        want = ratios.get(name, p.get(name, eff.get(name)))
        got = v["value"]
        if isinstance(got, list):  # noise_rms_g, one per channel
            err = max(abs(g / want - 1.0) for g in got)
        elif name == "delay_samples":
            err = abs(got - want) / max(want, 1)
        else:
            err = abs(got / want - 1.0)
        out[name] = {"true": want, "twin": got, "rel_error": float(err), "rel_std": v.get("rel_std"),
                     "rel_std_noise": _relative(v, "std_noise"), "rel_std_fixed": _relative(v, "std_fixed"),
                     "dominant_fixed": v.get("dominant_fixed"), "status": "fitted",
                     "within_10pct": bool(err <= WITHIN)}
    for name, why in doc["fixed"].items():
        want = eff.get(name)
        out[name] = {"true": want, "twin": doc["plant"]["effects"].get(name), "status": "fixed", "reason": why}
    return out


def _relative(u: dict, key: str):
    """``u[key] / u["value"]`` of a twin's uncertainty entry, None where either is missing or a list."""
    if u.get(key) is None or not isinstance(u.get("value"), (int, float)) or not u["value"]:
        return None
    return u[key] / u["value"]


def tune(sweep_file: str, plant: dict, out_dir: str, base_dir: str) -> dict:
    """The sweep of ``sweep_file`` with its ``plant:`` replaced by ``plant`` (file paths relative
    to ``base_dir``), outputs in ``out_dir`` (``best.yaml`` there). Returns the pick, its metric
    on the plant it was tuned on, every configuration's value, and the wall time."""
    import yaml

    from qcar_jax.sweep.config import parse_sweep
    from qcar_jax.sweep.engine import run_sweep
    from qcar_jax.sweep.outputs import write_outputs

    with open(sweep_file, encoding="utf-8") as f:
        raw = yaml.safe_load(f)
    raw["plant"] = plant
    raw["output"] = dict(raw.get("output") or {}, dir=out_dir)
    sweep = parse_sweep(raw, base_dir=base_dir, source=sweep_file)
    t0 = time.perf_counter()
    result = run_sweep(sweep, quiet=True)
    summary = write_outputs(result, out_dir, plots=False)
    seconds = time.perf_counter() - t0
    metric = sweep.metric.name
    sel = summary.get("selected") or {}
    grid = [{"settings": dict(sweep.rows[i]), metric: _num(result.rows[metric][i]), "diverged": bool(result.rows["diverged"][i])}
            for i in range(len(sweep))]
    return {"best_yaml": os.path.join(out_dir, "best.yaml") if sel else None, "settings": sel.get("settings"),
            "metric": metric, "value_on_tuning_plant": _num(sel.get(sweep.metric.aggregate)) if sel else None,
            "grid": grid, "seconds": round(seconds, 1)}


def run_on_rig(best_yaml: str, plant_file: str, desired: np.ndarray, seed: int, log_dir: str) -> dict:
    """``best_yaml`` run on the rig of ``plant_file`` (rig runner, sim backend, fast): its own
    identification, then control of ``desired`` ``(n, 2)`` [G]. RMS error per path [% of the
    desired rms, the final window], and ``diverged``: a fault stop, an error, a non-finite
    error, or one above :data:`RUNAWAY_PCT`."""
    from qcar_jax.rig import backends
    from qcar_jax.rig.log import LOG_NAME
    from qcar_jax.rig.runner import RigError, RigOptions, Runner

    fs = 1000.0
    os.makedirs(log_dir, exist_ok=True)
    backend = backends.SimBackend(backends.plant_from_file(plant_file, fs, 0.0, seed + 2), fs=fs, pacing="fast")
    runner = Runner(best_yaml, backend, desired, RigOptions(max_silence_s=0.5, seed=seed), log_path=os.path.join(log_dir, LOG_NAME),
                    log_header={"command": "twin_study", "settings_file": best_yaml})
    t0 = time.perf_counter()
    try:
        summary = runner.run()
        error = None
    except RigError as exc:
        summary, error = exc.summary or {}, str(exc)
    flat = summary.get("metrics_flat") or {}
    rms = {p: _num(flat.get(f"rms_error_pct_{p}")) for p in ("sprung", "unsprung")}
    finite = all(v is not None for v in rms.values())
    worst = max(rms.values()) if finite else None
    faults = [f.get("reason", f) if isinstance(f, dict) else f for f in summary.get("faults") or []]
    diverged = bool(error is not None or summary.get("stop_reason") != "completed" or not finite or worst > RUNAWAY_PCT)
    return {"rms_error_pct": rms, "rms_error_pct_max": worst, "diverged": diverged, "stop_reason": summary.get("stop_reason"),
            "faults": faults, "error": error, "seconds": round(time.perf_counter() - t0, 1)}


def grid_agreement(tuned: dict) -> dict:
    """How well the twin predicts the true plant over the whole grid: per configuration, the
    twin sweep's metric against the true-plant sweep's — the largest relative difference where
    neither diverged, and the configurations whose divergence the two disagree on."""
    twin, true = tuned["twin"]["grid"], tuned["true"]["grid"]
    metric = tuned["twin"]["metric"]
    diffs, disagree = [], []
    for a, b in zip(twin, true):
        if a["diverged"] != b["diverged"]:
            disagree.append(a["settings"])
        elif not a["diverged"] and a[metric] is not None and b[metric] is not None:
            diffs.append(abs(a[metric] / b[metric] - 1.0))
    return {"configurations": len(twin), "compared": len(diffs), "max_rel_diff": max(diffs, default=None),
            "diverged_on_both": sum(a["diverged"] and b["diverged"] for a, b in zip(twin, true)),
            "divergence_disagrees": disagree}


def _num(x):
    try:
        x = float(x)
    except (TypeError, ValueError):
        return None
    return x if math.isfinite(x) else None


def _twin_plant(twin_file: str):
    """The ``plant:`` mapping of a twin file, or None when there is none (yet)."""
    import yaml

    if not os.path.isfile(twin_file):
        return None
    with open(twin_file, encoding="utf-8") as f:
        doc = yaml.safe_load(f)
    return doc.get("plant") if isinstance(doc, dict) else None


def study_rig(k: int, seed: int, out: str, sweep_file: str, *, id_s: float, validation_s: float, say, earlier: dict | None = None) -> dict:
    """One random rig of the study (see the module docstring).

    ``earlier`` (``--refit``): this rig's record of an earlier results.json (same seed, grid and
    log lengths). Its identification log in ``rig_k/id_log`` is fitted again (not re-simulated);
    the sweeps on the true and the ideal plant and their runs on the true rig are kept; the
    sweep on the twin and its run are kept too when the new twin's plant equals the earlier
    twin's, and done again when it differs."""
    import yaml

    from qcar_jax.common.io import write_text_atomic
    from qcar_jax.common.plant_numpy import simulated_desired, thesis_params
    from qcar_jax.studies import fit_rig

    rig_dir = os.path.join(out, f"rig_{k}")
    os.makedirs(rig_dir, exist_ok=True)
    truth = fit_rig.draw_effects(np.random.default_rng(seed))
    plant_file = os.path.join(rig_dir, "rig_plant.yaml")
    twin_file = os.path.join(rig_dir, "twin.yaml")
    say(f"rig {k} (seed {seed}): {', '.join(f'{n} {truth[n]:.4g}' for n in fit_rig.EFFECT_RANGES)}")
    if earlier is None:
        write_text_atomic(plant_file, yaml.safe_dump({"plant": true_plant(truth)}, sort_keys=False))
        t0 = time.perf_counter()
        log = simulate_identification_log(plant_file, os.path.join(rig_dir, "id_log"), id_s=id_s, validation_s=validation_s, seed=seed)
        log_info = {"identification_s": id_s, "validation_s": validation_s, "seconds": round(time.perf_counter() - t0, 1)}
        old_twin = None
    else:
        log = os.path.join(rig_dir, "id_log")
        if not os.path.isfile(os.path.join(log, "rig.log")) or not os.path.isfile(plant_file):
            raise FileNotFoundError(f"--refit: {rig_dir} holds no id_log/rig.log and rig_plant.yaml of the earlier run")
        with open(plant_file, encoding="utf-8") as f:
            if yaml.safe_load(f) != {"plant": true_plant(truth)}:
                raise ValueError(f"--refit: {plant_file} is not the plant seed {seed} draws")
        log_info = dict(earlier["log"], reused=True)
        # the earlier twin, kept aside the first time (a refit that failed later has overwritten twin.yaml)
        before = os.path.join(rig_dir, "twin.before_refit.yaml")
        if not os.path.isfile(before) and os.path.isfile(twin_file):
            import shutil

            shutil.copy2(twin_file, before)
        old_twin = _twin_plant(before)
    cpu0, load0 = time.process_time(), os.getloadavg()[0]
    res = fit_rig.fit_rig(fit_rig.load_logs([log]), seed=0)
    fit_cpu, load1 = time.process_time() - cpu0, os.getloadavg()[0]
    fit_rig.write_twin(res, twin_file)
    with open(twin_file, encoding="utf-8") as f:
        doc = yaml.safe_load(f)
    twin_changed = old_twin != doc["plant"]
    errors = fit_errors(truth, doc)
    bad = [n for n, e in errors.items() if e["status"] == "fitted" and not e["within_10pct"]]
    say(f"  fit {res.seconds:.0f} s; fitted {sum(e['status'] == 'fitted' for e in errors.values())}, outside 10 %: {bad or 'none'}")
    plants = {"twin": {"twin": twin_file}, "true": true_plant(truth), "ideal": {"preset": "thesis", "method": "tustin"}}
    with open(sweep_file, encoding="utf-8") as f:
        ctrl = yaml.safe_load(f)
    fs, dur = float(ctrl.get("fs", 1000.0)), float(ctrl["duration_s"])
    des = ctrl["control"]["desired"]
    desired = simulated_desired(int(round(dur * fs)), fs, np.random.default_rng(seed + 7), filters=des["filters"], rms=des["rms"],
                                params=thesis_params(), method=des.get("plant_method", "zoh"))
    tuned, on_rig = {}, {}
    # --refit: what does not depend on the twin is kept; the twin's sweep too while the twin is the same
    kept = [] if earlier is None else [w for w in PLANTS if w != "twin" or not twin_changed]
    for which in kept:
        tuned[which], on_rig[which] = earlier["tuned"][which], earlier["on_true_rig"][which]
        say(f"  tuned on {which}: kept from the earlier run ({tuned[which]['settings']})")
    for which in PLANTS:
        if which in kept:
            continue
        tuned[which] = tune(sweep_file, plants[which], os.path.join(rig_dir, f"tune_{which}"), rig_dir)
        say(f"  tuned on {which} ({tuned[which]['seconds']:.0f} s): {tuned[which]['settings']} -> {tuned[which]['value_on_tuning_plant']}")
    for which in PLANTS:
        if which in kept:
            continue
        if tuned[which]["best_yaml"] is None:
            on_rig[which] = {"rms_error_pct": None, "rms_error_pct_max": None, "diverged": True, "stop_reason": None,
                             "error": "every configuration diverged on the tuning plant: no best.yaml"}
            continue
        run_dir = os.path.join(rig_dir, f"rig_run_{which}")
        if earlier is not None and os.path.isdir(run_dir):  # (--refit: a rig log is never overwritten; the earlier one is kept aside)
            aside = run_dir + ".before_refit"
            if os.path.isdir(aside):
                import shutil

                shutil.rmtree(aside)
            os.rename(run_dir, aside)
        on_rig[which] = run_on_rig(tuned[which]["best_yaml"], plant_file, desired, seed + 11, run_dir)
        r = on_rig[which]
        say(f"  {which}-tuned on the true rig: {r['rms_error_pct_max']} % max{' DIVERGED' if r['diverged'] else ''}")
    t, tr = on_rig["twin"], on_rig["true"]
    ratio = (t["rms_error_pct_max"] / tr["rms_error_pct_max"]) if not t["diverged"] and not tr["diverged"] else None
    ideal = on_rig["ideal"]
    ideal_ratio = (ideal["rms_error_pct_max"] / tr["rms_error_pct_max"]) if not ideal["diverged"] and not tr["diverged"] else None
    return {
        "rig": k, "seed": seed, "truth": truth, "plant_file": plant_file, "twin_file": twin_file,
        "log": log_info,
        "fit": {"seconds": round(float(res.seconds), 1), "cpu_seconds": round(fit_cpu, 1), "load_average_1min": [load0, load1],
                "residual": res.residual, "delay_losses": res.delay_losses},
        "fit_errors": errors, "identifiable_within_10pct": not bad, "outside_10pct": bad,
        "tuned": tuned, "on_true_rig": on_rig,
        "ratio_twin_over_true": ratio, "ratio_ideal_over_true": ideal_ratio,
        "twin_meets_target": bool(ratio is not None and ratio <= TARGET_RATIO and not t["diverged"]),
        "same_pick_twin_true": tuned["twin"]["settings"] == tuned["true"]["settings"],
        "grid_twin_vs_true": grid_agreement(tuned),
        **({} if earlier is None else {"refit": {"twin_changed": bool(twin_changed), "kept": kept}}),
    }


def _earlier_rigs(out: str, seed: int, sweep_file: str, id_s: float, validation_s: float, names=None) -> list:
    """``--resume`` / ``--refit``: the rigs of ``out/results.json`` (or of the newer
    ``results.partial.json`` an unfinished run left) made with the same seeds, grid and log
    lengths. The grid is the same when the recorded sweep file reads the same, or, that file
    gone, when its recorded SHA-256 or (older results) every rig's grid of configurations is
    the sweep file's."""
    import hashlib
    import json

    paths = [os.path.join(out, n) for n in (names or (PARTIAL_NAME, RESULTS_NAME))]
    path = next((p for p in paths if os.path.exists(p)), None)
    if path is None:
        return []
    with open(path, encoding="utf-8") as f:
        old = json.load(f)
    with open(sweep_file, encoding="utf-8") as f:
        grid = f.read()
    digest = hashlib.sha256(grid.encode()).hexdigest()
    old_sweep = _resolve(old["sweep"], out)
    if os.path.exists(old_sweep):
        with open(old_sweep, encoding="utf-8") as f:
            same_grid = f.read() == grid
    elif old.get("sweep_sha256"):
        same_grid = old["sweep_sha256"] == digest
    else:
        rows = _grid_rows(sweep_file)
        same_grid = all([g["settings"] for g in r["tuned"][w]["grid"]] == rows for r in old.get("rigs", []) for w in PLANTS)
    keep = []
    for k, r in enumerate(old.get("rigs", [])):
        if not same_grid or r["seed"] != seed + k or r["log"]["identification_s"] != id_s or r["log"]["validation_s"] != validation_s:
            break
        keep.append(r)
    return keep


def _grid_rows(sweep_file: str) -> list:
    """The configurations of the sweep file's grid (its plant: replaced by the ideal one)."""
    import yaml

    from qcar_jax.sweep.config import parse_sweep

    with open(sweep_file, encoding="utf-8") as f:
        raw = yaml.safe_load(f)
    raw["plant"] = {"preset": "thesis", "method": "tustin"}
    sweep = parse_sweep(raw, base_dir=os.path.dirname(os.path.abspath(sweep_file)), source=sweep_file)
    return [dict(sweep.rows[i]) for i in range(len(sweep))]


def _resolve(path: str, out: str) -> str:
    """A path of a results file: absolute, or relative to the working directory it was written from."""
    return path if os.path.isabs(path) else os.path.abspath(path)


def relative_paths(obj, root: str):
    """``obj`` (a results mapping) with every machine path under ``root`` written relative to it
    (also inside strings such as the command line) — what the copy in docs/ holds."""
    root = os.path.abspath(root).rstrip(os.sep) + os.sep
    if isinstance(obj, dict):
        return {k: relative_paths(v, root) for k, v in obj.items()}
    if isinstance(obj, list):
        return [relative_paths(v, root) for v in obj]
    if isinstance(obj, str):
        return obj.replace(root, "")
    return obj


def run_study(rigs: int, out: str, *, seed: int = 2000, sweep_file: str = DEFAULT_SWEEP, id_s: float = 60.0,
              validation_s: float = 10.0, resume: bool = False, refit: bool = False, copy_to: str | None = None,
              progress=None) -> dict:
    """The whole study: ``rigs`` random rigs (seeds ``seed``, ``seed + 1``, ...); ``results.json``
    and ``study.md`` in ``out``.

    While it runs, ``results.partial.json`` (``complete: false``) and ``study.partial.md`` are
    rewritten after each rig; only the complete study replaces ``results.json`` / ``study.md``
    (each atomically: a temporary file renamed), so a run that fails or is interrupted leaves
    the earlier results as they were. ``resume``: the rigs an earlier results file there holds
    for the same seeds, grid and log lengths are kept, not rerun. ``refit``: those rigs'
    identification logs are fitted again (:func:`study_rig` with ``earlier``). ``copy_to``: a
    folder that also gets both files with the paths relative to the working directory (the
    repository root), e.g. ``docs/twin_study``. Needs JAX's x64 mode (the fit)."""
    import hashlib

    import jax

    from qcar_jax.common.io import write_json_atomic, write_text_atomic

    if not jax.config.jax_enable_x64:
        raise ValueError("run_study needs float64 for the fit: call jax.config.update('jax_enable_x64', True) first")
    say = progress or (lambda msg: None)
    out = os.path.abspath(out)  # (the twin's path in the sweeps is resolved from the rig's folder)
    earlier = (_earlier_rigs(out, seed, sweep_file, id_s, validation_s, (RESULTS_NAME,) if refit else None)[:rigs]
               if (resume or refit) else [])
    # --refit after an unfinished --refit: the rigs it fitted again already (results.partial.json) are kept
    refitted = ([r for r in _earlier_rigs(out, seed, sweep_file, id_s, validation_s, (PARTIAL_NAME,)) if "refit" in r]
                if refit else [])
    if refit and len(earlier) < rigs:
        raise ValueError(f"--refit: {out} holds {len(earlier)} rigs of an earlier run with these seeds, grid and log lengths, "
                         f"--rigs asks for {rigs}")
    os.makedirs(out, exist_ok=True)
    with open(sweep_file, encoding="utf-8") as f:
        digest = hashlib.sha256(f.read().encode()).hexdigest()
    t0 = time.perf_counter()
    flag = (" --refit (the identification logs of the earlier run fitted again)" if refit
            else f" --resume (rigs 0..{len(earlier) - 1} kept from the earlier run)" if earlier else "")
    results = {"schema": "qcar-twin-study/1", "command": f"qcar study twin-study --rigs {rigs} --seed {seed} --out {out}" + flag,
               "sweep": os.path.abspath(sweep_file), "sweep_sha256": digest, "rigs_requested": rigs, "target_ratio": TARGET_RATIO,
               "within": WITHIN, "runaway_pct": RUNAWAY_PCT, "rigs": [], "complete": False}
    for k in range(rigs):
        if refit and k < len(refitted):
            say(f"rig {k} (seed {seed + k}): already fitted again by the unfinished --refit ({PARTIAL_NAME})")
            results["rigs"].append(refitted[k])
        elif refit:
            results["rigs"].append(study_rig(k, seed + k, out, sweep_file, id_s=id_s, validation_s=validation_s, say=say,
                                             earlier=earlier[k]))
        elif k < len(earlier):
            say(f"rig {k} (seed {seed + k}): kept from the earlier results (--resume)")
            results["rigs"].append(earlier[k])
            if k < rigs - 1:
                continue
        else:
            results["rigs"].append(study_rig(k, seed + k, out, sweep_file, id_s=id_s, validation_s=validation_s, say=say))
        results["seconds"] = round(time.perf_counter() - t0, 1)
        results["complete"] = k == rigs - 1
        results["summary"] = summarize(results["rigs"])
        if not results["complete"]:
            write_json_atomic(os.path.join(out, PARTIAL_NAME), results)
            write_text_atomic(os.path.join(out, "study.partial.md"), study_markdown(results))
    write_results(results, out, copy_to)
    for name in (PARTIAL_NAME, "study.partial.md"):
        if os.path.exists(os.path.join(out, name)):
            os.unlink(os.path.join(out, name))
    return results


def write_results(results: dict, out: str, copy_to: str | None = None) -> None:
    """``out/results.json`` and ``out/study.md`` (each atomically); with ``copy_to`` the same
    two files there, every path under the working directory written relative to it."""
    from qcar_jax.common.io import write_json_atomic, write_text_atomic

    write_json_atomic(os.path.join(out, RESULTS_NAME), results)
    write_text_atomic(os.path.join(out, "study.md"), study_markdown(results))
    if copy_to:
        rel = relative_paths(results, os.getcwd())
        os.makedirs(copy_to, exist_ok=True)
        write_json_atomic(os.path.join(copy_to, RESULTS_NAME), rel)
        write_text_atomic(os.path.join(copy_to, "study.md"), study_markdown(rel))


def summarize(rigs: list) -> dict:
    ratios = [r["ratio_twin_over_true"] for r in rigs]
    for r in rigs:  # (a results.json of an earlier version: computed from its grids)
        r.setdefault("grid_twin_vs_true", grid_agreement(r["tuned"]))
    return {
        "rigs": len(rigs),
        "identifiable_within_10pct": sum(r["identifiable_within_10pct"] for r in rigs),
        "twin_meets_target": sum(r["twin_meets_target"] for r in rigs),
        "twin_tuned_diverged": sum(r["on_true_rig"]["twin"]["diverged"] for r in rigs),
        "ideal_tuned_diverged": sum(r["on_true_rig"]["ideal"]["diverged"] for r in rigs),
        "worst_ratio_twin_over_true": max((x for x in ratios if x is not None), default=None),
        "same_pick_twin_true": sum(r["same_pick_twin_true"] for r in rigs),
        "grid_max_rel_diff_twin_vs_true": max((r["grid_twin_vs_true"]["max_rel_diff"] for r in rigs
                                               if r["grid_twin_vs_true"]["max_rel_diff"] is not None), default=None),
        "grid_divergence_disagrees": sum(len(r["grid_twin_vs_true"]["divergence_disagrees"]) for r in rigs),
        "fitted_outside_2_total_std": sum(_outside_2_std(r) for r in rigs),
        "fitted_outside_2_noise_std": sum(_outside_2_std(r, "rel_std_noise") for r in rigs),
        "fit_seconds_max": max(r["fit"]["seconds"] for r in rigs),
        "fit_cpu_seconds_max": max((r["fit"].get("cpu_seconds") for r in rigs if r["fit"].get("cpu_seconds") is not None), default=None),
    }


def _outside_2_std(rig: dict, key: str = "rel_std") -> int:
    """Fitted parameters (with a std) whose error is more than twice their relative std ``key``."""
    return sum(1 for e in rig["fit_errors"].values()
               if e["status"] == "fitted" and e.get(key) is not None and e["rel_error"] > 2.0 * e[key])


def _f(x, fmt=".3g"):
    return "—" if x is None else format(x, fmt)


def _pick(settings) -> str:
    if not settings:
        return "—"
    return ", ".join(f"{k.split('.')[-1].replace('mu_normalized', 'μ_n').replace('n_taps', 'taps')} {v}" for k, v in settings.items())


def summary_table(rigs: list) -> list[str]:
    """One row per rig: what was drawn, the fit's largest error, the picks and their errors on the true rig."""
    lines = ["| rig (seed) | drawn: actuator Hz / ζ / delay / friction N / asymmetry / noise G | largest error of an identifiable parameter "
             "| fit wall | pick on twin / on true | twin- / true-tuned on the true rig [% max path] | ideal-tuned pick → on the true rig |",
             "|---|---|---|---|---|---|---|"]
    for r in rigs:
        tr, o, t = r["truth"], r["on_true_rig"], r["tuned"]
        fitted = {k: e for k, e in r["fit_errors"].items() if e["status"] == "fitted"}
        worst = max(fitted, key=lambda k: fitted[k]["rel_error"])
        same = "same" if r["same_pick_twin_true"] else "**differ**"
        ratio = r["ratio_twin_over_true"]
        ideal = o["ideal"]
        ideal_s = (f"diverged ({', '.join(ideal.get('faults') or []) or ideal.get('stop_reason')}, {_f(ideal['rms_error_pct_max'])} %)"
                   if ideal["diverged"] else f"{_f(ideal['rms_error_pct_max'])} % ({_f(r['ratio_ideal_over_true'])}×)")
        lines.append(
            f"| {r['rig']} ({r['seed']}) | {tr['actuator_hz']:.4g} / {tr['actuator_zeta']:.3g} / {tr['delay_samples']} / {tr['friction_n']:.3g} / "
            f"{tr['damper_asymmetry']:.3g} / {tr['noise_rms_g']:.2g} | {worst} {100 * fitted[worst]['rel_error']:.2f} % | {r['fit']['seconds']:.0f} s | "
            f"{_pick(t['twin']['settings'])} ({same}) | {_f(o['twin']['rms_error_pct_max'])} / {_f(o['true']['rms_error_pct_max'])} "
            f"({_f(ratio, '.2f')}×){' **twin-tuned diverged**' if o['twin']['diverged'] else ''} | {_pick(t['ideal']['settings'])} → {ideal_s} |")
    return lines


def study_markdown(results: dict) -> str:
    """``study.md``: per rig the fit errors, the three picks and their errors on the true rig."""
    s = results["summary"]
    lines = ["# Twin study (issue 20): tune on the twin, run on the rig", "",
             f"`{results['command']}`; grid `{os.path.basename(results['sweep'])}`; {s['rigs']} of {results['rigs_requested']} rigs"
             f"{'' if results['complete'] else ' (incomplete)'}; {results.get('seconds', 0):.0f} s.", "",
             f"- identifiable parameters within {100 * results['within']:.0f} %: {s['identifiable_within_10pct']} / {s['rigs']} rigs",
             f"- twin-tuned ≤ {results['target_ratio']}× true-tuned on the true rig, not diverged: {s['twin_meets_target']} / {s['rigs']} "
             f"(worst ratio {_f(s['worst_ratio_twin_over_true'])})",
             f"- twin-tuned diverged: {s['twin_tuned_diverged']}; ideal-tuned diverged: {s['ideal_tuned_diverged']}",
             f"- the twin picked the true plant's own settings on {s['same_pick_twin_true']} / {s['rigs']} rigs; over the whole grid the "
             f"twin's metric is within {_f(None if s['grid_max_rel_diff_twin_vs_true'] is None else 100 * s['grid_max_rel_diff_twin_vs_true'], '.2f')} % "
             f"of the true plant's (where neither diverged); divergence predicted differently: {s['grid_divergence_disagrees']} configurations",
             f"- fitted parameters whose error exceeds 2× their total std: {_f(s.get('fitted_outside_2_total_std'), 'd')}; 2× the "
             f"noise-only std: {_f(s.get('fitted_outside_2_noise_std'), 'd')} (std: the noise's and what the fixed parameters can shift, "
             "see docs/fit_rig.md)",
             f"- fit wall time: at most {s['fit_seconds_max']:.0f} s (CPU time of the process: at most {_f(s.get('fit_cpu_seconds_max'), '.0f')} s)", ""]
    lines += summary_table(results["rigs"]) + [""]
    for r in results["rigs"]:
        tr = r["truth"]
        lines += [f"## Rig {r['rig']} (seed {r['seed']})", "",
                  "Drawn: " + ", ".join(f"{n} {tr[n]:.4g}" for n in ("actuator_hz", "actuator_zeta", "delay_samples", "friction_n",
                                                                      "damper_asymmetry", "spring_cubic", "noise_rms_g")) + ".",
                  f"Fit {r['fit']['seconds']:.0f} s wall ({_f(r['fit'].get('cpu_seconds'), '.0f')} s CPU); residual {r['fit']['residual']['sprung']['pct']:.2f} % / "
                  f"{r['fit']['residual']['unsprung']['pct']:.2f} % (sprung / unsprung).", "",
                  "| parameter | true | twin | error | rel. std: total (noise / fixed; dominant fixed) | status |", "|---|---|---|---|---|---|"]
        for n, e in r["fit_errors"].items():
            tw = e["twin"]
            tw_s = ", ".join(f"{x:.4g}" for x in tw) if isinstance(tw, list) else _f(tw, ".5g")
            if e["status"] == "fitted":
                lines.append(f"| {n} | {_f(e['true'], '.5g')} | {tw_s} | {100 * e['rel_error']:.2f} %{'' if e['within_10pct'] else ' **> 10 %**'} "
                             f"| {_std_cell(e)} | fitted |")
            else:
                lines.append(f"| {n} | {_f(e['true'], '.5g')} | {tw_s} | | | fixed: {e['reason']} |")
        lines += ["", "| tuned on | pick | metric there | on the true rig: sprung / unsprung / max [%] | diverged |", "|---|---|---|---|---|"]
        for which in PLANTS:
            t, o = r["tuned"][which], r["on_true_rig"][which]
            rms = o.get("rms_error_pct") or {}
            lines.append(f"| {which} | {t['settings']} | {_f(t['value_on_tuning_plant'])} | {_f(rms.get('sprung'))} / "
                         f"{_f(rms.get('unsprung'))} / {_f(o['rms_error_pct_max'])} | {'**yes**' if o['diverged'] else 'no'} |")
        g = r["grid_twin_vs_true"]
        lines += ["", f"Grid ({g['configurations']} configurations): twin vs true plant within "
                  f"{_f(None if g['max_rel_diff'] is None else 100 * g['max_rel_diff'], '.2f')} % where neither diverged; diverged on both: "
                  f"{g['diverged_on_both']}; divergence disagrees: {g['divergence_disagrees'] or 'none'}."]
        lines += ["", f"Twin-tuned / true-tuned on the true rig: {_f(r['ratio_twin_over_true'])} (target ≤ {results['target_ratio']}); "
                  f"ideal-tuned / true-tuned: {_f(r['ratio_ideal_over_true'])}"
                  f"{' (ideal-tuned diverged)' if r['on_true_rig']['ideal']['diverged'] else ''}.", ""]
    return "\n".join(lines)


def _std_cell(e: dict) -> str:
    if e.get("rel_std") is None:
        return ""
    if e.get("rel_std_noise") is None:
        return f"{100 * e['rel_std']:.3g} %"
    dom = e.get("dominant_fixed")
    return (f"{100 * e['rel_std']:.3g} % ({100 * e['rel_std_noise']:.2g} / {100 * e['rel_std_fixed']:.2g} %"
            f"{'; ' + dom['name'] if dom else ''})")


def rewrite_report(out: str, copy_to: str | None = None) -> int:
    """``--report``: the fit errors (from each rig's twin file, where it is there), the summary
    and ``study.md`` again from ``out/results.json`` (the rigs as run)."""
    import json

    import yaml

    path = os.path.join(out, "results.json")
    try:
        with open(path, encoding="utf-8") as f:
            results = json.load(f)
        for r in results["rigs"]:
            twin_file = _resolve(r["twin_file"], out)
            if os.path.isfile(twin_file):
                with open(twin_file, encoding="utf-8") as f:
                    r["fit_errors"] = fit_errors(r["truth"], yaml.safe_load(f))
                bad = [n for n, e in r["fit_errors"].items() if e["status"] == "fitted" and not e["within_10pct"]]
                r["identifiable_within_10pct"], r["outside_10pct"] = not bad, bad
        results["summary"] = summarize(results["rigs"])
    except (OSError, ValueError, KeyError, TypeError) as exc:
        print(f"twin_study: error: --out {out}: no readable results.json ({type(exc).__name__}: {str(exc)[:200]})", file=sys.stderr)
        return 2
    write_results(results, out, copy_to)
    print(f"rewrote {os.path.join(out, 'study.md')}: {results['summary']}")
    return 0


def main(argv=None, prog: str = "qcar study twin-study") -> int:
    p = argparse.ArgumentParser(prog=prog, description=__doc__.split("\n")[0])
    p.add_argument("--rigs", type=int, default=3, help="random rigs (default 3)")
    p.add_argument("--seed", type=int, default=2000, help="rig k draws its effects from default_rng(seed + k) (default 2000)")
    p.add_argument("--out", default="runs/twin_study", help="folder for results.json, study.md and rig_k/ (default runs/twin_study)")
    p.add_argument("--sweep", default=DEFAULT_SWEEP, help="the settings grid (a control-stage sweep file; its plant: is replaced)")
    p.add_argument("--id-s", type=float, default=60.0, help="identification log length [s] (default 60)")
    p.add_argument("--validation-s", type=float, default=10.0, help="validation after it [s] (default 10)")
    p.add_argument("--resume", action="store_true", help="keep the rigs of --out's results.json made with the same seeds, grid and log lengths")
    p.add_argument("--refit", action="store_true", help="fit the identification logs of --out's earlier rigs again (same seeds, grid and "
                   "log lengths; not re-simulated); the true- and ideal-plant sweeps are kept, the twin's redone where the twin changed")
    p.add_argument("--copy-to", default=None, metavar="DIR", help="also write results.json and study.md to DIR with the paths relative "
                   "to the working directory (e.g. docs/twin_study, run from the repository root)")
    p.add_argument("--report", action="store_true", help="only rewrite study.md (and the summary) from --out's results.json")
    p.add_argument("--quiet", action="store_true")
    args = p.parse_args(argv)
    if args.report:
        return rewrite_report(args.out, args.copy_to)
    if args.refit and args.resume:
        print("twin_study: error: --refit: give --refit or --resume, not both", file=sys.stderr)
        return 2
    for flag, v, lo in (("--rigs", args.rigs, 1), ("--seed", args.seed, 0)):
        if v < lo:
            print(f"twin_study: error: {flag}: must be an integer >= {lo}, got {v}", file=sys.stderr)
            return 2
    for flag, v in (("--id-s", args.id_s), ("--validation-s", args.validation_s)):
        if not (math.isfinite(v) and v > 0):
            print(f"twin_study: error: {flag}: must be a number > 0, got {v}", file=sys.stderr)
            return 2
    if not os.path.isfile(args.sweep):
        print(f"twin_study: error: --sweep {args.sweep}: no such file", file=sys.stderr)
        return 2
    import jax

    if not jax.config.jax_enable_x64:  # the process-wide flag is the command's (qcar study twin-study) to set
        print("twin_study: error: needs float64: run it as `qcar study twin-study ...`", file=sys.stderr)
        return 2
    say = (lambda msg: None) if args.quiet else (lambda msg: print(msg, flush=True))
    try:
        res = run_study(args.rigs, args.out, seed=args.seed, sweep_file=args.sweep, id_s=args.id_s, validation_s=args.validation_s,
                        resume=args.resume, refit=args.refit, copy_to=args.copy_to, progress=say)
    except KeyboardInterrupt:
        print(f"twin_study: interrupted ({PARTIAL_NAME} holds the rigs finished; {RESULTS_NAME} is the earlier run's)", file=sys.stderr)
        return 130
    except (ValueError, FileNotFoundError) as exc:
        if not args.refit:
            raise
        print(f"twin_study: error: {str(exc).splitlines()[0]}", file=sys.stderr)
        return 2
    print(f"wrote {os.path.join(args.out, 'results.json')}, {os.path.join(args.out, 'study.md')}: {res['summary']}")
    return 0

