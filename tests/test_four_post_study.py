"""The four-post acceptance study (qcar study four-post-control) end to end at tiny sizes."""

import json

import numpy as np
import pytest

from qcar_jax.studies import four_post_control as four_post


def test_study_writes_per_channel_results(tmp_path):
    """Through the command that runs it (``qcar study four-post-control``, which sets float64)."""
    from qcar_jax import cli

    out = tmp_path / "fp"
    rc = cli.main(["study", "four-post-control", "--out", str(out), "--duration-s", "3", "--n-taps", "16", "--delay", "4",
                   "--model-taps", "200", "--warm-start-s", "1", "--window-s", "1"])
    assert rc == 0
    r = json.loads((out / "results.json").read_text())
    names = r["channels"]
    assert len(names) == 8 and names[0] == "sprung_fl" and names[-1] == "unsprung_rr"
    pct = np.array([r["metrics"][f"rms_error_pct_{c}"] for c in names])
    floor = np.array([r["floor_rms_error_pct"][c] for c in names])
    assert np.all(np.isfinite(pct)) and np.all(floor > 0)
    np.testing.assert_allclose([r["ratio_to_floor"][c] for c in names], pct / floor, rtol=1e-12)
    assert r["acceptance"]["max_rms_error_pct"] == pytest.approx(pct.max())
    assert r["acceptance"]["all_le_2_pct"] == bool(np.all(pct <= 2.0))
    mu = np.array([r["settings"]["mu_normalized"][c] for c in names])
    assert mu.max() == pytest.approx(0.003, rel=1e-5) and np.all(mu > 0)


def test_relative_error_steps_make_raw_steps_inverse_to_desired_power():
    pf = np.array([2.0, 8.0, 1.0])
    pbar = np.array([1.0, 2.0, 4.0])
    mu_n = four_post.relative_error_steps(0.1, pf, pbar)
    raw = mu_n / (10 * pf)
    np.testing.assert_allclose(raw * pbar, raw[0] * pbar[0])
    assert mu_n.max() == pytest.approx(0.1)


def test_bad_delay_exits_2(tmp_path, capsys):
    assert four_post.main(["--out", str(tmp_path / "x"), "--n-taps", "10", "--delay", "10"]) == 2
    assert "--delay" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


def test_an_unknown_study_is_a_usage_error(capsys):
    from qcar_jax import cli

    with pytest.raises(SystemExit) as e:
        cli.main(["study", "four-pots"])
    assert e.value.code == 2 and "invalid choice: 'four-pots'" in capsys.readouterr().err

