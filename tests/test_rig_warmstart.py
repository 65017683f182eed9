"""control.init on the rig runner (sim backend): wiener is solved during hold from the rig's own
identified models and the desired record (off the loop thread), file starts from given weights;
a warm-started run equals a run started from those weights, its first control samples equal a
fixed-controller (μ = 0) run, and it reaches a lower error than zeros; bad input names the key."""

import subprocess
import sys

import numpy as np
import pytest

from qcar_jax.spec import rig_settings as settings
from qcar_jax.common import warmstart
from qcar_jax.rig import backends
from qcar_jax.common import plant_numpy
from qcar_jax.rig.log import STATES, read_log
from qcar_jax.rig.runner import RigOptions, Runner

FS = 1000.0
HOLD_S = 3.0  # long enough that the solve (milliseconds) ends within it: runs compared share timing


def small_settings(**control):
    s = settings.example()
    s["identification"].update(n_taps=100, duration_s=4.0)
    s["control"].update(n_taps=128, delay=30, mu_normalized={"sprung": 0.01, "unsprung": 0.05})
    s["control"].update(control)
    return settings.validate(s)


def run_sim(s, des, path, init_weights=None, **opts):
    be = backends.SimBackend(plant_numpy.LinearQuarterCar(FS), FS, "fast")
    r = Runner(s, be, des, RigOptions(hold_s=HOLD_S, **opts), log_path=path, init_weights=init_weights)
    summary = r.run()
    return r, summary, read_log(path)


def _control_rows(log):
    return np.flatnonzero(log.column("state") == STATES.index("control"))


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    d = tmp_path_factory.mktemp("warm")
    des = plant_numpy.simulated_desired(4000, FS, np.random.default_rng(11))
    out = {"desired": des}
    for init in ("zeros", "wiener"):
        out[init] = run_sim(small_settings(init=init), des, d / f"{init}.log")
    return out


def test_wiener_is_the_least_squares_controller_on_the_rigs_models(runs):
    r, summ, _ = runs["wiener"]
    assert summ["stop_reason"] == "completed" and summ["control_init"] == "wiener"
    want = warmstart.wiener_controller(r.models, runs["desired"], 128, 30, path_weights=r.mu_control)
    np.testing.assert_allclose(r.initial_controller, want, rtol=1e-12, atol=1e-15)
    assert np.any(want != 0)
    note = next(n for n in summ["notes"] if n.startswith("control.init: wiener solved"))
    assert "(0 s beyond hold_s)" in note  # the solve ended within hold: timing as a zeros run
    assert runs["zeros"][0].initial_controller is None


def test_wiener_run_equals_a_file_run_and_starts_as_a_fixed_controller(runs, tmp_path):
    r, _, log = runs["wiener"]
    w0 = r.initial_controller
    _, _, log_f = run_sim(small_settings(init="file", init_file="w.npz"), runs["desired"], tmp_path / "f.log", init_weights=w0)
    rows, rows_f = _control_rows(log), _control_rows(log_f)
    assert rows.size == rows_f.size == 4000
    # (the wiener run's hold lasts until its solve finishes, a machine-dependent number of samples;
    # the plant's residue after the hold is ~1e-13 of the signal, hence not array_equal)
    for col in ("drive_m_s", "error_sprung_g", "error_unsprung_g"):
        a, b = log.column(col)[rows], log_f.column(col)[rows_f]
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-9 * np.max(np.abs(b)), err_msg=col)
    # μ = 0: W₀ held fixed; the adapting run departs from it only by O(μ) over the first samples
    _, _, log_0 = run_sim(small_settings(init="file", init_file="w.npz", mu_normalized=0.0), runs["desired"],
                          tmp_path / "0.log", init_weights=w0)
    rows_0 = _control_rows(log_0)
    e, e0 = log.column("error_unsprung_g")[rows[:50]], log_0.column("error_unsprung_g")[rows_0[:50]]
    np.testing.assert_allclose(e[:1], e0[:1], rtol=0, atol=1e-12 * np.max(np.abs(runs["desired"][:, 1])))  # no adaptation yet
    np.testing.assert_allclose(e, e0, rtol=0, atol=1e-3 * np.max(np.abs(runs["desired"][:, 1])))
    assert np.any(log.column("drive_m_s")[rows[:50]] != 0)


def test_warm_start_reaches_a_lower_error_than_zeros(runs):
    cz = runs["zeros"][1]["metrics"]["control"]
    cw = runs["wiener"][1]["metrics"]["control"]
    # measured: sprung 58.2 -> 51.8 %, unsprung 29.5 -> 10.8 % (short run, small filters)
    for p, factor in (("sprung", 0.95), ("unsprung", 0.6)):
        assert cw[f"rms_error_pct_{p}"] < factor * cz[f"rms_error_pct_{p}"], (p, cw, cz)


def test_init_file_errors_name_the_key(tmp_path):
    des = plant_numpy.simulated_desired(4000, FS, np.random.default_rng(1))
    be = backends.SimBackend(plant_numpy.LinearQuarterCar(FS), FS, "fast")
    with pytest.raises(ValueError, match=r"^control\.init_file: init: file needs"):
        Runner(small_settings(init="file", init_file="w.npz"), be, des)
    with pytest.raises(ValueError, match=r"^control\.init_file: the weights must be 128"):
        Runner(small_settings(init="file", init_file="w.npz"), be, des, init_weights=np.zeros(5))
    with pytest.raises(ValueError, match=r"^control\.init_file: init: file needs a path"):
        small_settings(init="file")
    with pytest.raises(ValueError, match=r"^control\.init: must be one of \['zeros', 'wiener', 'file'\], got 'lsq'"):
        small_settings(init="lsq")


def test_cli_rig_init_file_relative_to_the_settings(tmp_path):
    s = small_settings(init="file", init_file="ctl.npz")
    settings.dump(s, tmp_path / "best.yaml")
    settings.dump_controller(tmp_path / "ctl.npz", np.zeros(7))
    cmd = [sys.executable, "-m", "qcar_jax.cli", "rig", "--settings", str(tmp_path / "best.yaml"), "--fast", "--quiet",
           "--duration", "3", "--log", str(tmp_path / "run")]
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert p.returncode == 2, p.stderr
    assert "ctl.npz: weights have 7 taps but control.n_taps is 128" in p.stderr and "Traceback" not in p.stderr
    assert not (tmp_path / "run").exists()
    settings.dump_controller(tmp_path / "ctl.npz", np.zeros(128))
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    assert (tmp_path / "run" / "controller.npz").exists()


def test_a_failed_wiener_solve_is_a_warm_start_fault(tmp_path, monkeypatch):
    """docs/rig-settings.md: the solve failing is a rig fault (warm_start): the run ramps down
    from hold, its summary counts the fault (it raised a KeyError making the summary before)."""
    def singular(*a, **k):
        raise np.linalg.LinAlgError("Singular matrix")

    monkeypatch.setattr(warmstart, "wiener_controller", singular)
    des = plant_numpy.simulated_desired(4000, FS, np.random.default_rng(11))
    r, summ, log = run_sim(small_settings(init="wiener"), des, tmp_path / "w.log")
    assert summ["stop_reason"] == "fault" and summ["fault_counts"]["warm_start"] == 1
    (f,) = summ["faults"]
    assert f["reason"] == "warm_start" and f["state"] == "hold" and "Singular matrix" in f["detail"]
    assert r.initial_controller is None and r.controller is None  # control never started
    st = log.column("state").astype(int)
    assert STATES.index("control") not in st and st[-1] == STATES.index("stopped")
    assert log.complete and log.end["stop_reason"] == "fault"
