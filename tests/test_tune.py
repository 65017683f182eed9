"""Gradients of tuning metrics through the LMS / FxLMS scans (qcar_jax.tune.gradients), the
multi-start optimiser, and ``qcar tune``.

References: central finite differences of the same metric in float64 (the metric itself
is tested against numpy loops in the LMS / FxLMS tests); exact algebra for the optimiser's
rejection rule on a synthetic loss; the scale invariance of the plant (a gradient that must
vanish along the common-scale direction of the five log-parameters).
"""

from functools import partial

import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.signal

from qcar_jax import plant
from qcar_jax.tune import gradients as tune

FS = 1000.0
TRUE = plant.QuarterCarParams.thesis()
DSS = plant.discretize(plant.continuous_ss(TRUE), FS)


def central_fd(f, hyper, rel=1e-5):
    """Central differences of ``f(hyper)`` (scalar or vector) w.r.t. every flattened entry."""
    flat, unravel = jax.flatten_util.ravel_pytree(hyper)
    f = jax.jit(f)
    cols = []
    for i in range(flat.size):
        h = rel * (abs(float(flat[i])) or 1.0)  # relative step
        e = jnp.zeros_like(flat).at[i].set(h)
        cols.append((np.asarray(f(unravel(flat + e))) - np.asarray(f(unravel(flat - e)))) / (2 * h))
    return np.stack(cols, axis=-1)


def flat_jacobian(f, hyper):
    """Reverse-mode Jacobian of ``f`` (vector output) flattened like :func:`central_fd`."""
    jac = jax.jit(jax.jacrev(f))(hyper)
    return np.asarray(jax.vmap(lambda t: jax.flatten_util.ravel_pytree(t)[0])(jac))


def shaped_noise(seed, n, cutoff_hz):
    """Road velocity [m/s]: white noise through a 4th-order Butterworth (scipy), RMS 0.05."""
    b, a = scipy.signal.butter(4, cutoff_hz, fs=FS)
    u = scipy.signal.lfilter(b, a, np.random.default_rng(seed).standard_normal(n))
    return 0.05 * u / np.sqrt(np.mean(u**2))


def desired_signal(seed, n):
    """Desired responses as in §5.3.2: 50 Hz 4-pole noise into the continuous model (ZOH)."""
    d = plant.discretize(plant.continuous_ss(TRUE), FS, "zoh")
    sysd = scipy.signal.dlti(*(np.asarray(m) for m in d[:4]), dt=1 / FS)
    return scipy.signal.dlsim(sysd, shaped_noise(seed, n, 50.0))[1]


@pytest.fixture(scope="module")
def control_data():
    desired = jnp.asarray(np.stack([desired_signal(s, 3000) for s in (0, 1)]))  # two seeds
    models = jnp.asarray(plant.impulse_response(DSS, 64)).T  # (2, 64) exact FIR models
    return desired, models


def test_chunked_checkpointed_scan_equals_one_shot_values_and_gradients():
    rng = np.random.default_rng(0)
    x = jnp.asarray(rng.standard_normal(500))
    y = jnp.asarray(np.stack([np.convolve(x, [0.5, -0.2, 0.1])[:500], np.convolve(x, [1.0, 0.3])[:500]], 1))
    hyper = {"log_mu_n": jnp.log(jnp.array([0.1, 0.3])), "leakage": jnp.array(0.01)}

    @jax.jit
    def both(h):
        one = tune.id_run(h, x, y, 8), jax.grad(lambda h_: tune.id_metric(h_, x, y, 8))(h)
        chunked = tune.id_run(h, x, y, 8, chunk=48), jax.grad(lambda h_: tune.id_metric(h_, x, y, 8, chunk=48))(h)
        return one, chunked  # chunk 48: 10 checkpointed blocks + a remainder of 20

    ((w1, e1), g1), ((w2, e2), g2) = both(hyper)
    np.testing.assert_allclose(w2, w1, rtol=0, atol=1e-13)
    np.testing.assert_allclose(e2, e1, rtol=0, atol=1e-13)
    for k in hyper:
        np.testing.assert_allclose(g2[k], g1[k], rtol=1e-10)


def test_id_gradients_match_central_differences():
    """LMS identification: d/d(log μ_n per path, leakage) of the final-window and the
    time-weighted error power (dB), averaged over two seeds."""
    n = 2000
    xs = jnp.asarray(np.stack([shaped_noise(s, n, 60.0) for s in (1, 2)]))
    ys = jax.jit(jax.vmap(lambda x: plant.simulate(DSS, x)))(xs)
    hyper = {"log_mu_n": jnp.log(jnp.array([0.05, 0.2])), "leakage": jnp.array(2e-4)}  # μ·leakage ≲ 4e-4

    def f(h):  # both metrics from one run per seed, averaged over the seeds
        def one(x, y):
            _, e = tune.id_run(h, x, y, 40, chunk=512)
            return jnp.stack([tune.error_power_ratio(e, y, m, 500) for m in tune.METRICS])

        r = jax.vmap(one)(xs, ys)  # (seeds, metrics, 2)
        return jnp.stack([tune.combine(r[:, i]) for i in range(2)])

    jac, fd = flat_jacobian(f, hyper), central_fd(f, hyper)
    assert np.all(np.abs(jac) > 1e-3)  # every entry matters
    np.testing.assert_allclose(jac, fd, rtol=1e-5, atol=1e-8)


def test_control_gradients_match_central_differences(control_data):
    """FxLMS with power normalisation, leakage and a mixed reference: d/d(log μ_n per path,
    leakage, log power floor, reference weights) of both metrics, mean over two seeds,
    through the checkpointed scan."""
    desired, models = control_data
    hyper = {"log_mu_n": jnp.log(jnp.array([0.005, 0.1])), "leakage": jnp.array(0.3),
             "reference": jnp.array([0.3, 1.0]), "log_power_floor": jnp.log(jnp.array(0.3))}
    def f(h):  # both metrics from one run per seed, averaged over the seeds
        def one(d):
            e, d_del, _, _ = tune.control_run(h, d, DSS, models, n_taps=32, delay=10, fs=FS, chunk=256)
            return jnp.stack([tune.error_power_ratio(e, d_del, m, 1000) for m in tune.METRICS])

        r = jax.vmap(one)(desired)
        return jnp.stack([tune.combine(r[:, i]) for i in range(2)])

    jac, fd = flat_jacobian(f, hyper), central_fd(f, hyper)
    assert np.all(np.abs(jac) > 1e-3)
    np.testing.assert_allclose(jac, fd, rtol=1e-5, atol=1e-8)


def test_plant_parameter_gradient_matches_fd_and_vanishes_along_the_scale(control_data):
    """simulate → LMS identification → FxLMS control on the plant with these parameters:
    the gradient w.r.t. the five log-parameters matches central differences, and its sum
    (the derivative along a common scale, which leaves the plant unchanged) is ~0."""
    desired, _ = control_data
    x = jnp.asarray(shaped_noise(3, 1500, 60.0))
    f = partial(tune.chain_metric, id_hyper={"log_mu_n": jnp.log(jnp.array([0.2, 0.2]))},
                control_hyper={"log_mu_n": jnp.log(jnp.array([0.005, 0.1]))}, x_id=x, desired=desired[0, :1500],
                fs=FS, id_taps=32, n_taps=32, delay=10, window=500, chunk=500)
    theta = jnp.log(jnp.array([TRUE.m_s, TRUE.m_u, TRUE.k_s, TRUE.k_u, TRUE.c_s]))
    g = np.asarray(jax.jit(jax.grad(f))(theta))
    fd = central_fd(f, theta, rel=1e-6)
    assert np.max(np.abs(g)) > 1e-2
    np.testing.assert_allclose(g, fd, rtol=1e-4, atol=1e-6 * np.max(np.abs(g)))
    assert abs(g.sum()) < 1e-7 * np.max(np.abs(g))


def test_rejected_step_is_not_propagated_synthetic():
    """loss = (θ−1)² for θ < 2, NaN beyond. Adam's first step is ±lr: from 0 with lr 5 the
    proposal 5 is NaN → rejected (θ, loss kept; lr → 2.5); 2.5 → rejected (lr → 1.25);
    1.25 → accepted."""
    loss = lambda th: jnp.where(th[0] < 2.0, (th[0] - 1.0) ** 2, jnp.nan)
    res = tune.multistart_adam(loss, jnp.zeros((1, 1)), iterations=3, learning_rate=5.0, diverged_above=None)
    np.testing.assert_array_equal(res.accepted[:, 0], [False, False, True])
    np.testing.assert_allclose(res.history[:, 0], [1.0, 1.0, 1.0, 0.0625], rtol=1e-6)
    np.testing.assert_allclose(res.learning_rate, [1.25])
    np.testing.assert_allclose(res.theta, [[1.25]], rtol=1e-6)


def test_multistart_adam_improves_a_small_fxlms_problem_and_rejects_divergence(control_data):
    """Tune log μ_n of a 32-tap FxLMS from two slow starts at once. The first Adam step
    (×e^6 in μ) lands in divergence (> 0 dB) and is rejected with the learning rate halved;
    the tuned metric ends well below both starts."""
    desired, models = control_data
    kw = {"dss": DSS, "models": models, "n_taps": 32, "delay": 10, "fs": FS, "window": 1000}

    def loss(theta, d):
        return tune.control_metric({"log_mu_n": theta}, d, **kw)

    mu0 = np.array([[0.00015, 0.003], [0.00005, 0.001]])  # [sprung, unsprung] μ_n per start
    res = tune.multistart_adam(loss, jnp.log(jnp.asarray(mu0)), args=(desired,), iterations=10, learning_rate=6.0)
    assert np.all(np.isfinite(res.history))
    assert not res.accepted[0].any()  # the diverging first step, for both starts
    np.testing.assert_array_equal(res.history[1], res.history[0])  # not propagated
    assert res.accepted[1:].any(axis=0).all()
    assert np.all(res.history[1:] < 0.0)  # never entered divergence
    assert np.all(res.loss < res.start_loss - 2.0)  # at least 2 dB better than each start
    # and the tuned steps beat the starts when re-evaluated independently
    for k in range(2):
        assert float(loss(jnp.asarray(res.theta[k]), desired)) == pytest.approx(res.loss[k], abs=1e-9)


SWEEP_YAML = """
name: tune-test
stage: control
fs: 1000.0
precision: float64
duration_s: 1.0
plant: {preset: thesis, method: tustin}
id: {n_taps: 48, mu_normalized: 0.2, duration_s: 1.0}
control: {n_taps: 32, delay: 10, mu_normalized: 0.01, mu_ratio_sprung: 0.05}
metric: {name: rms_error_pct_max, aggregate: mean_over_seeds}
engine: {final_window: 500}
output: {dir: OUT, plots: false}
parameters:
  seed: {values: [0, 1]}
  control.mu_normalized: {values: [0.003, 0.01]}
"""


def test_cli_tune_starts_from_the_grid_best_and_beats_it_on_the_same_data(tmp_path, capsys):
    """A 2 × 2 sweep (qcar_jax.sweep) picks its best; ``qcar tune --start best.yaml`` re-evaluates
    it on the sweep's own data — its mean-over-seeds rms_error_pct_max equals the sweep's
    selection value — and the tuned settings beat it; best.yaml validates; bad keys exit 2."""
    import json

    import yaml

    from qcar_jax.spec import rig_settings as settings
    from qcar_jax.cli import main
    from qcar_jax.sweep import load_sweep, run_sweep, write_outputs

    grid = tmp_path / "grid"
    text = SWEEP_YAML.replace("OUT", str(grid))
    (tmp_path / "sweep.yaml").write_text(text)
    write_outputs(run_sweep(load_sweep(str(tmp_path / "sweep.yaml"))), str(grid), plots=False, log=lambda *a: None)
    selection = json.loads((grid / "summary.json").read_text())["selection"]["value"]

    tune_file = {"sweep": "sweep.yaml",  # the form {sweep: FILE, tune: {...}}; start = output.dir/best.yaml
                 "tune": {"starts": 2, "iterations": 3, "learning_rate": 0.5, "start": "sweep"}}
    (tmp_path / "tune.yaml").write_text(yaml.safe_dump(tune_file))
    out = tmp_path / "tuned"
    assert main(["tune", str(tmp_path / "tune.yaml"), "--out", str(out), "--quiet"]) == 0
    rec = json.loads((out / "tune.json").read_text())
    start_ev, tuned_ev = rec["start_evaluation"], rec["tuned_evaluation"]
    assert start_ev["rms_error_pct_max"] == pytest.approx(selection, rel=1e-6)  # same data as the grid
    assert tuned_ev["rms_error_pct_max"] < start_ev["rms_error_pct_max"] - 1.0
    assert rec["loss_db"][rec["best_start"]] < rec["start_loss_db"][0]
    best = settings.load(out / "best.yaml")
    assert best["control"]["n_taps"] == 32 and best["metrics"]["tune_metric_db"] < best["metrics"]["tune_start_metric_db"]
    assert settings.load_models(out / "best_models.npz").shape == (2, 48)
    md = (out / "comparison.md").read_text()
    assert "grid best" in md and "| tuned |" in md
    assert (out / "tune_metric.png").read_bytes()[:4] == b"\x89PNG"

    doc = yaml.safe_load(text)  # the other form: a sweep file with a tune: section
    doc["tune"] = {"parms": ["control.mu_normalized"]}
    (tmp_path / "bad.yaml").write_text(yaml.safe_dump(doc))
    assert main(["tune", str(tmp_path / "bad.yaml"), "--out", str(tmp_path / "x")]) == 2
    assert f"{tmp_path / 'bad.yaml'}: tune.parms: unknown key (did you mean 'params'?)" in capsys.readouterr().err
    doc["tune"] = {"params": ["control.n_taps"]}
    (tmp_path / "bad.yaml").write_text(yaml.safe_dump(doc))
    assert main(["tune", str(tmp_path / "bad.yaml"), "--out", str(tmp_path / "x")]) == 2
    assert f"{tmp_path / 'bad.yaml'}: tune.params[0]: 'control.n_taps' cannot be tuned" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


def test_tune_start_point_keeps_the_raw_step_ratio(tmp_path):
    """``control.mu_ratio_sprung_raw`` (μ_sprung = ratio · μ_unsprung, raw) reaches tune's start
    point by the sweep's rule: the start evaluation equals the sweep's selection on the same data."""
    import json

    import yaml

    from qcar_jax.cli import main
    from qcar_jax.sweep import load_sweep, run_sweep, write_outputs

    grid = tmp_path / "grid"
    text = SWEEP_YAML.replace("OUT", str(grid)).replace("mu_ratio_sprung: 0.05", "mu_ratio_sprung_raw: 2.0")
    (tmp_path / "sweep.yaml").write_text(text)
    write_outputs(run_sweep(load_sweep(str(tmp_path / "sweep.yaml"))), str(grid), plots=False, log=lambda *a: None)
    selection = json.loads((grid / "summary.json").read_text())["selection"]["value"]
    (tmp_path / "tune.yaml").write_text(yaml.safe_dump(
        {"sweep": "sweep.yaml", "tune": {"starts": 1, "iterations": 1, "start": "sweep"}}))
    assert main(["tune", str(tmp_path / "tune.yaml"), "--out", str(tmp_path / "tuned"), "--quiet"]) == 0
    rec = json.loads((tmp_path / "tuned" / "tune.json").read_text())
    # tune shares one μ_n pair over the seeds (from their mean powers) where the sweep converts per
    # seed: equal to 0.5 % (ignoring the ratio, as before, the sprung step was ~20x too large)
    assert rec["start_evaluation"]["rms_error_pct_max"] == pytest.approx(selection, rel=5e-3)


def test_raw_step_ratio_reaches_every_use_of_the_start_point(tmp_path):
    """``control.mu_ratio_sprung_raw: 10`` (μ_sprung = 10 · μ_unsprung, raw) is applied with the
    problem's powers wherever tune needs μ_n per path: θ, the hyperparameters of an evaluation,
    and best.yaml (the fourth copy of the rule ignored it: sprung = 0.05 · μ_n instead)."""
    import copy

    import yaml

    from qcar_jax.sweep import parse_sweep
    from qcar_jax.spec.tune import parse_tune
    from qcar_jax.tune.command import Problem, rig_settings

    text = SWEEP_YAML.replace("OUT", str(tmp_path)).replace("mu_ratio_sprung: 0.05", "mu_ratio_sprung_raw: 10.0")
    sweep = parse_sweep(yaml.safe_load(text))
    prob = Problem(sweep, copy.deepcopy(sweep.config), parse_tune({"params": ["control.reference"]}, "control"), jnp.float64)
    # by hand: P_f,i = mean over seeds of mean((P̂_i * d_unsprung)^2); μ_u = 0.01 / (32 P_f,u); μ_n,s = 10 μ_u · 32 P_f,s
    n = prob.desired.shape[1]
    pf = np.mean([[np.mean(np.convolve(d[:, 1], m[i])[:n] ** 2) for i in range(2)]
                  for d, m in zip(prob.desired, prob.models)], axis=0)
    want = [10.0 * 0.01 / (32 * pf[1]) * 32 * pf[0], 0.01]
    np.testing.assert_allclose(np.exp(np.asarray(prob.hyper(None)["log_mu_n"])), want, rtol=1e-9)
    assert want[0] / want[1] > 0.1  # far from the 0.05 of the ignored rule
    ev = prob.evaluate(prob.cfg)
    best = rig_settings(sweep, prob.cfg, ev, 0.0, 0.0, prob.step("control", prob.cfg["control"]))
    np.testing.assert_allclose(best.control.step.values, want, rtol=1e-9)
    assert best.to_rig()["control"]["mu_normalized"] == {"sprung": best.control.step.sprung, "unsprung": 0.01}
