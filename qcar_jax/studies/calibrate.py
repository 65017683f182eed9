"""``qcar calibrate-rig``: does the rig-like plant lose what the thesis lost on the real rig?

Runs the thesis' rig experiments twice, on the ideal linear plant (``RigEffects.ideal()``,
Tustin, the thesis' simulation model) and on the rig-like plant (``RigEffects.rig_like()``),
and writes ``report.md`` + ``results.json`` with our numbers next to Tables 3–5:

1. **Identification (§6.3):** excitation = white noise through 1-pole 4 Hz ∗ 4-pole 85 Hz
   Butterworth (§6.3.2), scaled so the linear plant's unsprung acceleration is 0.75 G rms
   (≈ ±3 G peaks, Fig 6-12); 700-tap LMS per path, μ_n = 0.2 for the first half then 0.05
   (§6.3.3 "started at around 0.2 … fine tuned down to around 0.05", read as unit-free
   μ_n = μ·L·P_x). RMS error % = RMS(e)/RMS(measured) over the last 10 000 samples.
2. **Desired data (§6.4.2):** white noise through 1-pole 4 Hz ∗ 4-pole 50 Hz, played into
   the plant for 60 s (scaled so the linear plant's 15 Hz unsprung data is 0.4 G rms,
   ≈ ±1.5 G peaks of Fig 6-22), the measured responses low-passed by a 4-pole Butterworth
   at 15 Hz (set 1) or 30 Hz (set 2) — the same recording filtered twice, as in the thesis.
3. **Control (§6.4.3–6.4.4):** FxLMS, 1700 taps, delay 550, reference = desired unsprung,
   models from step 1 on the same plant, the 60 s data looped for the run. Step sizes are
   unit-free (μ_i = μ_n / (N·P_f,i), same μ_n on both paths); the thesis tuned μ live on
   each plant, so each plant gets the best μ_n of a small grid (all grid values are in
   results.json, and "sim-tuned μ on the rig" is reported too). Error % = RMS(e)/RMS(d_Δ)
   over the last 10 000 samples; dB = 10·log10 of the desired / error power there.
4. **Robust selection (criterion 3):** candidate control settings (μ_n × variant) on a set
   of plant variants (ideal, rig-like, a milder and a harsher rig); the nominal choice is
   the best on the ideal plant, the robust choice minimises the worst case over variants
   (:func:`qcar_jax.common.robust.robust`), never a configuration that diverged anywhere.
"""

from __future__ import annotations

import time

from qcar_jax.studies import thesis

THESIS = thesis.TABLES  # Tables 3–5: {experiment: {sim | rig: RMS error %, sim_db | rig_db: dB}}

ID_FILTERS = [{"order": 1, "cutoff_hz": 4.0}, {"order": 4, "cutoff_hz": 85.0}]
DESIRED_FILTERS = [{"order": 1, "cutoff_hz": 4.0}, {"order": 4, "cutoff_hz": 50.0}]

FULL = {
    "fs": 1000.0,
    "id": {
        "n_taps": 700,
        "duration_s": 100.0,
        "mu_normalized": [0.2, 0.05],
        "unsprung_rms_g": 0.75,
    },
    "desired": {
        "duration_s": 60.0,
        "lowpass_hz": [15.0, 30.0],
        "lowpass_order": 4,
        "unsprung_rms_g_15hz": 0.4,
    },
    "control": {
        "n_taps": 1700,
        "delay": 550,
        "duration_s": 300.0,
        "mu_normalized": [0.003, 0.01, 0.03],
    },
    "robust": {
        "duration_s": 120.0,
        "mu_normalized": [0.003, 0.01, 0.03, 0.1],
        "variants": ["fxlms", "modified"],
        "data": 15.0,
    },
    "window": 10000,
}
QUICK = {
    "fs": 1000.0,
    "id": {"n_taps": 700, "duration_s": 20.0, "mu_normalized": [0.2, 0.05], "unsprung_rms_g": 0.75},
    "desired": {
        "duration_s": 20.0,
        "lowpass_hz": [15.0, 30.0],
        "lowpass_order": 4,
        "unsprung_rms_g_15hz": 0.4,
    },
    "control": {"n_taps": 1700, "delay": 550, "duration_s": 40.0, "mu_normalized": [0.01]},
    "robust": {
        "duration_s": 20.0,
        "mu_normalized": [0.01, 0.1],
        "variants": ["fxlms"],
        "data": 15.0,
    },
    "window": 5000,
}


def plant_variants() -> dict:
    """Named plant variants for robust selection: ``{name: RigEffects}``."""
    from qcar_jax.common.plant_numpy import LBF_N
    from qcar_jax.sim.effects import RigEffects

    return {
        "ideal": RigEffects.ideal(),
        "rig_like": RigEffects.rig_like(),
        "rig_mild": RigEffects.rig_like(
            delay_samples=1,
            friction_n=4.0 * LBF_N,
            damper_asymmetry=0.15,
            noise_rms_g=0.0025,
        ),
        "rig_harsh": RigEffects.rig_like(
            delay_samples=4,
            actuator_hz=100.0,
            friction_n=10.0 * LBF_N,
            damper_asymmetry=0.45,
            noise_rms_g=0.01,
        ),
    }


# ---------------------------------------------------------------------------- pieces


def _pct(e, d, window):
    import numpy as np

    e, d = np.asarray(e)[-window:], np.asarray(d)[-window:]
    with np.errstate(all="ignore"):
        pct = 100.0 * np.sqrt(np.mean(e**2, axis=0)) / np.sqrt(np.mean(d**2, axis=0))
        db = 10.0 * np.log10(np.mean(d**2, axis=0) / np.mean(e**2, axis=0))
    pct = np.where(np.isfinite(pct), pct, np.inf)
    db = np.where(np.isfinite(db), db, -np.inf)
    return pct, db


def _paths(arr):
    """[sprung, unsprung] array → {"sprung": x, "unsprung": y} of floats."""
    return {"sprung": float(arr[0]), "unsprung": float(arr[1])}


def _identify_two_stage(x, y, n_taps, mu_n_stages):
    """LMS on both paths with μ_n stepped down over equal parts of the run (state carried)."""
    import jax
    import jax.numpy as jnp

    from qcar_jax import checks, lms
    from qcar_jax.spec.stepsize import raw_step

    dtype = checks.float_dtype(x, y)
    power = jnp.mean(x**2)
    n = x.shape[0]
    bounds = [round(i * n / len(mu_n_stages)) for i in range(len(mu_n_stages) + 1)]

    def one(d):
        state = lms.init(n_taps, dtype)
        errs = []
        for i, mu_n in enumerate(mu_n_stages):
            params = lms.make_params(raw_step(mu_n, n_taps, power), n_taps, dtype=dtype)
            state, out = lms.run(
                state, x[bounds[i] : bounds[i + 1]], d[bounds[i] : bounds[i + 1]], params
            )
            errs.append(out.error)
        return state.weights, jnp.concatenate(errs)

    w, e = jax.jit(jax.vmap(one, in_axes=1))(y)
    return w, e.T


def _control(desired, qc, effects, models, cfg, mu_n, variant, key):
    import jax.numpy as jnp
    import numpy as np

    from qcar_jax import fxlms, metrics
    from qcar_jax.sim.loop import control_on_rig
    from qcar_jax.spec.stepsize import raw_step

    c = cfg["control"]
    f = fxlms.filtered_reference(desired[:, 1], models)
    power = jnp.mean(f**2, axis=0)
    mu = raw_step(jnp.asarray(mu_n), c["n_taps"], power)
    res = control_on_rig(
        desired,
        qc,
        effects,
        models,
        c["n_taps"],
        c["delay"],
        mu,
        fs=cfg["fs"],
        variant=variant,
        key=key,
    )
    d_del = res.error + res.response
    pct, db = _pct(res.error, d_del, cfg["window"])
    div = np.asarray(metrics.diverged(res.error, d_del, cfg["window"]))
    pct = np.where(div, np.inf, pct)
    return {
        "rms_error_pct": _paths(pct),
        "db_reduction": _paths(db),
        "diverged": bool(np.any(div)),
        "mu_normalized": float(mu_n),
        "variant": variant,
    }


def _score(entry):
    """Worst path of one control run (inf when diverged)."""
    import math

    if entry["diverged"]:
        return math.inf
    return max(entry["rms_error_pct"].values())


def _experiment(qc, effects, cfg, signals_, keys):
    """ID + desired data + control on one plant. Returns the results dict and the models."""
    import jax.numpy as jnp
    import numpy as np
    import scipy.signal

    from qcar_jax.sim.effects import simulate_rig

    fs = cfg["fs"]
    x_id, x_des = signals_
    y = simulate_rig(qc, effects, x_id, fs, keys[0])
    models, e = _identify_two_stage(x_id, y, cfg["id"]["n_taps"], cfg["id"]["mu_normalized"])
    pct, db = _pct(e, y, cfg["window"])
    out = {"id": {"rms_error_pct": _paths(pct), "db_reduction": _paths(db)}}
    y_des = np.asarray(simulate_rig(qc, effects, x_des, fs, keys[1]))
    n_ctrl = int(round(cfg["control"]["duration_s"] * fs))
    for lp in cfg["desired"]["lowpass_hz"]:
        sos = scipy.signal.butter(cfg["desired"]["lowpass_order"], lp, fs=fs, output="sos")
        d = scipy.signal.sosfilt(sos, y_des, axis=0)
        reps = -(-n_ctrl // d.shape[0])
        desired = jnp.asarray(np.tile(d, (reps, 1))[:n_ctrl])
        grid = [
            _control(desired, qc, effects, models, cfg, m, "fxlms", keys[2])
            for m in cfg["control"]["mu_normalized"]
        ]
        best = min(range(len(grid)), key=lambda i: _score(grid[i]))
        out[f"control_{lp:g}hz"] = {
            "desired_rms_g": _paths(np.sqrt(np.mean(d**2, axis=0))),
            "desired_peak_g": _paths(np.max(np.abs(d), axis=0)),
            "grid": grid,
            "best": grid[best],
        }
    return out, models


def _signals(qc, cfg, key):
    """The ID excitation and the desired-generation drive (both m/s), scaled on the linear plant."""
    import jax
    import numpy as np
    import scipy.signal

    from qcar_jax import plant, signals

    fs = cfg["fs"]
    dss = plant.discretize(plant.continuous_ss(qc), fs, "tustin")
    k_id, k_des = jax.random.split(key)
    n_id = int(round(cfg["id"]["duration_s"] * fs))
    n_des = int(round(cfg["desired"]["duration_s"] * fs))
    x_id = signals.band_limited_noise(k_id, n_id, ID_FILTERS, 1.0, fs)
    x_id = x_id * (
        cfg["id"]["unsprung_rms_g"] / float(np.std(np.asarray(plant.simulate(dss, x_id))[:, 1]))
    )
    x_des = signals.band_limited_noise(k_des, n_des, DESIRED_FILTERS, 1.0, fs)
    sos = scipy.signal.butter(cfg["desired"]["lowpass_order"], 15.0, fs=fs, output="sos")
    lin15 = scipy.signal.sosfilt(sos, np.asarray(plant.simulate(dss, x_des))[:, 1])
    x_des = x_des * (cfg["desired"]["unsprung_rms_g_15hz"] / float(np.std(lin15)))
    return x_id, x_des


def _robust_study(qc, cfg, signals_, key):
    import jax
    import jax.numpy as jnp
    import numpy as np
    import scipy.signal

    from qcar_jax.common.robust import robust, select_robust
    from qcar_jax.sim.effects import simulate_rig

    r = cfg["robust"]
    fs = cfg["fs"]
    x_id, x_des = signals_
    variants = plant_variants()
    cand = [(m, v) for v in r["variants"] for m in r["mu_normalized"]]
    n_ctrl = int(round(r["duration_s"] * fs))
    sub = dict(cfg, control=dict(cfg["control"], duration_s=r["duration_s"]))
    table = {}
    for vi, (name, eff) in enumerate(variants.items()):
        keys = jax.random.split(jax.random.fold_in(key, vi), 3)
        y = simulate_rig(qc, eff, x_id, fs, keys[0])
        models, _ = _identify_two_stage(x_id, y, cfg["id"]["n_taps"], cfg["id"]["mu_normalized"])
        y_des = np.asarray(simulate_rig(qc, eff, x_des, fs, keys[1]))
        sos = scipy.signal.butter(cfg["desired"]["lowpass_order"], r["data"], fs=fs, output="sos")
        d = scipy.signal.sosfilt(sos, y_des, axis=0)
        desired = jnp.asarray(np.tile(d, (-(-n_ctrl // d.shape[0]), 1))[:n_ctrl])
        table[name] = [_control(desired, qc, eff, models, sub, m, v, keys[2]) for m, v in cand]
    names = list(variants)
    errors = np.array([[_score(table[n][i]) for n in names] for i in range(len(cand))])
    diverged = np.array([[table[n][i]["diverged"] for n in names] for i in range(len(cand))])
    ideal_col = names.index("ideal")
    ideal_scores = np.where(diverged[:, ideal_col], np.inf, errors[:, ideal_col])
    nominal = int(np.argmin(ideal_scores))
    worst = robust(errors, diverged)
    try:
        chosen = select_robust(errors, diverged)
    except ValueError:
        chosen = None

    def desc(i):
        m, v = cand[i]
        return {
            "mu_normalized": m,
            "variant": v,
            "ideal_pct": float(errors[i, ideal_col]),
            "worst_pct": float(worst[i]),
            "per_variant_pct": {n: float(errors[i, j]) for j, n in enumerate(names)},
        }

    return {
        "candidates": [{"mu_normalized": m, "variant": v} for m, v in cand],
        "plant_variants": {n: e.as_dict() for n, e in variants.items()},
        "score": "max over paths of RMS error % (last window); inf = diverged",
        "errors": errors.tolist(),
        "diverged": diverged.tolist(),
        "nominal": desc(nominal),
        "robust": None if chosen is None else desc(chosen),
        "cost_on_ideal_pct": None
        if chosen is None
        else float(errors[chosen, ideal_col] - errors[nominal, ideal_col]),
    }


def calibrate(cfg: dict, seed: int = 0, robust_study: bool = True) -> dict:
    """Run the calibration described in the module docstring; returns the results dict.

    It computes in float64: JAX's x64 mode must be on (``qcar calibrate-rig`` sets it)."""
    import jax

    if not jax.config.jax_enable_x64:  # a process-wide flag: the command's to set
        raise ValueError("calibrate needs float64 (jax_enable_x64): call jax.config.update('jax_enable_x64', True) "
                         "before any array, or run `qcar calibrate-rig`")
    from qcar_jax.plant import QuarterCarParams
    from qcar_jax.sim.effects import RigEffects

    t0 = time.time()
    qc = QuarterCarParams.thesis()
    key = jax.random.PRNGKey(seed)
    k_sig, k_ideal, k_rig, k_rob = jax.random.split(key, 4)
    sig = _signals(qc, cfg, k_sig)
    results = {"config": cfg, "seed": seed, "plant": qc.as_dict(), "thesis": THESIS, "effects": {}}
    plants = {"sim": (RigEffects.ideal(), k_ideal), "rig": (RigEffects.rig_like(), k_rig)}
    for name, (eff, k) in plants.items():
        results["effects"][name] = eff.as_dict()
        results[name], _ = _experiment(qc, eff, cfg, sig, jax.random.split(k, 3))
    # the simulation-tuned step on the rig
    for lp in cfg["desired"]["lowpass_hz"]:
        key_ = f"control_{lp:g}hz"
        mu_sim = results["sim"][key_]["best"]["mu_normalized"]
        results["rig"][key_]["sim_tuned"] = next(
            g for g in results["rig"][key_]["grid"] if g["mu_normalized"] == mu_sim
        )
    if robust_study:
        results["robust"] = _robust_study(qc, cfg, sig, k_rob)
    results["runtime_s"] = time.time() - t0
    return results


def _fmt(v, nd=1):
    import math

    if v is None:
        return "–"
    if isinstance(v, float) and math.isinf(v):
        return "diverged"
    return f"{v:.{nd}f}"


def report_markdown(res: dict) -> str:
    """The report table: ours next to the thesis' Tables 3–5."""
    lines = ["# Rig-like plant vs the thesis' rig (Tables 3–5)", ""]
    lines.append(
        f"Runtime {res['runtime_s']:.0f} s, seed {res['seed']}. RMS error % over the last {res['config']['window']} samples "
        "(ID: of the measured response; control: of the delayed desired response); dB = power reduction there."
    )
    lines.append("")
    lines.append(
        "| experiment | path | thesis sim | ours sim (ideal) | thesis rig | ours rig (rig_like) | thesis ×  | ours × |"
    )
    lines.append("|---|---|---|---|---|---|---|---|")
    rows = [("ID (Table 3)", "id", "id")]
    for lp in res["config"]["desired"]["lowpass_hz"]:
        tab = "Table 4" if lp == 15.0 else ("Table 5" if lp == 30.0 else "")
        rows.append((f"control {lp:g} Hz ({tab})", f"control_{lp:g}hz", f"control_{lp:g}hz"))
    for label, key, tkey in rows:
        for path in ("unsprung", "sprung"):
            ours_sim = (
                res["sim"][key]["rms_error_pct"][path]
                if key == "id"
                else res["sim"][key]["best"]["rms_error_pct"][path]
            )
            ours_rig = (
                res["rig"][key]["rms_error_pct"][path]
                if key == "id"
                else res["rig"][key]["best"]["rms_error_pct"][path]
            )
            th = THESIS.get(tkey, {})
            th_sim = th.get("sim", {}).get(path)
            th_rig = th.get("rig", {}).get(path)
            th_x = th_rig / th_sim if th_sim and th_rig else None
            our_x = ours_rig / ours_sim if ours_sim and ours_sim > 0 else None
            sim_txt = (
                ("<1" if (key == "id" and path == "sprung") else _fmt(th_sim)) if th_sim else "–"
            )
            lines.append(
                f"| {label} | {path} | {sim_txt} | {_fmt(ours_sim, 2)} | {_fmt(th_rig)} | {_fmt(ours_rig)} | "
                f"{('>' if key == 'id' and path == 'sprung' else '') + _fmt(th_x)} | {_fmt(our_x)} |"
            )
    lines.append("")
    lines.append(
        "dB reduction (ours, sim → rig): "
        + "; ".join(
            f"{k}: unsprung {_fmt(res['sim'][k]['db_reduction']['unsprung'] if k == 'id' else res['sim'][k]['best']['db_reduction']['unsprung'], 0)} → "
            f"{_fmt(res['rig'][k]['db_reduction']['unsprung'] if k == 'id' else res['rig'][k]['best']['db_reduction']['unsprung'], 0)} dB, "
            f"sprung {_fmt(res['sim'][k]['db_reduction']['sprung'] if k == 'id' else res['sim'][k]['best']['db_reduction']['sprung'], 0)} → "
            f"{_fmt(res['rig'][k]['db_reduction']['sprung'] if k == 'id' else res['rig'][k]['best']['db_reduction']['sprung'], 0)} dB"
            for k, *_ in [(r[1],) for r in rows]
        )
    )
    def db(exp, col):
        return f"{THESIS[exp][col]['unsprung']:g}/{THESIS[exp][col]['sprung']:g}"

    lines.append(
        f"(thesis: ID {db('id', 'sim_db')} → {db('id', 'rig_db')} dB; control {db('control_15hz', 'sim_db')} → "
        f"{db('control_15hz', 'rig_db')} dB at 15 Hz, {db('control_30hz', 'rig_db')} dB at 30 Hz; unsprung/sprung)"
    )
    lines.append("")
    lines.append("Control step sizes (unit-free μ_n, both paths), best of the grid per plant:")
    for lp in res["config"]["desired"]["lowpass_hz"]:
        k = f"control_{lp:g}hz"
        st = res["rig"][k].get("sim_tuned")
        lines.append(
            f"- {lp:g} Hz data: sim μ_n = {res['sim'][k]['best']['mu_normalized']:g}, rig μ_n = {res['rig'][k]['best']['mu_normalized']:g}; "
            f"the sim-tuned μ_n on the rig: unsprung {_fmt(st['rms_error_pct']['unsprung'])} %, sprung {_fmt(st['rms_error_pct']['sprung'])} %"
            f" (desired rms {res['rig'][k]['desired_rms_g']['unsprung']:.2f} / {res['rig'][k]['desired_rms_g']['sprung']:.2f} G, "
            f"peak {res['rig'][k]['desired_peak_g']['unsprung']:.2f} / {res['rig'][k]['desired_peak_g']['sprung']:.2f} G unsprung / sprung)"
        )
    rob = res.get("robust")
    if rob:
        lines += ["", "## Robust selection over plant variants (criterion 3)", ""]
        names = list(rob["plant_variants"])
        lines.append("| μ_n | variant | " + " | ".join(names) + " | worst |")
        lines.append("|---|---|" + "---|" * (len(names) + 1))
        for c, row in zip(rob["candidates"], rob["errors"]):
            finite = [v for v in row]
            lines.append(
                f"| {c['mu_normalized']:g} | {c['variant']} | "
                + " | ".join(_fmt(v) for v in finite)
                + f" | {_fmt(max(finite))} |"
            )
        nom, r = rob["nominal"], rob["robust"]
        lines.append("")
        lines.append(
            f"Nominal choice (best on the ideal plant): μ_n = {nom['mu_normalized']:g} {nom['variant']}: ideal {_fmt(nom['ideal_pct'])} %, worst case {_fmt(nom['worst_pct'])} %."
        )
        if r:
            lines.append(
                f"Robust choice (best worst case): μ_n = {r['mu_normalized']:g} {r['variant']}: ideal {_fmt(r['ideal_pct'])} %, worst case {_fmt(r['worst_pct'])} %; "
                f"cost on the ideal plant {_fmt(rob['cost_on_ideal_pct'], 2)} percentage points."
            )
        else:
            lines.append("Robust choice: none (every candidate diverged on some variant).")
        lines.append(
            "Score = max over the two paths of the RMS error % (diverged = inf, never selected)."
        )
    lines.append("")
    lines.append(
        "Rig-like effects: " + ", ".join(f"{k}={v}" for k, v in res["effects"]["rig"].items())
    )
    return "\n".join(lines) + "\n"
