"""The twin study's bookkeeping (issue 20; the study itself: qcar study twin-study,
minutes per rig): the fit errors against the truth, and bad input as one-line exit-2 errors."""

import pytest

from qcar_jax.common.effects_numpy import resolve_effects
from qcar_jax.common.plant_numpy import thesis_params
from qcar_jax.studies import twin_study


def test_fit_errors_against_the_truth():
    p = thesis_params()
    truth = {"actuator_hz": 120.0, "friction_n": 20.0, "delay_samples": 2, "noise_rms_g": 0.005, "sensor_noise": True}
    eff = resolve_effects({"preset": "rig_like", **truth})
    doc = {"uncertainty": {
        "k_s/m_s": {"value": 1.05 * p["k_s"] / p["m_s"], "rel_std": 0.01},  # 5 % off
        "actuator_hz": {"value": 138.0, "rel_std": 0.01},  # 15 % off
        "friction_n": {"value": 19.0, "rel_std": 0.01},  # 5 % off
        "k_u": {"value": float(p["k_u"]), "rel_std": 0.01},
        "delay_samples": {"value": 2, "rel_std": None},
        "noise_rms_g": {"value": [0.0051, 0.0056], "rel_std": None},  # 2 % and 12 % off
    }, "fixed": {"spring_cubic": "not identifiable"}, "plant": {"effects": {**eff, "spring_cubic": 400.0}}}
    e = twin_study.fit_errors(truth, doc)
    assert e["k_s/m_s"]["rel_error"] == pytest.approx(0.05) and e["k_s/m_s"]["within_10pct"]
    assert e["actuator_hz"]["rel_error"] == pytest.approx(0.15) and not e["actuator_hz"]["within_10pct"]
    assert e["friction_n"]["rel_error"] == pytest.approx(0.05)
    assert e["k_u"]["rel_error"] == pytest.approx(0.0, abs=1e-12)
    assert e["delay_samples"]["rel_error"] == 0 and e["noise_rms_g"]["rel_error"] == pytest.approx(0.12)
    assert e["spring_cubic"] == {"true": eff["spring_cubic"], "twin": 400.0, "status": "fixed", "reason": "not identifiable"}


@pytest.mark.parametrize("argv, flag", [(["--rigs", "0"], "--rigs"), (["--id-s", "nan"], "--id-s"),
                                        (["--sweep", "no/such.yaml"], "--sweep")])
def test_bad_input_exits_2(argv, flag, capsys, tmp_path):
    assert twin_study.main([*argv, "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"twin_study: error: {flag}") and err.count("\n") == 1
    assert not (tmp_path / "o").exists()


def test_grid_agreement():
    m = "rms_error_pct_max"
    row = lambda mu, v, d: {"settings": {"control.mu_normalized": mu}, m: v, "diverged": d}  # noqa: E731
    tuned = {"twin": {"metric": m, "grid": [row(0.01, 10.5, False), row(0.1, 20.0, False), row(0.3, None, True), row(1.0, 50.0, False)]},
             "true": {"metric": m, "grid": [row(0.01, 10.0, False), row(0.1, 21.0, False), row(0.3, None, True), row(1.0, None, True)]}}
    g = twin_study.grid_agreement(tuned)
    assert g["compared"] == 2 and g["max_rel_diff"] == pytest.approx(0.05)
    assert g["diverged_on_both"] == 1 and g["divergence_disagrees"] == [{"control.mu_normalized": 1.0}]


def test_a_failed_run_leaves_the_earlier_results(tmp_path, monkeypatch):
    """--resume / a new run never deletes results.json before the new one is complete (issue 20)."""
    import json

    out = tmp_path / "o"
    out.mkdir()
    old = {"schema": "qcar-twin-study/1", "sweep": twin_study.DEFAULT_SWEEP, "rigs": [], "complete": True}
    (out / "results.json").write_text(json.dumps(old))
    (out / "study.md").write_text("# the earlier study\n")

    def fail(*a, **k):
        raise RuntimeError("the rig runner stopped")

    monkeypatch.setattr(twin_study, "study_rig", fail)
    for resume in (False, True):
        with pytest.raises(RuntimeError, match="stopped"):
            twin_study.run_study(2, str(out), resume=resume)
        assert json.loads((out / "results.json").read_text()) == old
        assert (out / "study.md").read_text() == "# the earlier study\n"
        assert sorted(p.name for p in out.iterdir()) == ["results.json", "study.md"]  # no temporary file left


def test_refit_without_an_earlier_run_is_a_one_line_error(tmp_path, capsys):
    assert twin_study.main(["--rigs", "2", "--refit", "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("twin_study: error: --refit: ") and "holds 0 rigs" in err and err.count("\n") == 1
    assert not (tmp_path / "o").exists()


def test_relative_paths_for_the_committed_copy(tmp_path):
    root = str(tmp_path)
    doc = {"command": f"python -m x --out {root}/runs/t", "rigs": [{"twin_file": f"{root}/runs/t/rig_0/twin.yaml", "n": 3}],
           "sweep": f"{root}/sweeps/t.yaml", "other": "/elsewhere/x.yaml"}
    rel = twin_study.relative_paths(doc, root)
    assert rel == {"command": "python -m x --out runs/t", "rigs": [{"twin_file": "runs/t/rig_0/twin.yaml", "n": 3}],
                   "sweep": "sweeps/t.yaml", "other": "/elsewhere/x.yaml"}
