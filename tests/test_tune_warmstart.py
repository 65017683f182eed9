"""``qcar tune`` honours ``control.init`` (issue 18 item 1): the tuned FxLMS adapts from the warm
start the sweep's control stage would use, and best.yaml keeps the init the file chose.

References: the Wiener controller by :func:`qcar_jax.common.warmstart.wiener_controller` with the
path weights recomputed here by hand (raw steps μ_i = μ_n,i / (N·P_f,i), P_f,i from np.convolve),
and the drive of a frozen controller as a numpy convolution W₀ ∗ r.
"""

import copy

import jax.numpy as jnp
import numpy as np
import pytest
import yaml

SWEEP_YAML = """
name: tune-warm
stage: control
fs: 1000.0
precision: float64
duration_s: 1.5
plant: {preset: thesis, method: tustin}
id: {n_taps: 48, mu_normalized: 0.2, duration_s: 2.0}
control: {n_taps: 32, delay: 10, mu_normalized: 0.01, mu_ratio_sprung: 0.05, init: wiener}
metric: {name: rms_error_pct_max, aggregate: mean_over_seeds}
engine: {final_window: 1000}
output: {dir: OUT, plots: false}
parameters:
  seed: {values: [0, 1]}
"""


def _problem(tmp_path):
    from qcar_jax.spec.tune import parse_tune
    from qcar_jax.sweep import parse_sweep
    from qcar_jax.tune.command import Problem

    sweep = parse_sweep(yaml.safe_load(SWEEP_YAML.replace("OUT", str(tmp_path / "grid"))))
    prob = Problem(sweep, copy.deepcopy(sweep.config), parse_tune({"params": ["control.mu_normalized"]}, "control"), jnp.float64)
    return sweep, prob


def test_tune_starts_from_the_wiener_controller_of_the_identified_models(tmp_path):
    from qcar_jax.common import warmstart
    from qcar_jax.tune import gradients

    _, prob = _problem(tmp_path)
    n = prob.desired.shape[1]
    assert prob.w0 is not None and prob.w0.shape == (2, 32)
    for k, (d, m) in enumerate(zip(prob.desired, prob.models)):
        # by hand: μ_n = (0.05·0.01, 0.01); μ_i = μ_n,i / (32 P_f,i), P_f,i = mean((P̂_i ∗ d_unsprung)²)
        pf = np.array([np.mean(np.convolve(d[:, 1], m[i])[:n] ** 2) for i in range(2)])
        mu = np.array([0.0005, 0.01]) / (32 * pf)
        want = warmstart.wiener_controller(m, d, 32, 10, reference="unsprung", path_weights=mu)
        np.testing.assert_allclose(prob.w0[k], want, rtol=1e-9, atol=1e-12 * np.max(np.abs(want)))
        assert np.max(np.abs(want)) > 0  # a real controller, not zeros
        # the loop starts from W₀: with the steps frozen (μ_n = 1e-30) the drive is W₀ ∗ r throughout
        h = {"log_mu_n": jnp.log(jnp.asarray([1e-30, 1e-30])), "leakage": jnp.asarray(0.0),
             "reference": jnp.asarray([0.0, 1.0])}
        _, _, u, _ = gradients.control_run(h, jnp.asarray(d), prob.dss, jnp.asarray(m), n_taps=32, delay=10, fs=1000.0,
                                           w0=jnp.asarray(prob.w0[k]))
        np.testing.assert_allclose(np.asarray(u), np.convolve(d[:, 1], prob.w0[k])[:n], rtol=0,
                                   atol=1e-9 * np.max(np.abs(u)))
    # the warm start is what the evaluation runs from: better than zeros on the same data
    ev_w = prob.evaluate(prob.cfg)
    cfg0 = copy.deepcopy(prob.cfg)
    cfg0["control"]["init"] = "zeros"
    ev_z = prob.evaluate(cfg0)
    assert ev_w["rms_error_pct_max"] < 0.75 * ev_z["rms_error_pct_max"]  # measured 49.2 % vs 74.1 %


def test_cli_tune_with_init_wiener_records_the_init_in_best_yaml(tmp_path):
    import json

    from qcar_jax.cli import main
    from qcar_jax.spec import rig_settings as settings

    (tmp_path / "sweep.yaml").write_text(SWEEP_YAML.replace("OUT", str(tmp_path / "grid")))
    (tmp_path / "tune.yaml").write_text(yaml.safe_dump({"sweep": "sweep.yaml", "tune": {"starts": 1, "iterations": 2}}))
    out = tmp_path / "tuned"
    assert main(["tune", str(tmp_path / "tune.yaml"), "--out", str(out), "--quiet"]) == 0
    best = settings.load(out / "best.yaml")
    assert best["control"]["init"] == "wiener" and best["control"]["init_file"] is None
    rec = json.loads((out / "tune.json").read_text())
    _, prob = _problem(tmp_path)
    assert rec["start_evaluation"]["rms_error_pct_max"] == pytest.approx(prob.evaluate(prob.cfg)["rms_error_pct_max"], rel=1e-9)
