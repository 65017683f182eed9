"""``qcar sweep`` end to end: a tiny sweep through the CLI, its run directory, bad input
(exit 2, nothing written), interrupted writes (no truncated file), float32 vs float64."""

import csv
import json
import os

import numpy as np
import pytest
import yaml

from qcar_jax import cli
from qcar_jax.spec import rig_settings

TINY = {
    "name": "tiny",
    "stage": "control",
    "duration_s": 2.5,
    "id": {"n_taps": 20, "mu_normalized": 0.3, "duration_s": 1.5},
    "control": {"n_taps": 20, "delay": 5, "mu_normalized": 0.1, "mu_ratio_sprung": 0.2},
    "engine": {"final_window": 800, "kernel": "scan"},
    "output": {"keep_best": 1, "detail_s": 0.5},
    "parameters": {
        "control.mu_normalized": {"values": [0.05, 0.3, 60.0]},
        "seed": {"values": [0, 1]},
    },
    "baseline": {"label": "thesis-like", "settings": {"control.mu_normalized": 0.1, "control.delay": 4,
                                                      "control.mu_ratio_sprung": None, "control.mu_ratio_sprung_raw": 2.0}},
}


def _csv(path):
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def write(tmp_path, obj, name="s.yaml"):
    p = tmp_path / name
    p.write_text(yaml.safe_dump(obj))
    return str(p)


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("sweep")
    out = tmp / "run"
    rc = cli.main(["sweep", write(tmp, TINY), "--out", str(out), "--quiet"])
    return rc, out


def test_end_to_end_run_directory(tiny_run):
    rc, out = tiny_run
    assert rc == 0
    files = set(os.listdir(out))
    assert {"results.csv", "summary.json", "best.yaml", "best_models.npz", "learning_curves.png", "detail.png",
            "metric_control.mu_normalized.png"} <= files
    assert not [f for f in files if f.endswith(".tmp")]
    rows = _csv(out / "results.csv")
    assert len(rows) == 3 * 2 + 2  # grid + one baseline row per seed
    cols = rows[0].keys()
    for c in ["control.mu_normalized", "seed", "baseline", "mu_sprung", "mu_normalized_unsprung", "diverged"] + [
        f"{m}_{p}" for m in ("rms_error_pct", "db_reduction", "convergence_time_s", "wiener_rms_error_pct", "wiener_ratio")
        for p in ("sprung", "unsprung")
    ]:
        assert c in cols, c
    # the huge step diverged in both seeds: rows flagged, the sweep went on, never selected
    assert [r["diverged"] for r in rows if r["control.mu_normalized"] == "60"] == ["true", "true"]
    grid, base = [r for r in rows if r["baseline"] == "false"], [r for r in rows if r["baseline"] == "true"]
    assert all(float(r["mu_normalized_sprung"]) == pytest.approx(0.2 * float(r["mu_normalized_unsprung"])) for r in grid)
    # the baseline's raw ratio: mu_sprung = 2 mu_unsprung, i.e. a normalised ratio of 2 P_f,sprung / P_f,unsprung
    for r in base:
        assert float(r["mu_sprung"]) == pytest.approx(2.0 * float(r["mu_unsprung"]), rel=1e-6)
        pf = float(r["filtered_reference_power_sprung"]) / float(r["filtered_reference_power_unsprung"])
        assert float(r["mu_normalized_sprung"]) / float(r["mu_normalized_unsprung"]) == pytest.approx(2 * pf, rel=1e-5)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["selected"]["settings"]["control.mu_normalized"] != 60.0
    assert summary["baseline"]["label"] == "thesis-like" and len(summary["baseline"]["rows"]) == 2
    assert summary["grid"]["n_configurations"] == 8 and summary["timings"]["total_s"] > 0
    # best.yaml is valid rig settings, with the selected settings and the models beside it
    best = rig_settings.load(out / "best.yaml")
    full = summary["selected"]["settings_full"]["control"]
    assert best["control"]["n_taps"] == 20 and best["control"]["delay"] == full["delay"]
    assert best["control"]["mu_normalized"]["unsprung"] == pytest.approx(full["mu_normalized"])
    assert best["provenance"]["sweep"] == "tiny" and len(best["provenance"]["sweep_sha256"]) == 64
    assert best["tuned_at"]["filtered_reference_power"]["unsprung"] > 0
    models = rig_settings.load_models(out / "best_models.npz", best["identification"]["n_taps"])
    assert models.shape == (2, 20) and np.all(np.isfinite(models))
    sel = int(summary["selected"]["row"])
    assert float(rows[sel]["rms_error_pct_unsprung"]) == pytest.approx(best["metrics"]["rms_error_pct_unsprung"], rel=1e-6)


def test_float32_agrees_with_float64(tiny_run, tmp_path):
    _, out = tiny_run
    rc = cli.main(["sweep", write(tmp_path, TINY), "--out", str(tmp_path / "r64"), "--quiet", "--precision", "float64", "--no-plots"])
    assert rc == 0
    r32 = _csv(out / "results.csv")
    r64 = _csv(tmp_path / "r64" / "results.csv")
    for a, b in zip(r32, r64):
        if a["diverged"] == "false":
            for m in ("rms_error_pct_sprung", "rms_error_pct_unsprung", "db_reduction_unsprung"):
                assert float(a[m]) == pytest.approx(float(b[m]), rel=1e-3), m


@pytest.mark.parametrize(
    "mod, argv, words",
    [
        (lambda r: r["control"].update(dealy=3), [], "control.dealy: unknown key (did you mean 'delay'?)"),
        (lambda r: r["parameters"].update({"control.n_taps": {"values": [20, 5000]}}), [], 'parameters["control.n_taps"]: n_taps longer'),
        (lambda r: r["control"].update(desired={"file": "nope.npy"}), [], "control.desired.file: file not found"),
        (lambda r: r["parameters"].update({"control.delay": {"values": [5, 25]}}), [], "no FIR of that length"),
        (None, ["--max-configs", "3"], "more than --max-configs 3"),
        (None, ["--max-memory", "lots"], "--max-memory"),
    ],
)
def test_bad_input_exit_2_and_nothing_written(tmp_path, capsys, mod, argv, words):
    raw = json.loads(json.dumps(TINY))
    if mod:
        mod(raw)
    out = tmp_path / "run"
    path = write(tmp_path, raw)
    assert cli.main(["sweep", path, "--out", str(out), "--quiet"] + argv) == 2
    err = capsys.readouterr().err
    assert words in err, err
    assert not out.exists()


def test_memory_budget_too_small_is_bad_input_before_any_output(tmp_path, capsys):
    out = tmp_path / "run"
    assert cli.main(["sweep", write(tmp_path, TINY), "--out", str(out), "--quiet", "--max-memory", "10kB"]) == 2
    assert "is too small" in capsys.readouterr().err
    assert not out.exists()


def test_interrupted_sweep_leaves_no_truncated_file(tiny_run, tmp_path, monkeypatch):
    """Kill the writer at the rename of the 2nd file: the files are staged and swapped in
    together, so nothing of the interrupted run (and no temp file or staging folder) is left."""
    from qcar_jax.sweep import outputs
    from qcar_jax.sweep.config import load_sweep
    from qcar_jax.sweep.engine import run_sweep

    raw = json.loads(json.dumps(TINY))
    raw["parameters"]["control.mu_normalized"] = {"values": [0.05]}
    raw.pop("baseline")
    s = load_sweep(write(tmp_path, raw))
    result = run_sweep(s)
    real_replace = os.replace
    calls = []

    def dying_replace(src, dst):
        calls.append(dst)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real_replace(src, dst)

    monkeypatch.setattr(os, "replace", dying_replace)
    out = tmp_path / "out"
    with pytest.raises(KeyboardInterrupt):
        outputs.write_outputs(result, str(out), plots=False)
    monkeypatch.setattr(os, "replace", real_replace)
    left = sorted(os.listdir(out))
    assert left == [], left  # no temp file, no staging folder, no half-written set
    assert len(calls) == 2 and calls[0].endswith("results.csv")
