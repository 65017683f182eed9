"""`qcar reproduce` on its --quick configuration (one study for the module): stable keys, files, recorded numbers, bad input."""

import json
import math
import subprocess
import sys

import pytest

from qcar_jax import cli
from qcar_jax.studies import reproduce

STABLE = ("rms_error_pct", "db_reduction", "convergence_time_s")


def test_results_have_the_stable_keys(quick_study):
    cfg, res, _ = quick_study
    for key in ("id", "control", "resonances_hz", "wiener", "thesis", "settings"):
        assert key in res
    for block in (
        res["id"],
        res["control"],
        res["thesis"]["id"],
        res["thesis"]["control"],
        res["wiener"]["id"],
        res["wiener"]["control"],
    ):
        for p in ("sprung", "unsprung"):
            assert set(STABLE) <= set(block[p])
    for block in (res["control"], res["thesis"]["control"], res["wiener"]["control"]):
        assert len(block["inverse_band_hz"]) == 2
    assert set(res["resonances_hz"]) == {"sprung", "unsprung"}
    for p in ("sprung", "unsprung"):
        for v in (
            res["id"][p]["rms_error_pct"],
            res["control"][p]["rms_error_pct"],
            res["wiener"]["id"][p]["rms_error_pct"],
        ):
            assert v is not None and math.isfinite(v) and v > 0
        # the fixed-filter floor is not beaten by the frozen ID model or the controller
        assert res["id"][p]["frozen_model_rms_error_pct"] >= res["wiener"]["id"][p][
            "rms_error_pct"
        ] * (1 - 1e-9)
        assert res["control"][p]["rms_error_pct"] >= res["wiener"]["control"][p]["rms_error_pct"]
    assert res["settings"]["control_taps"] == cfg.control_taps
    assert res["control"]["mu_normalized"]["unsprung"] in cfg.control_mu_grid
    # raw ratio 2:1 between paths is kept (thesis), the normalised ratio is reported
    assert res["control"]["mu"]["sprung"] == pytest.approx(2 * res["control"]["mu"]["unsprung"])
    ratio = res["evidence"]["control_mu_normalized_ratio_sprung_to_unsprung"]
    assert res["control"]["mu_normalized"]["sprung"] == pytest.approx(ratio * res["control"]["mu_normalized"]["unsprung"])
    json.dumps(res)  # JSON-ready


def test_write_outputs(quick_study, tmp_path):
    _, res, arrays = quick_study
    names = reproduce.write_outputs(tmp_path, res, arrays, quick=True)
    assert {
        "fig_5_06_id_error_sprung.png",
        "fig_5_11_id_frf.png",
        "fig_5_23_inverse_frf.png",
    } <= set(names)
    for n in names:
        assert (tmp_path / n).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert (
        json.loads((tmp_path / "results.json").read_text())["thesis"]["id"]["unsprung"][
            "rms_error_pct"
        ]
        == 2.3
    )
    report = (tmp_path / "report.md").read_text()
    assert "| RMS error % unsprung | 2.3 |" in report and "| RMS error % unsprung | 8.4 |" in report
    assert "quick mode" in report
    assert not list(tmp_path.glob(".*.tmp"))  # no temporary files left


def test_bad_input(tmp_path):
    f = tmp_path / "file"
    f.write_text("x")
    assert cli.main(["reproduce", "--out", str(f), "--quick"]) == 2
    with pytest.raises(ValueError, match="control_taps"):
        reproduce.StudyConfig(control_taps=0).validate()
    with pytest.raises(ValueError, match="id_mu_grid"):
        reproduce.StudyConfig(id_mu_grid=(0.1, -1.0)).validate()
    with pytest.raises(ValueError, match="window"):
        reproduce.StudyConfig(id_duration_s=5.0).validate()


def test_add_arguments_does_not_import_jax():
    """One fresh interpreter for the three commands: each one's import and add_arguments run in
    turn, with the check after each (JAX absent before each, so each is checked on its own)."""
    commands = ["reproduce", "compare", "tune"]
    code = ("import argparse, importlib, sys\n"
            f"for c in {commands!r}:\n"
            "    importlib.import_module('qcar_jax.cli.' + c).add_arguments(argparse.ArgumentParser())\n"
            "    print(c, 'jax' in sys.modules)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split("\n")[:3] == [f"{c} False" for c in commands]


# --------------------------------------------------------------------------- the headline numbers
# `qcar reproduce --quick` recorded on 2026-12-16 (float64, deterministic: seed 0). Tolerances
# are a few % relative, so a regression in the plant, the LMS/FxLMS updates, the validation or
# the metrics fails here; the numbers README/report.md quote for the full study come from the
# same code path with longer runs.
QUICK_RECORDED = {
    ("resonances_hz", "sprung"): (5.1304, 0.005),
    ("resonances_hz", "unsprung"): (29.788, 0.005),
    ("id", "sprung", "validation_rms_error_pct"): (16.459, 0.03),
    ("id", "unsprung", "validation_rms_error_pct"): (0.9079, 0.03),
    ("id", "sprung", "rms_error_pct"): (15.181, 0.03),
    ("id", "unsprung", "rms_error_pct"): (0.8833, 0.03),
    ("id", "sprung", "misalignment_db"): (-20.95, 0.03),
    ("id", "unsprung", "misalignment_db"): (-15.51, 0.03),
    ("wiener", "id", "sprung", "rms_error_pct"): (14.914, 0.03),
    ("wiener", "id", "unsprung", "rms_error_pct"): (0.5201, 0.03),
    ("control", "sprung", "rms_error_pct"): (12.788, 0.03),
    ("control", "unsprung", "rms_error_pct"): (5.3244, 0.03),
    ("wiener", "control", "sprung", "rms_error_pct"): (5.5596, 0.03),
    ("wiener", "control", "unsprung", "rms_error_pct"): (1.3421, 0.03),
    ("variants", "modified", "sprung", "rms_error_pct"): (11.686, 0.03),
    ("variants", "prewhitened", "sprung", "rms_error_pct"): (10.141, 0.03),
    ("variants", "prewhitened", "unsprung", "rms_error_pct"): (2.6730, 0.03),
    ("evidence", "control_mu_normalized_ratio_sprung_to_unsprung"): (0.05048, 0.02),
}


@pytest.fixture(scope="module")
def quick_study():
    """`qcar reproduce --quick`'s study, run once for the whole module: ``(cfg, results, arrays)``."""
    cfg = reproduce.StudyConfig.quick()
    return cfg, *reproduce.run_study(cfg)


@pytest.mark.parametrize("path", list(QUICK_RECORDED), ids=lambda p: ".".join(p))
def test_quick_study_numbers(quick_study, path):
    v = quick_study[1]
    for k in path:
        v = v[k]
    want, rel = QUICK_RECORDED[path]
    assert v == pytest.approx(want, rel=rel)


def test_quick_study_selections(quick_study):
    r = quick_study[1]
    assert r["id"]["mu_normalized"] == 0.02
    assert r["control"]["mu_normalized"]["unsprung"] == 0.15
    lo, hi = r["control"]["inverse_band_hz"]
    assert lo == pytest.approx(4.16, rel=0.05) and hi == pytest.approx(68.2, rel=0.05)
    for p in ("sprung", "unsprung"):  # a fixed model is not better than the least-squares floor
        assert r["id"][p]["validation_rms_error_pct"] > r["wiener"]["id"][p]["rms_error_pct"]
