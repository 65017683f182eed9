"""control.init in sweeps: a warm-started row equals an individual fxlms.control(w0=...) run
whose W₀ is the least-squares controller on the row's identified models (path weights: its raw
steps), zeros rows are unchanged (and still use the fast kernels), init: file reads an .npz,
best_controller.npz / best.yaml's control.init are written, bad input names the key."""

import copy

import jax.numpy as jnp
import numpy as np
import pytest

from qcar_jax import fxlms, metrics
from qcar_jax.spec import rig_settings as settings
from qcar_jax.common import warmstart
from qcar_jax.sweep.config import SweepError, parse_sweep
from qcar_jax.sweep.engine import run_sweep
from qcar_jax.sweep.outputs import write_outputs
from qcar_jax.sweep import signals_np

FS = 1000.0
FINAL = 800

RAW = {
    "name": "warm", "stage": "control", "precision": "float64", "duration_s": 2.0,
    "id": {"n_taps": 100, "mu_normalized": 0.3, "duration_s": 4.0},
    "control": {"n_taps": 64, "delay": 20, "mu_normalized": 0.1, "mu_ratio_sprung": 0.3},
    "engine": {"final_window": FINAL, "kernel": "fast", "block": 16, "convergence_window_s": 0.5},
    "output": {"plots": False},
    "parameters": {
        "control.init": {"values": ["zeros", "wiener"]},
        "control.n_taps": {"values": [48, 64]},
        "control.power_normalization": {"values": [None, {"floor_ratio": 1.0}]},
    },
}


@pytest.fixture(scope="module")
def warm():
    s = parse_sweep(copy.deepcopy(RAW))
    return s, run_sweep(s)


def _individual(stage, i, w0):
    """Row i alone with fxlms.control from ``w0``, scored by qcar_jax.metrics."""
    s, job = stage.sweep, stage.jobs[i]
    sig = stage.signals(job.group)
    mu, _ = job.steps(sig["f_power"], sig["desired_power"])
    pn = s.value(i, "control.power_normalization")
    pn = None if pn is None else {k: v for k, v in pn.items() if v is not None}
    res = fxlms.control(jnp.asarray(sig["desired"]), signals_np.state_space(sig["mats"], FS), jnp.asarray(sig["models"]),
                        job.n_taps, job.delay, jnp.asarray(mu), power_normalization=pn,
                        w0=None if w0 is None else jnp.asarray(w0))
    d_del = res.error + res.response
    return np.asarray(metrics.rms_error_pct(res.error, d_del, FINAL)), mu, sig


def _row(r, i, m="rms_error_pct"):
    return np.array([r.rows[f"{m}_sprung"][i], r.rows[f"{m}_unsprung"][i]])


def test_wiener_rows_equal_individual_runs_from_the_least_squares_controller(warm):
    s, r = warm
    n_checked = 0
    for i in range(len(s)):
        if s.value(i, "control.init") != "wiener":
            continue
        job = r.stage.jobs[i]
        sig = r.stage.signals(job.group)
        mu, _ = job.steps(sig["f_power"], sig["desired_power"])
        c = np.asarray(mu, float)
        if s.value(i, "control.power_normalization") is not None:
            c = c / np.mean(sig["desired"] ** 2, axis=0)
        w0 = warmstart.wiener_controller(sig["models"], sig["desired"], job.n_taps, job.delay, path_weights=c)
        ref, _, _ = _individual(r.stage, i, w0)
        np.testing.assert_allclose(_row(r, i), ref, rtol=1e-9, err_msg=f"row {i}")
        # the least-squares start is better than zeros over a 2 s run
        twin = next(k for k in range(len(s)) if s.value(k, "control.init") == "zeros"
                    and s.value(k, "control.n_taps") == job.n_taps
                    and s.value(k, "control.power_normalization") == s.value(i, "control.power_normalization"))
        assert np.all(_row(r, i) < 0.9 * _row(r, twin)), (i, _row(r, i), _row(r, twin))
        n_checked += 1
    assert n_checked == 4


def test_zeros_rows_unchanged_and_on_the_fast_kernels(warm):
    s, r = warm
    kernels = {c["kernel"] for c in r.chunks}
    assert kernels == {"fast", "scan"}  # zeros rows eligible, warm-started ones fall back to the scan
    raw = copy.deepcopy(RAW)
    del raw["parameters"]["control.init"]
    plain = run_sweep(parse_sweep(raw))
    zeros = [i for i in range(len(s)) if s.value(i, "control.init") == "zeros"]
    for k, i in enumerate(zeros):
        np.testing.assert_allclose(_row(r, i), _row(plain, k), rtol=1e-12, err_msg=f"row {i}")
        ref, _, _ = _individual(r.stage, i, None)
        np.testing.assert_allclose(_row(r, i), ref, rtol=1e-9, err_msg=f"row {i}")


def test_init_file_row_equals_a_run_from_the_files_weights(tmp_path):
    w = 1e-3 * np.random.default_rng(3).standard_normal(48)
    settings.dump_controller(tmp_path / "w.npz", w)
    raw = copy.deepcopy(RAW)
    raw["parameters"] = {}
    raw["control"].update(n_taps=48, init="file", init_file="w.npz")
    s = parse_sweep(raw, base_dir=str(tmp_path))  # a relative init_file resolves from the sweep's folder
    assert s.value(0, "control.init_file") == str(tmp_path / "w.npz")
    r = run_sweep(s)
    ref, _, _ = _individual(r.stage, 0, w)
    np.testing.assert_allclose(_row(r, 0), ref, rtol=1e-9)


def test_outputs_best_controller_and_init_in_best_yaml(warm, tmp_path):
    s, r = warm
    write_outputs(r, str(tmp_path), plots=False, log=lambda *a: None)
    best = settings.load(tmp_path / "best.yaml")
    i = next(k for k in range(len(s)) if r.stage.rig_settings(k, r.stage.trace(k)).control.n_taps == best["control"]["n_taps"]
             and s.value(k, "control.init") == best["control"]["init"]
             and (s.value(k, "control.power_normalization") is None) == (best["control"]["power_normalization"] is None))
    assert best["control"]["init"] in ("zeros", "wiener") and best["control"]["init_file"] is None
    w = settings.load_controller(tmp_path / "best_controller.npz", best["control"]["n_taps"])
    np.testing.assert_allclose(w, r.stage.trace(i)["weights"], rtol=1e-12)
    assert np.any(w != 0)


@pytest.mark.parametrize("control, where", [
    ({"init": "warm"}, "control.init"),
    ({"init": "file"}, "control.init_file"),
    ({"init": "wiener", "init_file": "x.npz"}, "control.init_file"),
])
def test_bad_init_names_the_key(control, where, tmp_path):
    raw = copy.deepcopy(RAW)
    raw["parameters"] = {}
    if "init_file" in control:
        settings.dump_controller(tmp_path / "x.npz", np.zeros(64))
        control = {**control, "init_file": str(tmp_path / "x.npz")}
    raw["control"].update(control)
    with pytest.raises(SweepError) as ei:
        parse_sweep(raw)
    assert str(ei.value).split(":")[0].split(" / ")[0] == where and "\n" not in str(ei.value)


def test_init_file_of_the_wrong_length_names_both_keys(tmp_path):
    settings.dump_controller(tmp_path / "x.npz", np.zeros(10))
    raw = copy.deepcopy(RAW)
    raw["parameters"] = {}
    raw["control"].update(init="file", init_file=str(tmp_path / "x.npz"))
    with pytest.raises(SweepError, match=r"^control\.init_file / control\.n_taps: the controller in .* has 10 taps"):
        parse_sweep(raw)


def test_rig_like_plant_rows_start_from_the_least_squares_controller():
    """plant.effects (RigControlStage): a wiener row equals sim.loop.control_on_rig from
    W₀ = the least-squares controller on the models identified on the rig-like plant."""
    from qcar_jax.sim.loop import control_on_rig
    from qcar_jax.sweep.effects_stage import STREAM_CONTROL_NOISE, _key, _rig_of

    raw = {"name": "warm-rig", "stage": "control", "precision": "float64", "duration_s": 2.0,
           "id": {"n_taps": 60, "mu_normalized": 0.3, "duration_s": 3.0},
           "control": {"n_taps": 40, "delay": 12, "mu_normalized": 0.05, "mu_ratio_sprung": 0.3},
           "plant": {"effects": {"preset": "rig-like"}},
           "engine": {"final_window": FINAL, "convergence_window_s": 0.5}, "output": {"plots": False},
           "parameters": {"control.init": {"values": ["zeros", "wiener"]}}}
    s = parse_sweep(raw)
    r = run_sweep(s)
    st = r.stage
    assert type(st).__name__ == "RigControlStage"
    job = st.jobs[1]
    sig = st.signals(job.group)
    mu, _ = job.steps(sig["f_power"], sig["desired_power"])
    w0 = warmstart.wiener_controller(sig["models"], sig["desired"], job.n_taps, job.delay, path_weights=np.asarray(mu))
    pp, eff = _rig_of(s.value(1, "plant"))
    res = control_on_rig(jnp.asarray(sig["desired"]), pp, eff, jnp.asarray(sig["models"]), job.n_taps, job.delay, jnp.asarray(mu),
                         fs=FS, w0=jnp.asarray(w0), key=_key(s.value(1, "seed"), STREAM_CONTROL_NOISE))
    d = sig["desired"]
    dd = np.concatenate([np.zeros((job.delay, 2)), d[: d.shape[0] - job.delay]])
    want = np.asarray(metrics.rms_error_pct(res.error, jnp.asarray(dd), FINAL))
    np.testing.assert_allclose(_row(r, 1), want, rtol=1e-9)
    assert np.all(np.abs(_row(r, 1) - _row(r, 0)) > 1.0)  # the start mattered (2 s on 60-tap models: no ranking)
