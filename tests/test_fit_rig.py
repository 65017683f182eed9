"""qcar fit-rig (issue 20): a digital twin of a rig whose effects the test draws at random.

End to end: effect parameters drawn within the documented ranges (``fit_rig.EFFECT_RANGES``,
not a preset) → ``qcar rig --backend sim --plant FILE.yaml`` writes an identification log →
``qcar fit-rig`` → every parameter the fit calls identifiable is within 10 % of the truth, the
delay is exact, and ``plant: {twin: twin.yaml}`` is a sweep plant with exactly those values.
The log is short (CI time): the 60 s measurement is in the report of issue 20.
"""

import os

import numpy as np
import pytest
import yaml

from qcar_jax.cli import main
from qcar_jax.common.plant_numpy import thesis_params
from qcar_jax.spec import rig_settings as settings
from qcar_jax.studies import fit_rig

SEED = 20  # the unknown rig of this test (any seed: the draw is within the documented ranges)


def _truth_ratios(p):
    return {"k_s/m_s": p["k_s"] / p["m_s"], "c_s/m_s": p["c_s"] / p["m_s"], "m_u/m_s": p["m_u"] / p["m_s"],
            "k_u/m_s": p["k_u"] / p["m_s"]}


@pytest.fixture(scope="module")
def fitted(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("fit_rig")
    rng = np.random.default_rng(SEED)
    truth = fit_rig.draw_effects(rng)
    truth["delay_samples"] = min(truth["delay_samples"], 2)  # (CI time: three candidate delays, 0..2)
    # a plant file in the sweep's plant: schema: the thesis car, these effects
    plant_file = tmp / "rig_plant.yaml"
    plant_file.write_text(yaml.safe_dump({"plant": {"preset": "thesis", "effects": {"preset": "ideal", **truth}}}))
    s = settings.example()
    s["identification"].update(n_taps=32, duration_s=5.0, validation_s=1.0)
    s["control"].update(n_taps=32, delay=10, mu_normalized={"sprung": 0.001, "unsprung": 0.001})  # only the ID log is used
    best = tmp / "best.yaml"
    settings.dump(settings.validate(s), best)
    log = tmp / "run"
    rc = main(["rig", "--settings", str(best), "--backend", "sim", "--plant", str(plant_file), "--fast",
               "--duration", "0.5", "--log", str(log), "--quiet", "--seed", "3"])
    assert rc == 0
    twin = tmp / "twin.yaml"
    rc = main(["fit-rig", str(log), "--out", str(twin), "--max-delay", "2", "--starts", "1", "--adam-steps", "1",
               "--segment-s", "2", "--warmup-s", "0.5", "--quiet"])
    assert rc == 0
    return truth, twin, yaml.safe_load(twin.read_text())


def test_identifiable_parameters_within_10_percent(fitted):
    truth, twin, doc = fitted
    unc = doc["uncertainty"]
    ratios = _truth_ratios(thesis_params())
    checked = []
    for name, v in unc.items():
        if name in ratios:
            want = ratios[name]
        elif name in ("m_s", "m_u", "k_s", "k_u", "c_s"):
            want = thesis_params()[name]  # total mass fixed at the thesis' 630 lb: the true one
        elif name == "noise_rms_g":
            assert v["value"] == pytest.approx([truth["noise_rms_g"]] * 2, rel=0.10), name
            checked.append(name)
            continue
        elif name == "delay_samples":
            assert v["value"] == truth["delay_samples"]
            checked.append(name)
            continue
        else:
            want = truth[name]
        assert v["value"] == pytest.approx(want, rel=0.10), (name, v, want)
        checked.append(name)
    # what a short identification log must determine (the rest may be stated as not identifiable)
    for name in ("k_s/m_s", "c_s/m_s", "m_u/m_s", "k_u/m_s", "friction_n", "damper_asymmetry", "actuator_hz",
                 "delay_samples", "noise_rms_g"):
        assert name in checked, (name, doc["fixed"])
    for name, why in doc["fixed"].items():  # stated, with the reason
        assert name not in unc and why
    # lift-off never happens at this excitation: the fit must say so, not invent a value
    assert "tire_preload_scale" in doc["fixed"] and "not identifiable" in doc["fixed"]["tire_preload_scale"]
    # the residual is the sensor noise, not a model error: a few % of the signal
    assert doc["residual"]["sprung"]["pct"] < 10 and doc["residual"]["unsprung"]["pct"] < 5
    assert (twin.parent / "fit.md").is_file() and (twin.parent / "fit.png").stat().st_size > 10_000


def test_twin_is_a_sweep_plant(fitted, tmp_path):
    from qcar_jax.spec.plant import PlantSpec
    from qcar_jax.sweep import signals_np
    from qcar_jax.sweep.config import load_sweep

    truth, twin, doc = fitted
    sweep = tmp_path / "s.yaml"
    rel = os.path.relpath(twin, tmp_path)  # resolved from the sweep file's folder
    sweep.write_text(yaml.safe_dump({"name": "t", "stage": "id", "plant": {"twin": rel}}))
    sw = load_sweep(str(sweep))
    p = PlantSpec.from_mapping(sw.config["plant"])
    assert p.twin == str(twin)
    assert signals_np.plant_params(p).as_dict() == pytest.approx({k: doc["plant"][k] for k in ("m_s", "m_u", "k_s", "k_u", "c_s")}, rel=1e-12)
    assert p.effects["friction_n"] == pytest.approx(doc["plant"]["effects"]["friction_n"], rel=1e-12)
    assert p.effects["delay_samples"] == truth["delay_samples"] and p.input_delay_samples == 1
    # keys beside the twin override it; effects fields merge onto the twin's effects
    sweep.write_text(yaml.safe_dump({"name": "t", "stage": "id", "plant": {"twin": rel, "k_s": 1.5e5, "effects": {"friction_n": 3.0}},
                                     "parameters": {"plant.effects.damper_asymmetry": {"values": [0.1, 0.2]}}}))
    sw = load_sweep(str(sweep))
    rows = [PlantSpec.from_mapping(sw.settings(i)["plant"]) for i in range(2)]
    for q, asym in zip(rows, (0.1, 0.2)):
        assert q.k_s == 1.5e5 and q.m_s == doc["plant"]["m_s"] and q.effects["friction_n"] == 3.0
        assert q.effects["damper_asymmetry"] == asym and q.effects["actuator_hz"] == doc["plant"]["effects"]["actuator_hz"]
    sweep.write_text(yaml.safe_dump({"name": "t", "stage": "id", "plant": {"twin": rel, "zeta": 0.3, "c_s": 10.0}}))
    with pytest.raises(ValueError, match=r"plant\.zeta: give c_s or zeta"):
        load_sweep(str(sweep))


def test_bad_twin_and_bad_input_are_one_line_errors(tmp_path, capsys):
    from qcar_jax.sweep.config import load_sweep

    bad = tmp_path / "bad.yaml"
    bad.write_text("schema: qcar-twin/1\nplant: {preset: null, m_s: 1.0}\n")
    sweep = tmp_path / "s.yaml"
    sweep.write_text(yaml.safe_dump({"name": "t", "stage": "id", "plant": {"twin": "bad.yaml"}}))
    with pytest.raises(ValueError, match=r"plant\.twin: .*bad\.yaml: plant\.m_u: missing"):
        load_sweep(str(sweep))
    sweep.write_text(yaml.safe_dump({"name": "t", "stage": "id", "plant": {"twin": "nope.yaml"}}))
    with pytest.raises(ValueError, match=r"plant\.twin: no such twin file"):
        load_sweep(str(sweep))
    assert main(["fit-rig", str(tmp_path / "missing"), "--out", str(tmp_path / "t.yaml")]) == 2
    err = capsys.readouterr().err
    assert "LOG_DIR" in err and "missing" in err and len(err.strip().splitlines()) == 1
    assert main(["fit-rig", str(tmp_path), "--out", str(tmp_path / "t.yaml"), "--max-delay", "-1"]) == 2
    assert "--max-delay" in capsys.readouterr().err
    assert not (tmp_path / "t.yaml").exists()


def test_draw_effects_stays_in_the_documented_ranges():
    rng = np.random.default_rng(0)
    for _ in range(50):
        e = fit_rig.draw_effects(rng)
        for k, (lo, hi) in fit_rig.EFFECT_RANGES.items():
            assert lo <= e[k] <= hi, k
    # a draw is not a preset
    assert e["friction_n"] != fit_rig.resolve_effects("rig_like")["friction_n"]


def test_rig_plant_file_errors_name_the_flag(tmp_path, capsys):
    best = tmp_path / "best.yaml"
    settings.dump(settings.example(), best)
    bad = tmp_path / "p.yaml"
    for text, want in (("plant: {effects: {friction_nn: 3}}\n", r"--plant: .*p\.yaml: plant\.effects\.friction_nn: unknown key"),
                       ("[1, 2]\n", r"--plant: .*p\.yaml: must hold a mapping")):
        bad.write_text(text)
        rc = main(["rig", "--settings", str(best), "--plant", str(bad), "--fast", "--log", str(tmp_path / "r")])
        err = capsys.readouterr().err
        assert rc == 2 and len(err.strip().splitlines()) == 1
        assert __import__("re").search(want, err), err
        assert not (tmp_path / "r").exists()
    rc = main(["rig", "--settings", str(best), "--plant", str(tmp_path / "none.yaml"), "--fast", "--log", str(tmp_path / "r")])
    assert rc == 2 and "--plant: no such plant file" in capsys.readouterr().err


def test_rig_plant_file_is_the_numpy_rig_plant_of_the_sweep_schema(tmp_path):
    from qcar_jax.cli.rig import plant_from_file
    from qcar_jax.common.effects_numpy import NumpyRigPlant

    f = tmp_path / "p.yaml"
    f.write_text(yaml.safe_dump({"plant": {"k_s": 2.0e5, "zeta": 0.3, "effects": {"preset": "rig-like", "friction_n": 12.0}}}))
    got = plant_from_file(str(f), 1000.0, 0.0, 7)
    p = thesis_params()
    want = NumpyRigPlant({**p, "k_s": 2.0e5, "c_s": 2 * 0.3 * (2.0e5 * p["m_s"]) ** 0.5},
                         {"preset": "rig_like", "friction_n": 12.0}, fs=1000.0, seed=7)
    u = 0.05 * np.sin(2 * np.pi * 7.0 * np.arange(300) / 1000.0)
    np.testing.assert_array_equal(got.simulate(u), want.simulate(u))
    assert got.e["friction_n"] == 12.0 and got.e["delay_samples"] == 2  # the file's input_delay_samples is not added
