"""qcar compare scenarios: warm start (init), new recording, drifting rig, TWR FRF update."""

import copy

import numpy as np
import pytest

from qcar_jax.studies import compare

BASE = {
    "schema": "qcar-compare/1",
    "name": "scen",
    "identification": {"excitation": {"filters": [{"order": 4, "cutoff_hz": 200.0}], "rms": 0.05}, "duration_s": 4.0, "validation_s": 1.0},
    "window_s": 0.5,
    "fxlms": {"id": {"n_taps": 200, "mu_normalized": 0.5}, "passes": 2,
              "variants": [{"label": "zeros", "variant": "modified", "n_taps": 80, "delay": 25, "mu_normalized": 0.1},
                           {"label": "warm", "variant": "modified", "n_taps": 80, "delay": 25, "mu_normalized": 0.1, "init": "wiener"}]},
    "twr": {"common": {"nperseg": 512, "n_iter": 2, "band_hz": [0.5, 100.0]},
            "variants": [{"label": "TWR"}, {"label": "TWR upd", "frf_update": True}]},
    "cases": [{"name": "c", "desired": {"generate": {"duration_s": 2.0, "seed": 1, "fade_s": 0.1}},
               "new_recording": {"desired": {"generate": {"duration_s": 2.0, "seed": 5, "fade_s": 0.1}}, "prepare_playbacks": 1},
               "plant": {"drift": {"c_s": -0.3, "k_u": -0.1, "duration_s": 10.0}}}],
}


@pytest.mark.parametrize("path, value, match", [
    (("fxlms", "variants", 0, "init"), "warm", r"fxlms\.variants\[0\]\.init: must be one of zeros \| wiener \| file"),
    (("fxlms", "variants", 0, "init"), "file", r"fxlms\.variants\[0\]\.init_file"),
    (("cases", 0, "plant", "drift", "c"), 0.1, r"cases\[0\]\.plant\.drift\.c: unknown key"),
    (("twr", "variants", 1, "frf_update"), "yes", r"twr\.variants\[1\]\.frf_update: must be true or false"),
    (("cases", 0, "new_recording", "prepare_playbacks"), 0, r"new_recording\.prepare_playbacks"),
])
def test_scenario_keys_are_validated(path, value, match):
    raw = copy.deepcopy(BASE)
    o = raw
    for k in path[:-1]:
        o = o[k]
    o[path[-1]] = value
    with pytest.raises(ValueError, match=match):
        compare.validate(raw)


def test_init_file_must_exist(tmp_path):
    raw = copy.deepcopy(BASE)
    raw["fxlms"]["variants"][0].update(init="file", init_file="nope.npz")
    with pytest.raises(ValueError, match=r"init_file: no such file"):
        compare.validate(raw, base_dir=str(tmp_path))


def test_new_recording_on_a_drifting_rig_runs_and_the_warm_start_starts_lower():
    cfg = compare.validate(copy.deepcopy(BASE))
    res = compare.run_comparison(cfg, log=lambda *a: None)
    c = res["cases"][0]
    assert c["scenario"] == "new recording" and c["time_origin"] == "start of recording B"
    # times on B: TWR's playbacks end at 2, 4 s; FxLMS windows at 0.5, 1.0, ... s
    np.testing.assert_allclose(c["twr"][0]["rig_time_s"], [2.0, 4.0])
    np.testing.assert_allclose(c["fxlms"]["variants"][0]["window_rig_time_s"][:2], [0.5, 1.0])
    z, w = (np.asarray(v["window_rms_error_pct"]) for v in c["fxlms"]["variants"])
    assert np.all(w[0] < z[0]), (w[0], z[0])
    rows = {r["method"]: r for r in c["method_table"]}
    assert set(rows) == {"TWR", "TWR upd", "zeros", "warm"}
    assert all(len(rows["warm"][k]) == 2 for k in ("floor_pct", "model_validation_pct", "final_pct", "best_pct"))
    assert "| new recording | warm |" in compare.markdown(res)
