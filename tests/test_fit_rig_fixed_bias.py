"""The twin's uncertainty includes what holding a parameter at its prior costs (issue 20, rig 4 of
the twin study: the valve limit 27 % off while its noise-only std said 2.3 %).

A rig with a progressive spring far from the fit's prior (spring_cubic 100 1/m², prior 400: the
rig-like default; rig 4 had 113), held at the prior: the fitted k_s/m_s is biased. Noise-free
model apart from white sensor noise, so the truth is known exactly. The reference for the bias
formula ``b = −(J_fᵀWJ_f)⁻¹J_fᵀWJ_x`` is a refit with the held value changed by 10 % (finite
difference of the fitted parameters), independent of the Jacobian.
"""

import numpy as np
import pytest

from qcar_jax.common.effects_numpy import resolve_effects
from qcar_jax.common.plant_numpy import thesis_params
from qcar_jax.studies import fit_rig
from qcar_jax.studies.fit import Recording

FS = 1000.0
PRIOR, TRUE_CUBIC = 400.0, 100.0  # [1/m²]
STRUCTURE = {"preset": "ideal", "progressive_spring": True}
P = thesis_params()
RATIOS = {"k_s/m_s": P["k_s"] / P["m_s"], "c_s/m_s": P["c_s"] / P["m_s"], "m_u/m_s": P["m_u"] / P["m_s"], "k_u/m_s": P["k_u"] / P["m_s"]}
KW = {"hold": ("spring_cubic",), "fix": ("total_mass", P["m_s"] + P["m_u"]), "max_delay": 0, "starts": 1, "adam_steps": 0,
      "segment_s": 1.0, "warmup_s": 0.6}


def _recording(cubic: float, seconds: float = 3.0, noise_g: float = 0.002, seed: int = 0) -> Recording:
    """The rig's response to a 20 Hz band-limited velocity drive (0.1 m/s rms) [G], white sensor noise added."""
    import jax
    import jax.numpy as jnp
    import scipy.signal as ss

    from qcar_jax.plant import QuarterCarParams
    from qcar_jax.sim.effects import RigEffects, make_rig

    rng = np.random.default_rng(seed)
    n = int(seconds * FS)
    u = ss.sosfilt(ss.butter(2, 20.0, fs=FS, output="sos"), rng.standard_normal(n))
    u *= 0.1 / u.std()
    eff = {k: v for k, v in resolve_effects({**STRUCTURE, "spring_cubic": cubic}).items() if k != "preset"}
    eff.update(sensor_noise=False, delay_samples=0)
    rig = make_rig(QuarterCarParams(**P), RigEffects(**eff), FS, dtype=jnp.float64)
    y = np.asarray(jax.lax.scan(lambda st, uk: rig.step(st, uk), rig.state0, jnp.asarray(u))[1])
    return Recording(u, y + noise_g * rng.standard_normal(y.shape), FS, "synthetic")


@pytest.fixture(scope="module")
def fits():
    rec = _recording(TRUE_CUBIC)
    at_prior = fit_rig.fit_rig([rec], effects={**STRUCTURE, "spring_cubic": PRIOR}, **KW)
    moved = fit_rig.fit_rig([rec], effects={**STRUCTURE, "spring_cubic": 1.1 * PRIOR}, **KW)
    return at_prior, moved


def test_total_std_covers_the_error_a_held_parameter_causes(fits):
    res, _ = fits
    v = res.parameters["k_s/m_s"]
    err = abs(v["value"] / RATIOS["k_s/m_s"] - 1.0)
    rel_noise, rel_fixed = v["std_noise"] / v["value"], v["std_fixed"] / v["value"]
    assert err > 3 * rel_noise  # the noise-only std claims a precision the held spring denies (≈ 11 σ here)
    assert err <= v["rel_std"]  # the total covers it: spring_cubic's range 100..1000 reaches 1.5x the prior
    assert v["rel_std"] == pytest.approx(np.hypot(rel_noise, rel_fixed), rel=1e-12)
    assert v["dominant_fixed"]["name"] == "spring_cubic"
    assert v["dominant_fixed"]["rel_shift"] == pytest.approx(rel_fixed, rel=1e-12)  # the one fixed parameter
    # the range: the farther end of the documented range from the prior, as a relative change
    assert fit_rig.fixed_range("spring_cubic", PRIOR) == pytest.approx(1.5)
    assert rel_fixed == pytest.approx(abs(v["sensitivity_to_fixed"]["spring_cubic"]) * 1.5, rel=1e-12)
    # linearised, the error is the sensitivity times the prior's relative error (the prior 0.75 of it above the truth)
    pred = v["sensitivity_to_fixed"]["spring_cubic"] * (1.0 - TRUE_CUBIC / PRIOR)
    assert np.log(v["value"] / RATIOS["k_s/m_s"]) == pytest.approx(pred, rel=0.1, abs=3 * rel_noise)
    assert res.parameters["spring_cubic"]["status"] == "fixed" and "hold" in res.parameters["spring_cubic"]["reason"]
    # the physical stiffness carries the same shift (k_s = (k_s/m_s) m_s, m_s from the ratios and the total mass)
    assert res.parameters["k_s"]["std_fixed"] / res.parameters["k_s"]["value"] > 0.5 * rel_fixed


def test_bias_formula_matches_a_refit_with_the_held_value_moved(fits):
    a, b = fits
    for name in fit_rig.LINEAR_RATIOS:
        fd = np.log(b.parameters[name]["value"] / a.parameters[name]["value"]) / 0.1  # per relative change of spring_cubic
        s = a.parameters[name]["sensitivity_to_fixed"]["spring_cubic"]
        # 5 % of the largest sensitivity: linearisation over a 10 % step and the refit's convergence
        assert fd == pytest.approx(s, abs=0.05 * 5e-3), (name, fd, s)
    s = a.parameters["k_s/m_s"]["sensitivity_to_fixed"]["spring_cubic"]
    fd = np.log(b.parameters["k_s/m_s"]["value"] / a.parameters["k_s/m_s"]["value"]) / 0.1
    assert abs(s) > 3e-3 and fd == pytest.approx(s, rel=0.05)


def test_hold_names_an_effect_parameter():
    with pytest.raises(ValueError, match=r"hold: 'spring' is not an effect parameter"):
        fit_rig.fit_rig([_recording(PRIOR, seconds=2.0)], effects={**STRUCTURE, "spring_cubic": PRIOR}, **{**KW, "hold": ("spring",)})
