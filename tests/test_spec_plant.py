"""spec.plant / spec.signals: the plant and signal-source settings as frozen values, and the
one place that turns them into model parameters and signals (sweep.signals_np)."""

import dataclasses

import numpy as np
import pytest
import scipy.signal

from qcar_jax.common import plant_numpy
from qcar_jax.spec.plant import PlantSpec
from qcar_jax.spec.signals import (
    Butterworth,
    RecordedDesired,
    RecordedExcitation,
    RoadDesired,
    ShapedNoise,
    desired_spec,
    excitation_spec,
)
from qcar_jax.sweep import signals_np
from qcar_jax.sweep.config import PLANT, parse_sweep

FS = 1000.0
THESIS = {"m_s": 244.9398798, "m_u": 40.8233133, "k_s": 259187.71616478503, "k_u": 1295938.580823925, "c_s": 6374.218473471468}


def test_plant_section_defaults_are_plantspec():
    d = dataclasses.asdict(PlantSpec())
    for k, v in PLANT.fields.items():
        assert v.default == d[k], k
    s = parse_sweep({"name": "p", "stage": "id", "plant": {"k_s": 2.0e5, "zeta": 0.3}})
    p = PlantSpec.from_mapping(s.config["plant"])
    assert p == PlantSpec(k_s=2.0e5, zeta=0.3) and p.effects is None
    with pytest.raises(dataclasses.FrozenInstanceError):
        p.k_s = 1.0


def test_plant_params_overrides_and_zeta_by_hand():
    assert signals_np.plant_params(PlantSpec()).as_dict() == pytest.approx(THESIS, rel=1e-12)
    pp = signals_np.plant_params(PlantSpec(k_s=2.0e5, zeta=0.3))
    assert pp.k_s == 2.0e5 and pp.m_s == THESIS["m_s"]
    assert pp.c_s == pytest.approx(2 * 0.3 * np.sqrt(2.0e5 * THESIS["m_s"]), rel=1e-12)
    pp = signals_np.plant_params(PlantSpec(preset=None, m_s=1.0, m_u=2.0, k_s=3.0, k_u=4.0, c_s=5.0))
    assert pp.as_dict() == {"m_s": 1.0, "m_u": 2.0, "k_s": 3.0, "k_u": 4.0, "c_s": 5.0}
    # the rig: tustin behind the input delay
    p = PlantSpec(method="tustin", input_delay_samples=2)
    A, B, C, D = signals_np.rig_matrices(p, FS)
    u = np.zeros(20)
    u[0] = 1.0
    y = signals_np.simulate((A, B, C, D), u)
    y0 = signals_np.simulate(signals_np.discrete_matrices(signals_np.plant_params(p), FS, "tustin"), u)
    scale = np.max(np.abs(y0))
    np.testing.assert_allclose(y[2:], y0[:-2], atol=1e-12 * scale)
    np.testing.assert_allclose(y[:2], 0.0, atol=1e-12 * scale)  # (ss2tf + lfilter: rounding only)
    assert np.max(np.abs(y[2:4])) > 1e-3 * scale


def test_signal_sources_from_the_sweeps_mappings(tmp_path):
    assert excitation_spec({"filters": [{"order": 4, "cutoff_hz": 60.0, "btype": "low"}], "rms": 0.05}) == \
        ShapedNoise((Butterworth(4, 60.0, "low"),), 0.05)
    assert excitation_spec({"file": "/x.csv", "column": "u", "scale": 2.0, "n_samples": 9}) == RecordedExcitation("/x.csv", "u", 2.0, 9)
    assert desired_spec({"filters": [{"order": 2, "cutoff_hz": 15.0}], "rms": 0.1, "plant_method": "tustin"}) == \
        RoadDesired(ShapedNoise((Butterworth(2, 15.0),), 0.1), "tustin")
    assert desired_spec({"file": "/d.csv", "columns": ["a", "b"], "scale": 1.0}) == RecordedDesired("/d.csv", ("a", "b"), 1.0, None)


def test_desired_response_road_and_recorded(tmp_path):
    p = PlantSpec()
    des = RoadDesired(ShapedNoise((Butterworth(4, 50.0),), 0.05), "zoh")
    d = signals_np.desired_response(des, p, 3, 2000, FS)
    # by hand: numpy noise stream (3, 1) → 4th-order 50 Hz Butterworth → RMS 0.05 → ZOH plant (no delay)
    w = np.random.default_rng([3, signals_np.STREAM_DESIRED]).standard_normal(2000)
    road = scipy.signal.sosfilt(scipy.signal.butter(4, 50.0, fs=FS, output="sos"), w)
    road *= 0.05 / np.sqrt(np.mean(road**2))
    A, B, C, D = plant_numpy.continuous_ss(signals_np.plant_params(p).as_dict())
    _, y, _ = scipy.signal.dlsim(scipy.signal.cont2discrete((A, B, C, D), 1 / FS, method="zoh")[:4] + (1 / FS,), road)
    np.testing.assert_allclose(d, y, rtol=1e-7, atol=1e-9 * np.max(np.abs(y)))
    arr = np.random.default_rng(0).normal(size=(50, 2))
    np.save(tmp_path / "d.npy", arr)
    rec = signals_np.desired_response(RecordedDesired(str(tmp_path / "d.npy"), scale=2.0), p, 0, 30, FS)
    np.testing.assert_allclose(rec, 2.0 * arr[:30])
    np.save(tmp_path / "x.npy", arr[:, 0])
    x = signals_np.excitation(RecordedExcitation(str(tmp_path / "x.npy"), scale=0.5), 0, 0, 40, FS, "id.excitation.file")
    np.testing.assert_allclose(x, 0.5 * arr[:40, 0])
