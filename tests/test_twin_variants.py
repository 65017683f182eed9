"""plant.variants: {from_twin: N, seed: S} (issue 20): plants drawn from a twin's uncertainty.

A twin file written here by hand (the thesis car with the rig-like effects and stated stds, as
``qcar fit-rig`` writes them): the drawn plants' sample mean / std of every drawn parameter
match the twin's value / std (numpy over 1000 draws, tolerances from the sampling error),
the fixed scale and the held parameters are exact, every draw is inside the fit's bounds,
and a robust sweep over the variants runs and selects by the worst case over them.
"""

import math

import numpy as np
import pytest
import yaml

from qcar_jax.common.effects_numpy import resolve_effects
from qcar_jax.common.plant_numpy import thesis_params
from qcar_jax.common.twin import LINEAR_RATIOS, parameter_bounds
from qcar_jax.spec.plant import PlantSpec
from qcar_jax.spec.schema import SpecError
from qcar_jax.sweep.config import parse_sweep

P = {k: float(v) for k, v in thesis_params().items() if k in ("m_s", "m_u", "k_s", "k_u", "c_s")}
M = P["m_s"] + P["m_u"]
RATIOS = {"k_s/m_s": P["k_s"] / P["m_s"], "c_s/m_s": P["c_s"] / P["m_s"], "m_u/m_s": P["m_u"] / P["m_s"], "k_u/m_s": P["k_u"] / P["m_s"]}
REL_STD = {"k_s/m_s": 0.02, "c_s/m_s": 0.03, "m_u/m_s": 0.01, "k_u/m_s": 0.015,
           "actuator_hz": 0.05, "actuator_zeta": 0.04, "friction_n": 0.1, "damper_asymmetry": 2.0,  # (a huge one: clipped)
           "highpass_hz": 0.02, "lowpass_hz": 0.01}
FIXED = ("spring_cubic", "tire_preload_scale", "actuator_velocity_limit")


def _twin(tmp_path, effects_extra=None):
    eff = resolve_effects("rig_like")
    eff.update(delay_samples=2, sensor_noise=True, noise_rms_g=[0.004, 0.005], friction_n=20.0, damper_asymmetry=0.3)
    eff.update(effects_extra or {})
    plant = {"preset": None, **{k: float(v) for k, v in P.items() if k in ("m_s", "m_u", "k_s", "k_u", "c_s")},
             "method": "tustin", "input_delay_samples": 1, "effects": {"preset": "ideal", **eff}}
    unc = {}
    for k, r in REL_STD.items():
        v = RATIOS[k] if k in RATIOS else float(eff[k])
        unc[k] = {"value": v, "std": r * v, "rel_std": r, "unit": ""}
    for k in ("m_s", "m_u", "k_s", "k_u", "c_s"):  # (derived: never drawn by themselves)
        unc[k] = {"value": float(P[k]), "std": 0.5 * float(P[k]), "rel_std": 0.5, "unit": ""}
    unc["delay_samples"] = {"value": 2, "std": None, "rel_std": None, "unit": "samples"}
    unc["noise_rms_g"] = {"value": [0.004, 0.005], "std": None, "rel_std": None, "unit": "G"}
    doc = {"schema": "qcar-twin/1", "plant": plant, "uncertainty": unc, "fixed": {k: "not identifiable" for k in FIXED},
           "residual": {}, "fit": {"fs": 1000.0, "fix": {"total_mass": M}}}
    f = tmp_path / "twin.yaml"
    f.write_text(yaml.safe_dump(doc, sort_keys=False))
    return f, doc


def _sweep(tmp_path, plant, **extra):
    raw = {"name": "v", "stage": "id", "plant": plant, "id": {"n_taps": 16, "duration_s": 0.4, "validation_s": 0.2},
           "metric": {"name": "validation_rms_error_pct_max", "aggregate": "robust", "over": ["seed", "plant"]},
           "engine": {"final_window": 100}, "output": {"dir": str(tmp_path / "run"), "plots": False}}
    raw.update(extra)
    return parse_sweep(raw, base_dir=str(tmp_path), max_configs=10_000)


def test_drawn_variants_match_the_twins_values_and_std(tmp_path):
    f, doc = _twin(tmp_path)
    n = 1000
    sw = _sweep(tmp_path, {"twin": "twin.yaml", "variants": {"from_twin": n, "seed": 5}})
    axis = sw.axes[-1]
    assert axis.path == "plant" and len(axis.values) == n + 1 and len(sw) == n + 1
    nominal = PlantSpec.from_mapping(axis.values[0])  # the twin itself, first
    assert nominal.twin == str(f) and nominal.variants is None and nominal.m_s == P["m_s"]
    specs = [PlantSpec.from_mapping(v) for v in axis.values[1:]]
    draws = {k: np.array([s.physical_parameters()[k.split("/")[0]] / s.physical_parameters()["m_s"] for s in specs]) for k in LINEAR_RATIOS}
    for name in REL_STD:
        if name not in RATIOS:
            draws[name] = np.array([s.effects[name] for s in specs])
    for name, r in REL_STD.items():
        v = RATIOS.get(name, doc["uncertainty"][name]["value"])
        x = draws[name]
        lo, hi = parameter_bounds(name, 1000.0, v)
        assert x.min() >= lo and x.max() <= hi, name  # clipped to the fit's bounds
        if name == "damper_asymmetry":
            assert x.max() == pytest.approx(0.95) and x.min() == pytest.approx(1e-4) and x.std() < r * v  # the clip bites
            continue
        # sample mean within 4 standard errors; sample std within 4 standard errors of a Gaussian's std (~σ/√(2n))
        assert abs(x.mean() - v) < 4 * r * v / math.sqrt(n), (name, x.mean(), v)
        assert abs(x.std(ddof=1) / (r * v) - 1) < 4 / math.sqrt(2 * n), (name, x.std(ddof=1), r * v)
    # the fixed scale is exact; m_u / m_s of each variant is its drawn ratio (independent of k_s/m_s)
    for s in specs[:50]:
        p = s.physical_parameters()
        assert p["m_s"] + p["m_u"] == pytest.approx(M, rel=1e-12)
    assert abs(np.corrcoef(draws["k_s/m_s"], draws["c_s/m_s"])[0, 1]) < 4 / math.sqrt(n)  # independent draws
    # held: what the fit fixed, the delay, the noise floor, the model constants
    for s in specs[:50]:
        for k in FIXED + ("delay_samples", "range_g", "friction_velocity", "lowpass_order"):
            assert s.effects[k] == doc["plant"]["effects"][k], k
        assert list(s.effects["noise_rms_g"]) == [0.004, 0.005] and s.input_delay_samples == 1 and s.method == "tustin"
    # the same seed draws the same plants; another seed others
    again = _sweep(tmp_path, {"twin": "twin.yaml", "variants": {"from_twin": 3, "seed": 5}}).axes[-1].values
    assert again[1:] == axis.values[1:4]
    other = _sweep(tmp_path, {"twin": "twin.yaml", "variants": {"from_twin": 3, "seed": 6}}).axes[-1].values
    assert other[1]["k_s"] != axis.values[1]["k_s"]


def test_effects_given_beside_the_twin_are_held(tmp_path):
    _twin(tmp_path)
    vals = _sweep(tmp_path, {"twin": "twin.yaml", "effects": {"friction_n": 7.0}, "variants": {"from_twin": 20}}).axes[-1].values
    assert all(v["effects"]["friction_n"] == 7.0 for v in vals)
    assert len({v["effects"]["actuator_hz"] for v in vals}) == 21  # the rest still drawn


@pytest.mark.parametrize("plant, extra, where, what", [
    ({"preset": "thesis", "variants": {"from_twin": 3}}, {}, r"plant\.variants", "needs plant.twin"),
    ({"twin": "twin.yaml", "variants": {"from_twin": 0}}, {}, r"plant\.variants\.from_twin", "integer >= 1"),
    ({"twin": "twin.yaml", "variants": {"from_twin": 2.5}}, {}, r"plant\.variants\.from_twin", "integer"),
    ({"twin": "twin.yaml", "variants": {}}, {}, r"plant\.variants\.from_twin", "missing"),
    ({"twin": "twin.yaml", "variants": {"from_twin": 2, "sead": 1}}, {}, r"plant\.variants\.sead", "did you mean 'seed'"),
    ({"twin": "twin.yaml", "k_s": 1e5, "variants": {"from_twin": 2}}, {}, r"plant\.k_s", "cannot be given with plant.variants"),
    ({"twin": "twin.yaml", "variants": {"from_twin": 2}}, {"metric": {"name": "validation_rms_error_pct_max"}},
     r"plant\.variants", "aggregate: robust"),
    ({"twin": "twin.yaml", "variants": {"from_twin": 2}}, {"metric": {"name": "validation_rms_error_pct_max", "aggregate": "robust", "over": ["seed"]}},
     r"metric\.over", "plant in over"),
    ({"twin": "twin.yaml", "variants": {"from_twin": 2}}, {"parameters": {"plant.effects.friction_n": {"values": [1, 2]}}},
     r"parameters\[\"plant\.effects\.friction_n\"\]", "cannot be swept with plant.variants"),
    ({"twin": "twin.yaml", "variants": {"from_twin": 2}}, {"parameters": {"plant.variants.from_twin": {"values": [1, 2]}}},
     r"parameters\[\"plant\.variants\.from_twin\"\]", "cannot be swept"),
])
def test_bad_variants_are_errors_naming_the_key(tmp_path, plant, extra, where, what):
    _twin(tmp_path)
    with pytest.raises(SpecError, match=where) as info:
        _sweep(tmp_path, plant, **extra)
    assert what in str(info.value) and "\n" not in str(info.value)


def test_a_twin_without_fix_is_named(tmp_path):
    f, doc = _twin(tmp_path)
    del doc["fit"]["fix"]
    f.write_text(yaml.safe_dump(doc))
    with pytest.raises(SpecError, match=r"plant\.variants: .*fit\.fix"):
        _sweep(tmp_path, {"twin": "twin.yaml", "variants": {"from_twin": 2}})


def test_a_robust_sweep_over_the_variants_runs(tmp_path):
    """Stage id on the rig-like twin and 2 drawn plants, two step sizes: the selection is the
    worst case over the three plants, computed here from results rows (numpy)."""
    from qcar_jax.sweep.engine import run_sweep
    from qcar_jax.sweep.outputs import write_outputs

    _twin(tmp_path, {"damper_asymmetry": 0.3})
    sw = _sweep(tmp_path, {"twin": "twin.yaml", "variants": {"from_twin": 2, "seed": 1}},
                parameters={"id.mu_normalized": {"values": [0.05, 0.5]}})
    assert len(sw) == 6
    res = run_sweep(sw)
    summary = write_outputs(res, str(tmp_path / "run"), plots=False)
    v = np.asarray(res.rows["validation_rms_error_pct_max"], float)
    mu = np.array([sw.value(i, "id.mu_normalized") for i in range(6)])
    assert np.all(np.isfinite(v)) and not np.any(res.rows["diverged"])
    worst = {m: v[mu == m].max() for m in (0.05, 0.5)}
    best_mu = min(worst, key=worst.get)
    assert summary["selected"]["settings"] == {"id.mu_normalized": best_mu}
    rob = summary["robust"]
    assert rob["robust_pick"]["worst_case"] == pytest.approx(worst[best_mu], rel=1e-12)
    assert rob["nominal_variant"]["plant"]["twin"] == str(tmp_path / "twin.yaml")
    # the three plants differ (the variants are not the twin)
    plants = [sw.value(i, "plant") for i in range(3)]
    assert len({p["k_s"] for p in plants}) == 3 and (tmp_path / "run" / "best.yaml").is_file()


def test_a_plant_file_with_variants_is_refused(tmp_path):
    from qcar_jax.spec.plant import load_plant_file

    _twin(tmp_path)
    f = tmp_path / "p.yaml"
    f.write_text(yaml.safe_dump({"plant": {"twin": "twin.yaml", "variants": {"from_twin": 2}}}))
    with pytest.raises(SpecError, match=r"--plant: .*p\.yaml: plant\.variants: .*one plant"):
        load_plant_file(str(f))
