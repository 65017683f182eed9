"""The step size μ_n from a sweep file to the rig's raw μ (``qcar_jax.spec.stepsize``).

Unit tests of :class:`StepSize` against hand numbers (the one scalar → per-path rule, the one
zero-power policy, raw ↔ normalised), then one value followed end to end: a tiny sweep's
``control.mu_normalized`` (with the thesis' raw ratio μ_sprung = 2·μ_unsprung) and
``id.mu_normalized`` reach ``best.yaml`` and the rig runner (sim backend), and the raw steps
the rig uses equal μ_n / (L·P) computed here from the powers the runner measured — every raw
step of the sweep and of the rig coming out of the one conversion, ``stepsize.raw_step``.
"""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import yaml

from qcar_jax.common import plant_numpy
from qcar_jax.rig import backends
from qcar_jax.rig.runner import RigOptions, Runner
from qcar_jax.spec import rig_settings, stepsize
from qcar_jax.spec.stepsize import DEFAULT_MU_RATIO_SPRUNG, EQUAL, ScalarRule, StepSize


# --------------------------------------------------------------------------- StepSize
def test_one_number_becomes_one_mu_n_per_path_by_the_sections_rule():
    assert StepSize.of(0.2).values == (0.2, 0.2)  # id, best.yaml, compare: both paths
    assert StepSize.of(0.2, EQUAL).to_mapping() == {"sprung": 0.2, "unsprung": 0.2}
    assert DEFAULT_MU_RATIO_SPRUNG == 0.05
    assert StepSize.of(0.2, ScalarRule.sweep_control()).values == pytest.approx((0.01, 0.2))  # sweep control default
    assert StepSize.of(0.2, ScalarRule.sweep_control(mu_ratio_sprung=2.0)).values == pytest.approx((0.4, 0.2))
    # a mapping is taken as given, whatever the rule
    s = StepSize.of({"unsprung": 0.3, "sprung": 0.1}, ScalarRule.sweep_control())
    assert (s.sprung, s.unsprung, s["sprung"]) == (0.1, 0.3, 0.1)
    with pytest.raises(ValueError, match="not both"):
        ScalarRule.sweep_control(0.5, 2.0)
    with pytest.raises(ValueError, match="keys"):
        StepSize.of({"sprung": 0.1})


def test_raw_ratio_rule_against_hand_numbers():
    """μ_sprung = 2·μ_unsprung in raw units: μ_u = 0.2 / (100·8) = 2.5e-4, μ_s = 5e-4, so
    μ_n,s = 5e-4·100·2 = 0.1; power-normalised (P̄ = 4, 1): μ_u = 0.2·1/(100·8), μ_n,s = 5e-4·100·2/4."""
    rule = ScalarRule.sweep_control(mu_ratio_sprung_raw=2.0)
    assert rule.needs_powers
    s = StepSize.of(0.2, rule, n_taps=100, power=np.array([2.0, 8.0]))
    assert s.values == pytest.approx((0.1, 0.2), rel=1e-12)
    np.testing.assert_allclose(s.raw(100, np.array([2.0, 8.0])), [5e-4, 2.5e-4], rtol=1e-12)
    s = StepSize.of(0.2, rule, n_taps=100, power=np.array([2.0, 8.0]), normalization_power=np.array([4.0, 1.0]))
    assert s.values == pytest.approx((0.025, 0.2), rel=1e-12)
    np.testing.assert_allclose(s.raw(100, np.array([2.0, 8.0]), np.array([4.0, 1.0])), [5e-4, 2.5e-4], rtol=1e-12)
    with pytest.raises(ValueError, match="powers"):
        StepSize.of(0.2, rule)


def test_raw_and_normalized_round_trip_against_hand_numbers():
    s = StepSize((0.2, 0.5))
    mu = s.raw(100, np.array([2.0, 4.0]))
    np.testing.assert_allclose(mu, [0.2 / 200, 0.5 / 400], rtol=1e-15)
    assert StepSize.from_raw(mu, 100, np.array([2.0, 4.0])).values == pytest.approx((0.2, 0.5), rel=1e-15)
    # power-normalised: μ = μ_n P̄ / (L P)
    mu = s.raw(100, np.array([2.0, 4.0]), np.array([3.0, 0.5]))
    np.testing.assert_allclose(mu, [0.2 * 3 / 200, 0.5 * 0.5 / 400], rtol=1e-15)
    assert StepSize.from_raw(mu, 100, np.array([2.0, 4.0]), np.array([3.0, 0.5])).values == pytest.approx((0.2, 0.5))
    # NLMS: μ_n is the step itself, both ways
    np.testing.assert_array_equal(s.raw(100, np.array([2.0, 4.0]), nlms=True), [0.2, 0.5])
    assert StepSize.from_raw([0.2, 0.5], 100, 7.0, nlms=True).values == (0.2, 0.5)
    # JAX arrays (traced too) go through the same function
    j = jax.jit(lambda m, p: stepsize.raw_step(m, 100, p))(jnp.asarray([0.2, 0.5]), jnp.asarray([2.0, 4.0]))
    assert isinstance(j, jax.Array)
    np.testing.assert_allclose(np.asarray(j), [1e-3, 1.25e-3], rtol=1e-6)


def test_zero_power_gives_a_zero_step_never_inf_nan_or_an_error():
    np.testing.assert_array_equal(StepSize((0.2, 0.5)).raw(10, np.array([2.0, 0.0])), [0.01, 0.0])
    assert float(stepsize.raw_step(0.3, 10, 0.0)) == 0.0
    assert float(stepsize.raw_step(0.3, 10, np.nan)) == 0.0  # a broken record: no step either
    assert float(stepsize.raw_step(0.3, 10, 2.0, 0.0)) == 0.0  # a silent desired response (P̄ = 0)
    assert float(stepsize.normalized_step(0.1, 10, 0.0)) == 0.0
    assert float(stepsize.normalized_step(0.1, 10, 2.0, 0.0)) == 0.0
    np.testing.assert_array_equal(np.asarray(stepsize.raw_step(jnp.asarray([0.2, 0.5]), 10, jnp.asarray([2.0, 0.0]))), [0.01, 0.0])
    # the raw-ratio rule on a silent unsprung path: both steps 0
    assert StepSize.of(0.2, ScalarRule(sprung_raw_ratio=2.0), n_taps=10, power=np.array([2.0, 0.0])).values == (0.0, 0.2)


def test_stepsize_values_and_channels():
    for bad in ((0.1, -0.2), (0.1, float("nan")), (0.1,), (0.1, float("inf"))):
        with pytest.raises(ValueError, match="StepSize"):
            StepSize(bad)
    three = StepSize((0.1, 0.2, 0.3), ("front", "rear", "body"))  # more channels: more names
    np.testing.assert_allclose(three.raw(10, np.array([1.0, 2.0, 4.0])), [0.01, 0.01, 0.0075])
    assert StepSize.of({"front": 0.1, "rear": 0.2, "body": 0.3}, names=three.names) == three
    with pytest.raises(ValueError, match="one by one"):
        StepSize.of(0.1, names=three.names)


# --------------------------------------------------------------------------- sweep -> best.yaml -> rig
FS = 1000.0
L_ID, N_CTRL, DELAY = 64, 96, 20
MU_ID, MU_CTRL, RAW_RATIO = 0.3, 0.1, 2.0
SWEEP = {
    "name": "stepsize_path",
    "stage": "control",
    "plant": {"preset": "thesis"},
    "fs": FS,
    "duration_s": 4,
    "id": {"excitation": {"filters": [{"order": 4, "cutoff_hz": 60}], "rms": 0.05}, "n_taps": L_ID,
           "mu_normalized": MU_ID, "duration_s": 3, "validation_s": 1},
    "control": {"desired": {"filters": [{"order": 4, "cutoff_hz": 50}], "rms": 0.05, "plant_method": "zoh"},
                "variant": "fxlms", "n_taps": N_CTRL, "delay": DELAY, "mu_normalized": MU_CTRL,
                "mu_ratio_sprung_raw": RAW_RATIO},
    "metric": {"name": "rms_error_pct_max", "goal": "minimize"},
}


@pytest.fixture(scope="module")
def path_run(tmp_path_factory):
    """The sweep, its best.yaml, and a rig run of it, with every ``raw_step`` call recorded."""
    from qcar_jax.sweep import parse_sweep, run_sweep, write_outputs

    calls = []
    real = stepsize.raw_step

    def spy(mu_n, n_taps, power, normalization_power=None, *, nlms=False):
        out = real(mu_n, n_taps, power, normalization_power, nlms=nlms)
        calls.append({"mu_n": np.array(mu_n, float), "n_taps": n_taps, "power": np.array(power, float),
                      "nlms": nlms, "raw": np.array(out, float)})
        return out

    mp = pytest.MonkeyPatch()
    mp.setattr(stepsize, "raw_step", spy)
    try:
        tmp = tmp_path_factory.mktemp("stepsize_path")
        sweep = parse_sweep(yaml.safe_load(yaml.safe_dump(SWEEP)), base_dir=str(tmp))
        result = run_sweep(sweep)
        write_outputs(result, str(tmp / "sweep"), plots=False, log=lambda *a: None)
        sweep_calls = list(calls)
        calls.clear()
        spec = rig_settings.RigSettings.from_rig(tmp / "sweep" / "best.yaml")
        desired = plant_numpy.simulated_desired(3000, FS, np.random.default_rng(5), rms=0.05)
        be = backends.SimBackend(plant_numpy.LinearQuarterCar(FS), FS, "fast")
        runner = Runner(spec, be, desired, RigOptions(ramp_s=0.2, hold_s=0.2), log_path=tmp / "rig.log")
        summary = runner.run()
        rig_calls = list(calls)
    finally:
        mp.undo()
    return {"dir": tmp / "sweep", "result": result, "spec": spec, "runner": runner, "summary": summary,
            "sweep_calls": sweep_calls, "rig_calls": rig_calls}


def test_sweep_raw_steps_are_mu_n_over_l_p(path_run):
    rows = path_run["result"].rows
    pf = np.array([rows["filtered_reference_power_sprung"][0], rows["filtered_reference_power_unsprung"][0]])
    mu_u = MU_CTRL / (N_CTRL * pf[1])  # by hand
    assert rows["mu_unsprung"][0] == pytest.approx(mu_u, rel=1e-12)
    assert rows["mu_sprung"][0] == pytest.approx(RAW_RATIO * mu_u, rel=1e-12)
    assert rows["mu_normalized_unsprung"][0] == MU_CTRL
    assert rows["mu_normalized_sprung"][0] == pytest.approx(RAW_RATIO * mu_u * N_CTRL * pf[0], rel=1e-12)
    # identification: μ = μ_n / (L · P_x) on both paths
    assert rows["mu_sprung"].shape == (1,)
    ctrl_calls = [c for c in path_run["sweep_calls"] if c["n_taps"] == N_CTRL and c["mu_n"].shape == (2,)]
    assert ctrl_calls and all(c["mu_n"][1] == MU_CTRL for c in ctrl_calls)
    id_calls = [c for c in path_run["sweep_calls"] if c["n_taps"] == L_ID]
    assert id_calls and all(np.all(c["mu_n"] == MU_ID) for c in id_calls)


def test_best_yaml_carries_the_mu_n_the_sweep_ran(path_run):
    best = yaml.safe_load((path_run["dir"] / "best.yaml").read_text())
    assert best["identification"]["mu_normalized"] == {"sprung": MU_ID, "unsprung": MU_ID}
    pf = best["tuned_at"]["filtered_reference_power"]
    mun = best["control"]["mu_normalized"]
    assert mun["unsprung"] == MU_CTRL
    # the raw ratio on the sweep's powers, as μ_n: 2 · (0.1 / (N P_f,u)) · N P_f,s
    assert mun["sprung"] == pytest.approx(RAW_RATIO * MU_CTRL / (N_CTRL * pf["unsprung"]) * N_CTRL * pf["sprung"], rel=1e-9)
    rows = path_run["result"].rows
    assert mun["sprung"] == pytest.approx(rows["mu_normalized_sprung"][0], rel=1e-12)
    assert path_run["spec"].control.step.values == (mun["sprung"], mun["unsprung"])
    summary = json.loads((path_run["dir"] / "summary.json").read_text())
    assert not any("mu_ratio" in n for n in summary["notes"])


def test_rig_raw_steps_are_mu_n_over_l_p_of_the_powers_it_measured(path_run):
    runner, summ, spec = path_run["runner"], path_run["summary"], path_run["spec"]
    assert summ["stop_reason"] == "completed", summ["faults"]
    p_x = runner.plan.excitation_power  # measured on the excitation the rig played
    assert 0 < p_x < 1
    raw_id = summ["mu"]["identification"]["raw"]
    for p in ("sprung", "unsprung"):
        assert raw_id[p] == pytest.approx(MU_ID / (L_ID * p_x), rel=1e-12)
    pf = summ["powers"]["filtered_reference_power"]  # measured during hold on the rig's own models
    mun = spec.control.step
    raw_c = summ["mu"]["control"]["raw"]
    for p in ("sprung", "unsprung"):
        assert pf[p] > 0
        assert raw_c[p] == pytest.approx(mun[p] / (N_CTRL * pf[p]), rel=1e-12)
    assert summ["mu"]["control"]["normalized"] == {"sprung": mun.sprung, "unsprung": MU_CTRL}
    # both came out of the one conversion: the recorded raw_step calls returned exactly these
    rig_calls = path_run["rig_calls"]
    id_call = next(c for c in rig_calls if c["n_taps"] == L_ID)
    np.testing.assert_array_equal(id_call["raw"], [raw_id["sprung"], raw_id["unsprung"]])
    assert float(id_call["power"]) == p_x
    ctrl_call = [c for c in rig_calls if c["n_taps"] == N_CTRL][-1]
    np.testing.assert_array_equal(ctrl_call["raw"], [raw_c["sprung"], raw_c["unsprung"]])
    np.testing.assert_array_equal(ctrl_call["mu_n"], [mun.sprung, MU_CTRL])
