"""stage: twr sweeps, plant.effects in sweeps, and the robust aggregate (issues 10 and 11).

References: ``qcar_jax.twr.twr_sweep`` called directly (TWR rows); the vectorised ideal stage
(effects off); ``effects.simulate_rig`` + ``lms.identify_plant`` + ``metrics`` called directly
(effects on); a brute-force numpy worst case (robust selection, on synthetic rows).
"""

from __future__ import annotations

import json
import os

import jax.numpy as jnp
import numpy as np
import pytest
import yaml

from qcar_jax import cli
from qcar_jax.spec.plant import PlantSpec
from qcar_jax.sweep import outputs, robust, signals_np
from qcar_jax.sweep.config import SweepError, parse_sweep
from qcar_jax.sweep.engine import run_sweep

TWR_TINY = {
    "name": "twr-tiny", "stage": "twr", "precision": "float64", "duration_s": 2.0,
    "twr": {"nperseg": 256, "id_duration_s": 2.0, "n_iter": 3, "band_hz": [0.5, 60.0]},
    "engine": {"final_window": 1000}, "output": {"keep_best": 1},
    "parameters": {"twr.alpha": {"values": [0.5, 1.0]}},
}

CONTROL_TINY = {
    "name": "ctl-tiny", "stage": "control", "precision": "float64", "duration_s": 3.0,
    "id": {"duration_s": 3.0, "n_taps": 30}, "control": {"n_taps": 40, "delay": 10},
    "engine": {"final_window": 1000, "convergence_window_s": 0.5},
    "parameters": {"control.mu_normalized": {"values": [0.02, 0.1]}},
}


def _twr_reference(sweep, rows):
    """twr.twr_sweep called directly on the rig and desired response of configurations ``rows``
    (one seed, one plant: they share both)."""
    from qcar_jax import twr

    fs = sweep.config["fs"]
    i = rows[0]
    p = sweep.value(i, "plant")
    des = sweep.value(i, "control")["desired"]
    n = round(sweep.value(i, "duration_s") * fs)
    pp = signals_np.plant_params(PlantSpec.from_mapping(p))
    road = signals_np.shaped_noise(sweep.value(i, "seed"), signals_np.STREAM_DESIRED, n, des["filters"], des["rms"], fs)
    d = signals_np.simulate(signals_np.discrete_matrices(pp, fs, des["plant_method"]), road)
    mats = signals_np.discrete_matrices(pp, fs, p["method"], p.get("input_delay_samples", 0))
    dss = signals_np.state_space(tuple(jnp.asarray(m) for m in mats), fs)
    cfgs = [dict(sweep.value(j, "twr"), seed=sweep.value(j, "seed")) for j in rows]
    return twr.twr_sweep(cfgs, dss=dss, desired=jnp.asarray(d), metrics_window=1000)


def test_twr_sweep_rows_equal_direct_twr_sweep(tmp_path):
    sweep = parse_sweep(TWR_TINY)
    res = run_sweep(sweep)
    assert len(sweep) == 2
    refs = _twr_reference(sweep, [0, 1])
    for i, ref in enumerate(refs):
        for k, p in enumerate(("sprung", "unsprung")):
            np.testing.assert_allclose(res.rows[f"rms_error_pct_{p}"][i], ref["rms_error_pct"][-1, k], rtol=1e-12)
            np.testing.assert_allclose(res.rows[f"db_reduction_{p}"][i], ref["db_reduction"][-1, k], rtol=1e-12)
            np.testing.assert_allclose(res.rows[f"convergence_time_s_{p}"][i], ref["convergence_rig_time_s"][k], rtol=1e-12)
            assert np.isnan(res.rows[f"wiener_rms_error_pct_{p}"][i])
        np.testing.assert_allclose(res.stage._results["iter_rms_error_pct"][i], ref["rms_error_pct"], rtol=1e-12)
        assert bool(res.rows["diverged"][i]) == ref["diverged"]
        assert res.rows["rig_time_s"][i] == pytest.approx(2.0 + 3 * 2.0)
    # the first playback of alpha 0.5 and alpha 1 are the same drive u_1; α changes later ones
    it = res.stage._results["iter_rms_error_pct"]
    np.testing.assert_allclose(it[0, 0], it[1, 0], rtol=1e-12)
    assert not np.allclose(it[0, 1], it[1, 1])
    # outputs: no best.yaml; best_twr.yaml + best_drive.npy + per-iteration CSV
    summary = outputs.write_outputs(res, str(tmp_path), plots=False)
    files = os.listdir(tmp_path)
    assert "best.yaml" not in files and {"best_twr.yaml", "best_drive.npy", "twr_iterations.csv"} <= set(files)
    best = summary["selection"]["index"]
    vals = res.rows["rms_error_pct_max"]
    assert best == int(np.argmin(vals))
    doc = yaml.safe_load((tmp_path / "best_twr.yaml").read_text())
    assert doc["twr"]["alpha"] == sweep.value(best, "twr.alpha")
    drive = np.load(tmp_path / "best_drive.npy")
    np.testing.assert_allclose(drive, refs[best]["final_drive"], rtol=1e-9, atol=1e-12)
    lines = (tmp_path / "twr_iterations.csv").read_text().strip().splitlines()
    assert len(lines) == 1 + 2 * 3


def test_effects_off_sweep_equals_ideal_sweep():
    r0 = run_sweep(parse_sweep(CONTROL_TINY))
    r1 = run_sweep(parse_sweep({**CONTROL_TINY, "plant": {"effects": {"preset": "ideal"}}}))
    assert type(r1.stage).__name__ == "ControlStage"
    assert r0.rows.keys() == r1.rows.keys()
    for k in r0.rows:
        np.testing.assert_array_equal(r0.rows[k], r1.rows[k], err_msg=k)


def test_effects_on_id_row_equals_direct_rig_identification():
    from qcar_jax import lms, metrics
    from qcar_jax.sim.effects import RigEffects, simulate_rig
    from qcar_jax.sweep.effects_stage import STREAM_ID_NOISE, _key

    spec = {"name": "id-rig", "stage": "id", "precision": "float64", "id": {"duration_s": 2.0, "n_taps": 20},
            "engine": {"final_window": 1000}, "plant": {"effects": {"preset": "rig-like", "friction_n": 20.0}},
            "parameters": {"plant.effects.damper_asymmetry": {"values": [0.0, 0.3]}}}
    sweep = parse_sweep(spec)
    res = run_sweep(sweep)
    assert type(res.stage).__name__ == "RigIdStage"
    fs = 1000.0
    exc = sweep.config["id"]["excitation"]
    x = signals_np.shaped_noise(0, signals_np.STREAM_EXCITATION, 2000, exc["filters"], exc["rms"], fs)
    pp = signals_np.plant_params(PlantSpec.from_mapping(sweep.config["plant"]))
    for i, a in enumerate((0.0, 0.3)):
        eff = RigEffects.rig_like(friction_n=20.0, damper_asymmetry=a,
                                  delay_samples=2 + sweep.config["plant"].get("input_delay_samples", 0))
        y = simulate_rig(pp, eff, jnp.asarray(x), fs, _key(0, STREAM_ID_NOISE))
        mu = 0.2 / (20 * np.mean(x**2))
        r = lms.identify_plant(jnp.asarray(x), y, jnp.asarray([mu, mu]), 20)
        want = np.asarray(metrics.rms_error_pct(r.error, y, 1000))
        np.testing.assert_allclose([res.rows["rms_error_pct_sprung"][i], res.rows["rms_error_pct_unsprung"][i]], want, rtol=1e-9)
    assert res.rows["rms_error_pct_unsprung"][1] != res.rows["rms_error_pct_unsprung"][0]


def _robust_sweep():
    return parse_sweep({
        "name": "rob", "stage": "control",
        "plant": {"effects": {"preset": "rig-like"}},
        "metric": {"name": "rms_error_pct_max", "aggregate": "robust", "over": ["seed", "plant.effects.friction_n"]},
        "parameters": {"control.mu_normalized": {"values": [0.01, 0.03, 0.1, 0.3]},
                       "plant.effects.friction_n": {"values": [0.0, 20.0, 40.0]}, "seed": {"values": [0, 1]}},
    })


def test_robust_aggregate_picks_best_worst_case_never_diverged():
    sweep = _robust_sweep()
    n = len(sweep)
    assert n == 24
    rng = np.random.default_rng(3)
    mu = np.array(sweep.column("control.mu_normalized"))
    fr = np.array(sweep.column("plant.effects.friction_n"))
    # per config: error grows with friction at a config-dependent rate (mu 0.3 best nominal, worst case bad)
    base = {0.01: 9.0, 0.03: 6.0, 0.1: 4.0, 0.3: 1.0}
    slope = {0.01: 0.05, 0.03: 0.08, 0.1: 0.02, 0.3: 0.5}
    err = np.array([base[m] + slope[m] * f for m, f in zip(mu, fr)]) + rng.uniform(0, 0.1, n)
    div = np.zeros(n, bool)
    div[(mu == 0.1) & (fr == 40.0) & (np.array(sweep.column("seed")) == 1)] = True  # best worst case, but diverged once
    rows = {"rms_error_pct_max": err, "diverged": div, "convergence_time_s_max": np.ones(n)}
    sel = outputs.select(sweep, rows)
    # brute force: worst case over seed x friction per mu, excluding any config with a diverged variant
    worst = {m: (np.inf if div[mu == m].any() else err[mu == m].max()) for m in base}
    want = min(worst, key=worst.get)
    assert want == 0.03  # 0.1 would win (4.8 < 9.2) had it not diverged on one variant
    assert mu[sel["index"]] == want
    assert sel["value"] == pytest.approx(worst[want], rel=0, abs=0)
    assert sel["n_groups"] == 4 and sel["n_diverged_groups"] == 1
    summ = robust.summary(sweep, rows, sel, robust.selection_groups(sweep)[1])
    nom = {m: err[(mu == m) & (fr == 0.0)].max() for m in base}
    assert summ["nominal_pick"]["settings"]["control.mu_normalized"] == 0.3
    assert summ["robust_pick"]["settings"]["control.mu_normalized"] == 0.03
    assert summ["cost_on_nominal"] == pytest.approx(nom[0.03] - nom[0.3], rel=1e-12)
    assert summ["nominal_variant"] == {"plant.effects.friction_n": 0.0} and not summ["same_choice"]
    # every config diverged somewhere -> nothing selected
    sel2 = outputs.select(sweep, {**rows, "diverged": (fr == 40.0)})
    assert sel2["index"] is None


def _write(tmp_path, spec) -> str:
    p = tmp_path / "s.yaml"
    p.write_text(yaml.safe_dump(spec))
    return str(p)


@pytest.mark.parametrize("spec, where", [
    ({**TWR_TINY, "twr": {"alpah": 1.0}}, "twr.alpah"),
    ({**TWR_TINY, "parameters": {"twr.nperseg": {"values": [256, 4096]}}}, 'parameters["twr.nperseg"].values[1]'),
    ({**TWR_TINY, "parameters": {"twr.alpha": {"values": [0.5, -1.0]}}}, 'parameters["twr.alpha"].values[1]'),
    ({**CONTROL_TINY, "twr": {"alpha": 1.0}}, "twr"),
    ({**CONTROL_TINY, "plant": {"effects": {"preset": "rig-like", "frction_n": 2}}}, "plant.effects.frction_n"),
    ({**CONTROL_TINY, "plant": {"effects": {"preset": "rig-ish"}}}, "plant.effects.preset"),
    ({**CONTROL_TINY, "metric": {"aggregate": "robust", "over": ["seed", "plant.effects.friction_n"]}}, "metric.over[1]"),
    ({**CONTROL_TINY, "metric": {"aggregate": "robust"}}, "metric.over"),
])
def test_bad_keys_exit_2_naming_the_yaml_path(tmp_path, capsys, spec, where):
    out = tmp_path / "run"
    assert cli.main(["sweep", _write(tmp_path, spec), "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert f": {where}:" in err, err
    assert not out.exists() or not os.listdir(out)
    with pytest.raises(SweepError) as exc:
        parse_sweep(spec)
    assert exc.value.path == where


def test_robust_summary_is_recorded(tmp_path):
    sweep = _robust_sweep()
    n = len(sweep)
    rows = {"rms_error_pct_max": np.arange(n, dtype=float) + 1, "diverged": np.zeros(n, bool),
            "convergence_time_s_max": np.ones(n)}

    sel = outputs.select(sweep, rows)
    rec = robust.summary(sweep, rows, sel, robust.selection_groups(sweep)[1])
    json.dumps(rec)  # plain JSON
    assert rec["over"] == ["seed", "plant.effects.friction_n"]
    assert rec["robust_pick"]["worst_case"] == sel["value"]
