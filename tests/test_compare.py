"""``qcar compare``: end to end on a small case, and bad input → exit 2 with the key named."""

import json
import os

import numpy as np
import pytest
import yaml
from PIL import Image

from qcar_jax.cli import main
from qcar_jax.spec.signals import Butterworth
from qcar_jax.spec.twr import TwrSettings
from qcar_jax.studies import compare

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

SMALL = {
    "schema": "qcar-compare/1",
    "name": "small",
    "identification": {"excitation": {"filters": [{"order": 4, "cutoff_hz": 60.0}], "rms": 0.05}, "duration_s": 6.0, "seed": 0},
    "window_s": 0.5,
    "fxlms": {
        "id": {"n_taps": 64, "mu_normalized": 0.2},
        "passes": 3,
        "variants": [{"label": "fx", "variant": "fxlms", "n_taps": 64, "delay": 20, "mu_normalized": 0.05}],
    },
    "twr": {"common": {"nperseg": 512, "band_hz": [1.0, 150.0], "n_iter": 3}, "variants": [{"label": "twr", "alpha": 1.0}]},
    "cases": [
        {"name": "gen", "desired": {"generate": {"filters": [{"order": 4, "cutoff_hz": 40.0}], "duration_s": 2.0, "fade_s": 0.2}}},
        {"name": "file", "desired": {"file": "desired.npy"}},
    ],
}


@pytest.fixture(scope="module")
def small_run(tmp_path_factory):
    d = tmp_path_factory.mktemp("cmp")
    # a desired response from a file: the rig's own response to shaped noise (reachable)
    import jax

    from qcar_jax import plant, signals

    rig = plant.discretize(plant.continuous_ss(plant.QuarterCarParams.thesis()), 1000.0, "tustin")
    u = signals.band_limited_noise(jax.random.PRNGKey(9), 2000, [{"order": 4, "cutoff_hz": 30.0}], 0.05, 1000.0)
    np.save(d / "desired.npy", np.asarray(plant.simulate(rig, u), float))
    (d / "small.yaml").write_text(yaml.safe_dump(SMALL))
    out = d / "out"
    rc = main(["compare", str(d / "small.yaml"), "--out", str(out), "--quick"])
    return rc, out


def test_compare_runs_end_to_end(small_run, capsys):
    rc, out = small_run
    assert rc == 0
    res = json.loads((out / "compare.json").read_text())
    assert [c["name"] for c in res["cases"]] == ["gen", "file"]
    for c in res["cases"]:
        tw = c["twr"][0]
        fx = c["fxlms"]["variants"][0]
        rec = c["record_s"]
        assert rec == 2.0 and c["id_s"] == 6.0
        # rig time bookkeeping: identification + n × playback; identification + the models'
        # validation segment (10 s by default) + passes × record
        assert c["validation_s"] == 10.0
        np.testing.assert_allclose(tw["rig_time_s"], [6.0 + rec, 6.0 + 2 * rec, 6.0 + 3 * rec])
        np.testing.assert_allclose(fx["pass_rig_time_s"], [16.0 + rec, 16.0 + 2 * rec, 16.0 + 3 * rec])
        val = np.asarray(c["fxlms"]["models_validation_rms_error_pct"])
        assert val.shape == (2,) and np.all(np.isfinite(val)) and np.all(val > 0)
        np.testing.assert_allclose(np.diff(fx["window_rig_time_s"]), 0.5)
        tp = np.asarray(tw["rms_error_pct"])
        assert tp.shape == (3, 2) and np.all(np.isfinite(tp))
        assert tp[-1, 1] < tp[0, 1] and tp[-1, 1] < 10.0  # the iteration corrects the reference path
        fp = np.asarray(fx["pass_rms_error_pct"])
        assert fp.shape == (3, 2) and np.all(np.isfinite(fp)) and not fx["diverged"]
        assert fp[-1, 1] < 100.0
        s = c["summary"]
        assert s["per_pass"][0]["twr_pct_unsprung"] == pytest.approx(tp[0, 1])
        assert {r["threshold_pct"] for r in s["thresholds"]} == {20, 10, 5, 2, 1}
    md = (out / "compare.md").read_text()
    assert "| twr |" in md and "| fx |" in md and "Same rig-time budget" in md
    with Image.open(out / "compare.png") as im:
        assert im.size[0] > 800 and im.size[1] > 500


def test_shipped_yaml_validates():
    cfg = compare.load(os.path.join(ROOT, "sweeps", "compare_thesis.yaml"))
    names = [c.name for c in cfg.cases]
    assert names[:3] == ["thesis_simulation", "rig_15hz", "rig_30hz"]
    rig15 = cfg.cases[1]
    assert rig15.desired.lowpass == (Butterworth(4, 15.0),) and rig15.desired.lowpass_dicts() == [{"order": 4, "cutoff_hz": 15.0}]
    assert rig15.fxlms.variants[0].n_taps == 1700  # case override of the top-level list
    assert cfg.cases[3].twr[0].config.n_iter == 3  # merged override inside twr.common
    assert all(v.config.id_duration_s == 60.0 for c in cfg.cases for v in c.twr)
    # the identification is TWR's: its defaults are TwrSettings'
    assert cfg.cases[0].identification.excitation == TwrSettings().excitation
    # --quick shrinks a copy (frozen values): records, passes, playbacks, FRF resolution
    q = compare.apply_quick(cfg)
    assert q.cases[0].identification.duration_s == 8.0 and cfg.cases[0].identification.duration_s == 60.0
    assert q.cases[0].desired.duration_s == 4.0 and q.cases[0].desired.fade_s == pytest.approx(0.4)
    assert q.cases[0].fxlms.passes == 3 and q.window_s == 1.0
    tq = q.cases[0].twr[0].config
    assert (tq.nperseg, tq.noverlap, tq.n_iter, tq.id_duration_s) == (512, 256, 3, 8.0)


def _bad(tmp_path, mutate):
    raw = json.loads(json.dumps(SMALL))
    mutate(raw)
    np.save(tmp_path / "desired.npy", np.zeros((100, 2)))
    return raw


@pytest.mark.parametrize(
    "mutate, key",
    [
        (lambda r: r.update(bogus=1), "bogus"),
        (lambda r: r["cases"][0]["desired"]["generate"].update(cutof=1), "cutof"),
        (lambda r: r["twr"]["variants"][0].update(alpha=-1), "alpha"),
        (lambda r: r["twr"]["variants"][0].update(seed=3), "identification"),
        (lambda r: r["fxlms"]["variants"][0].update(variant="magic"), "variant"),
        (lambda r: r["fxlms"]["variants"][0].update(delay=-1), "delay"),
        (lambda r: r["identification"].update(duration_s=0), "duration_s"),
        (lambda r: r["cases"][1]["desired"].update(file="nope.npy"), "desired.file"),
        (lambda r: r["cases"][0]["desired"].update(file="desired.npy"), "exactly one"),
        (lambda r: r["cases"][1].update(name="gen"), "name"),
        (lambda r: r["cases"][0]["desired"]["generate"].update(source="road"), "source"),
        (lambda r: r.update(cases=[]), "cases"),
    ],
)
def test_bad_input_names_the_key(tmp_path, mutate, key):
    raw = _bad(tmp_path, mutate)
    with pytest.raises(ValueError, match=key):
        compare.validate(raw, base_dir=str(tmp_path))


def test_bad_input_exits_2_and_writes_nothing(tmp_path, capsys):
    raw = _bad(tmp_path, lambda r: r["twr"]["common"].update(nperseg=3))
    (tmp_path / "bad.yaml").write_text(yaml.safe_dump(raw))
    out = tmp_path / "out"
    assert main(["compare", str(tmp_path / "bad.yaml"), "--out", str(out)]) == 2
    assert "nperseg" in capsys.readouterr().err
    assert not out.exists()
    # a desired file of the wrong shape is caught when read
    np.save(tmp_path / "desired.npy", np.zeros((100, 3)))
    (tmp_path / "ok.yaml").write_text(yaml.safe_dump({**SMALL, "cases": [SMALL["cases"][1]]}))
    assert main(["compare", str(tmp_path / "ok.yaml"), "--out", str(out)]) == 2
    assert "desired.file" in capsys.readouterr().err
    assert not out.exists()
    assert main(["compare", str(tmp_path / "missing.yaml")]) == 2
