"""Sweep → rig end to end: a small sweep's ``best.yaml`` runs on ``qcar rig --backend sim
--fast`` without a fault, and the rig's final RMS errors match the sweep's.

The sweep is the quickstart's selection (prewhitened FxLMS, 1000 taps, delay 400, reference
[1.0, 0.2], μ_n 0.1) shortened to 30 s of control. Its converged error swings ±10 dB on the
watchdog's 0.2 s window; the watchdog used to take the running minimum of that same fast
ratio as its baseline and faulted (divergence, 26.6 s into control) on a run that the sweep's
own JAX engine reproduces to 1e-13 and that goes on converging. The baseline is now the
minimum of the 2 s average (``RigOptions.watch_min_tau_s``); the old baseline
(``watch_min_tau_s = watch_tau_s``) still faults on the same run, checked below.
"""

import json

import numpy as np
import pytest
import yaml

from qcar_jax import cli
from qcar_jax.spec import rig_settings
from qcar_jax.rig import backends
from qcar_jax.common import plant_numpy
from qcar_jax.rig.log import read_log
from qcar_jax.rig.runner import RigOptions, Runner

FS = 1000.0
CONTROL_S = 30
SWEEP = {
    "name": "sweep_to_rig",
    "stage": "control",
    "plant": {"preset": "thesis"},
    "fs": FS,
    "duration_s": CONTROL_S,
    "id": {"excitation": {"filters": [{"order": 4, "cutoff_hz": 60}], "rms": 0.05}, "n_taps": 300,
           "mu_normalized": 0.6, "duration_s": 10},
    "control": {"desired": {"filters": [{"order": 4, "cutoff_hz": 50}], "rms": 0.05, "plant_method": "zoh"},
                "variant": "prewhitened", "n_taps": 1000, "delay": 400, "mu_ratio_sprung": 1.0,
                "reference": [1.0, 0.2]},
    "parameters": {"control.mu_normalized": {"values": [0.1]}},
    "metric": {"name": "rms_error_pct_max", "goal": "minimize", "aggregate": "max_over_seeds"},
}
# rig RMS error / sweep RMS error over the final 10 s, per path (measured 1.03 and 1.03: the
# rig plays another realisation of the desired signal and identifies its own models)
FACTOR = 1.5


@pytest.fixture(scope="module")
def sweep_and_rig(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("sweep_to_rig")
    spec = tmp / "sweep.yaml"
    spec.write_text(yaml.safe_dump(SWEEP))
    out = tmp / "sweep"
    assert cli.main(["sweep", str(spec), "--out", str(out), "--quiet", "--no-plots"]) == 0
    rig = tmp / "rig"
    rc = cli.main(["rig", "--settings", str(out / "best.yaml"), "--backend", "sim", "--fast",
                   "--duration", str(CONTROL_S), "--log", str(rig), "--quiet"])
    return out, rig, rc


def test_best_yaml_runs_on_the_rig_without_a_fault(sweep_and_rig):
    _, rig, rc = sweep_and_rig
    summ = json.loads((rig / "summary.json").read_text())
    assert summ["faults"] == []
    assert rc == 0 and summ["stop_reason"] == "completed"
    assert summ["metrics"]["control"]["samples"] == CONTROL_S * FS


def test_rig_rms_errors_within_a_factor_of_the_sweeps(sweep_and_rig):
    out, rig, _ = sweep_and_rig
    best = rig_settings.load(str(out / "best.yaml"))
    summ = json.loads((rig / "summary.json").read_text())
    for path in ("sprung", "unsprung"):
        swept = best["metrics"][f"rms_error_pct_{path}"]
        ours = summ["metrics"]["control"][f"rms_error_pct_{path}"]
        assert 0 < swept < 10  # the sweep's selection converged
        assert swept / FACTOR <= ours <= swept * FACTOR, (path, ours, swept)


def test_fast_window_baseline_faults_on_the_same_run(sweep_and_rig, tmp_path):
    """The old watchdog (baseline = minimum of the 0.2 s ratio itself) on the same settings,
    models and desired signal: a divergence fault although the error is not growing."""
    out, rig, _ = sweep_and_rig
    s = rig_settings.load(str(out / "best.yaml"))
    models = np.load(rig / "models.npz")["models"]
    des = plant_numpy.simulated_desired(int(CONTROL_S * FS), FS, np.random.default_rng(1), rms=s["identification"]["excitation"]["rms"])
    be = backends.SimBackend(plant_numpy.LinearQuarterCar(FS, seed=2), FS, "fast")
    o = RigOptions()
    r = Runner(s, be, des, RigOptions(watch_min_tau_s=o.watch_tau_s), models=models, log_path=tmp_path / "rig.log")
    summ = r.run()
    assert [f["reason"] for f in summ["faults"]] == ["divergence"]
    start = r.plan.n_idle + r.plan.n_hold
    fault_seq = summ["faults"][0]["seq"]
    assert 20 * FS < fault_seq - start < CONTROL_S * FS
    # a false alarm: the error was still falling (sprung RMS error re the desired, first 5 s
    # of control after the ramp vs the 5 s before the fault)
    log = read_log(tmp_path / "rig.log")
    seq, e, d = log.column("seq"), log.column("error_sprung_g"), log.column("target_sprung_g")

    def rel(lo, hi):
        m = (seq >= lo) & (seq < hi)
        return np.sqrt(np.mean(e[m] ** 2) / np.mean(d[m] ** 2))

    early = rel(start + 1000, start + 6000)
    late = rel(fault_seq - 5000, fault_seq)
    assert late < 0.5 * early, (early, late)


def test_best_yaml_is_checked_and_says_what_it_cannot_carry(tmp_path):
    """best.yaml comes only from RigSettings (checked): a selection the rig cannot run is an error
    naming best.yaml and the key, with no run directory written (it used to be written unchecked);
    what the schema cannot carry is in summary.json's notes (they used to be dropped)."""
    from qcar_jax.sweep import parse_sweep, run_sweep, write_outputs

    base = {"name": "best_checked", "stage": "id", "plant": {"preset": "thesis"}, "fs": FS,
            "id": {"excitation": {"filters": [{"order": 4, "cutoff_hz": 60}], "rms": 0.05}, "n_taps": 32,
                   "mu_normalized": 0.3, "duration_s": 1.0, "validation_s": 0.5},
            "control": {"mu_normalized": 0.1, "mu_ratio_sprung_raw": 2.0},
            "metric": {"name": "validation_rms_error_pct_max", "goal": "minimize"}}
    out = tmp_path / "ok"
    write_outputs(run_sweep(parse_sweep(base)), str(out), plots=False, log=lambda *a: None)
    notes = json.loads((out / "summary.json").read_text())["notes"]
    assert any(n.startswith("control.mu_ratio_sprung_raw needs the filtered-reference powers") for n in notes), notes
    best = rig_settings.load(str(out / "best.yaml"))
    assert best["control"]["mu_normalized"] == {"sprung": pytest.approx(0.005), "unsprung": 0.1}

    bad = dict(base, id={**base["id"], "excitation": {"filters": [{"order": 18, "cutoff_hz": 60}], "rms": 0.05}})
    result = run_sweep(parse_sweep(bad))  # a sweep allows order 18, the rig at most 16
    with pytest.raises(ValueError, match=r"^best\.yaml: .*identification\.excitation\.filters\[0\]\.order: must be an integer >= 1 and <= 16"):
        write_outputs(result, str(tmp_path / "bad"), plots=False, log=lambda *a: None)
    assert not (tmp_path / "bad").exists() or not any((tmp_path / "bad").iterdir())
