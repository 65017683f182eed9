"""``qcar compare`` on the full car (``plant: {preset: full_car}``): the TWR row equals a direct
:func:`qcar_jax.twr_multi.iterate` on the same identification record, the FxLMS row equals
:func:`qcar_jax.fxlms_multi.control` on the same LMS models, the rig time is the quarter car's
accounting, and bad full-car keys are named. Small: 100 Hz, a 3 s road, an 8 s record."""

import copy

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from qcar_jax import fxlms_multi, lms_multi, plant, signals, twr_multi
from qcar_jax.common import channels, wiener_multi
from qcar_jax.spec.compare import FullCarCase
from qcar_jax.spec.signals import Iso8608Road
from qcar_jax.studies import compare
from qcar_jax.studies.four_post import relative_weights
from qcar_jax.sweep import signals_np

FS = 100.0
RAW = {
    "schema": "qcar-compare/1",
    "name": "fc",
    "fs": FS,
    "plant": {"preset": "full_car", "method": "zoh"},
    "identification": {"excitation": {"filters": [{"order": 2, "cutoff_hz": 40.0}], "rms": 0.05}, "duration_s": 8.0,
                       "validation_s": 2.0, "seed": 3},
    "window_s": 1.0,
    "fxlms": {"id": {"n_taps": 60, "mu_normalized": 0.25}, "passes": 2,
              "variants": [{"label": "warm", "variant": "fxlms", "n_taps": 16, "delay": 4, "mu_normalized": 0.02,
                            "mu_weighting": "relative", "init": "wiener"}]},
    "twr": {"common": {"nperseg": 128, "band_hz": [0.3, 45.0], "taper_hz": 1.0, "regularization": 1e-4, "n_iter": 3},
            "variants": [{"label": "twr", "alpha": 0.8}]},
    "cases": [{"name": "road", "desired": {"road": {"iso8608_class": "C", "speed_m_s": 20.0, "duration_s": 3.0, "seed": 2}, "fade_s": 0.4}}],
}


@pytest.fixture(scope="module")
def run():
    cfg = compare.validate(copy.deepcopy(RAW))
    return cfg, compare.run_comparison(cfg, log=lambda *a: None)


def _rig():
    return plant.discretize(plant.continuous_ss(plant.FullCarParams.full_car()), FS, "zoh")  # the JAX model (not the numpy twin)


def _desired():
    """The road's pan velocities, faded over 0.4 s (raised cosine, written out here), through the zoh model."""
    u = signals_np.road_velocity(Iso8608Road(speed_m_s=20.0, duration_s=3.0, iso8608_class="C", seed=2), FS, plant.FullCarParams.full_car())
    nf = 40
    ramp = 0.5 - 0.5 * np.cos(np.pi * np.arange(nf) / nf)
    u = np.array(u, float)
    u[:nf] *= ramp[:, None]
    u[-nf:] *= ramp[::-1, None]
    return np.asarray(plant.simulate(_rig(), jnp.asarray(u)))


def _record(case, dss):
    idc = case.identification
    sos = signals.cascade_sos(idc.excitation.filter_dicts(), FS)
    n = round(idc.duration_s * FS)
    _, u, y = twr_multi.identify_frf(jax.random.PRNGKey(idc.seed), dss, n, sos, idc.excitation.rms, 128)
    return np.asarray(u), np.asarray(y)


def test_full_car_twr_row_is_twr_multi_iterate_on_the_same_record(run):
    cfg, res = run
    case = cfg.cases[0]
    assert isinstance(case, FullCarCase)
    dss = _rig()
    u, y = _record(case, dss)
    desired = _desired()
    est = twr_multi.h1_estimate(u, y, FS, 128)
    gain = twr_multi.inverse_gain(est.frf, est.freqs_hz, weights=relative_weights(desired), band_hz=(0.3, 45.0),
                                  regularization=1e-4, taper_hz=1.0)
    direct = twr_multi.iterate(dss, desired, twr_multi.inverse_kernel(gain, 128), alpha=0.8, n_iter=3)
    row = res["cases"][0]["twr"][0]
    ref = np.asarray(direct.rms_error_pct)
    assert ref.shape == (3, 8) and ref[-1].max() < ref[0].min()  # it learns on every channel
    np.testing.assert_allclose(row["rms_error_pct"], ref, rtol=1e-9)
    # the rig time: identification + n × playback
    np.testing.assert_allclose(row["rig_time_s"], 8.0 + 3.0 * np.arange(1, 4), rtol=0, atol=1e-12)


def test_full_car_fxlms_row_is_fxlms_multi_on_the_same_models(run):
    cfg, res = run
    dss = _rig()
    u, y = _record(cfg.cases[0], dss)
    models = np.asarray(lms_multi.identify(jnp.asarray(u), jnp.asarray(y),
                                           lms_multi.raw_steps(jnp.full((8,), 0.25), 60, jnp.asarray(np.mean(u**2, axis=0))), 60).weights)
    desired = _desired()
    n = desired.shape[0]
    loop = np.tile(desired, (2, 1))
    # relative steps: μ_n,o = 0.02 · r_o / max r, r_o = P_f,o / P̄_o (P_f,o: the power of output o's filtered references)
    f = fxlms_multi.filtered_references(models, loop @ channels.reference_mix("unsprung", plant.FULL_CAR_OUTPUTS))
    ratio = np.sum(np.mean(np.asarray(f) ** 2, axis=0), axis=(1, 2)) / np.mean(desired**2, axis=0)
    mu_n = 0.02 * ratio / ratio.max()
    w0 = wiener_multi.warm_start(models, desired, 16, 4)  # init: wiener on the models and the record
    direct = fxlms_multi.control(loop, dss, models, 16, 4, mu_normalized=mu_n, variant="fxlms", w0=w0)
    e, dd = np.asarray(direct.error), np.asarray(direct.desired_delayed)
    ref = np.stack([100 * np.sqrt(np.mean(e[k * n:(k + 1) * n] ** 2, axis=0) / np.mean(dd[k * n:(k + 1) * n] ** 2, axis=0))
                    for k in range(2)])
    row = res["cases"][0]["fxlms"]["variants"][0]
    np.testing.assert_allclose(row["mu_normalized"], mu_n, rtol=1e-9)
    np.testing.assert_allclose(row["pass_rms_error_pct"], ref, rtol=1e-9)
    np.testing.assert_allclose(row["final_weights"], np.asarray(direct.weights), rtol=1e-9, atol=1e-12)
    # identification + validation + k passes
    np.testing.assert_allclose(row["pass_rig_time_s"], 8.0 + 2.0 + 3.0 * np.arange(1, 3), rtol=0, atol=1e-12)
    # the multi-channel Wiener floor on the true plant: below what the controller reaches
    assert np.all(row["wiener_floor_pct"] <= row["pass_rms_error_pct"][-1])


def test_full_car_report_names_every_channel(run):
    _, res = run
    md = compare.markdown(res)
    assert "↳ Wiener floor (N=16, Δ=4)" in md and "| twr | 17 |" in md and "| warm | 16 |" in md
    assert all(f" {c} |" in md for c in plant.FULL_CAR_OUTPUTS)


@pytest.mark.parametrize("mutate, key", [
    (lambda r: r["fxlms"]["variants"][0].update(reference="wheels"), "fxlms.variants[0].reference"),
    (lambda r: r["fxlms"]["variants"][0].update(mu_normalized={"unsprung_xx": 0.1}), "mu_normalized.unsprung_xx"),
    (lambda r: r["fxlms"]["variants"][0].update(power_normalization={"floor": 1.0}), "fxlms.variants[0].power_normalization"),
    (lambda r: r["twr"]["common"].update(alpah=1.0), "twr.common.alpah"),
    (lambda r: r["twr"]["variants"][0].update(weights="both"), "twr.variants[0].weights"),
    (lambda r: r["twr"]["variants"][0].update(seed=1), "identification"),
    (lambda r: r["identification"].update(mode="together"), "identification.mode"),
    (lambda r: r["identification"].update(gap_s=1.0), "identification.gap_s"),
    (lambda r: r["cases"][0].update(plant={"drift": {"k_s": -0.1, "duration_s": 10.0}}), "cases[0].plant.drift"),
    (lambda r: r["cases"][0].update(new_recording={"desired": {}}), "cases[0].new_recording"),
    (lambda r: r["cases"][0]["desired"]["road"].update(speed_m_s=-1), "cases[0].desired.road.speed_m_s"),
    (lambda r: r["cases"][0]["desired"].update(fade_s=2.0), "cases[0].desired.fade_s"),
    (lambda r: r["cases"][0].update(plant={"preset": "lorry"}), "cases[0].plant.preset"),
])
def test_bad_full_car_keys_are_named(mutate, key):
    raw = copy.deepcopy(RAW)
    mutate(raw)
    with pytest.raises(ValueError, match=key.replace("[", r"\[").replace("]", r"\]").replace(".", r"\.")):
        compare.validate(raw)


def test_shipped_four_post_file_validates():
    import os

    cfg = compare.load(os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "sweeps", "compare_four_post.yaml"))
    (c,) = cfg.cases
    assert isinstance(c, FullCarCase) and c.desired.iso8608_class == "C" and c.desired.speed_m_s == 20.0 and c.fade_s == 1.0
    assert [v.init for v in c.fxlms.variants] == ["zeros", "wiener"] and [v.alpha for v in c.twr] == [1.0, 0.5]
    q = compare.apply_quick(cfg).cases[0]  # --quick shrinks the full-car case too
    assert (q.desired.duration_s, q.identification.duration_s, q.fxlms.passes, q.twr[0].n_iter, q.twr[0].nperseg) == (4.0, 8.0, 3, 3, 512)
