"""The notebooks run top to bottom in fast mode, and match their reviewable sources.

Each notebook is executed by ``notebooks/_run.py`` (the one home of that code, shared with
``python -m benchmarks.notebooks``): nbclient, a fresh kernel of *this* interpreter (a kernel spec
in a temporary directory pointing at ``sys.executable``, so no installed Jupyter kernel is needed
or used), ``QCAR_FAST=1``, ``MPLBACKEND=Agg`` and a temporary ``TMPDIR``. After the notebook's
own cells the test appends one cell of checks against independent references (the state-space
model's FRF, the least-squares Wiener floors, the rig-settings validator, the rig runner's own
summary); ``_run.py`` then draws every figure, so a plot that fails to render fails the test. The
timings (wall and CPU, kernel plus its subprocesses) are printed; their 3-minute budget (issue 8)
is measured by ``python -m benchmarks.notebooks``, not asserted here.
"""

from __future__ import annotations

import importlib.util
import pathlib

import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")
pytest.importorskip("ipykernel")

ROOT = pathlib.Path(__file__).resolve().parents[1]
NB_DIR = ROOT / "notebooks"


def _load(name: str, filename: str):
    spec = importlib.util.spec_from_file_location(name, NB_DIR / filename)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


_build = _load("qcar_notebooks_build", "_build.py")
_run = _load("qcar_notebooks_run", "_run.py")

NOTEBOOKS = [s.stem for s in _build.sources()]

# Checks appended to each notebook (they run in the notebook's namespace, after its cells).
CHECKS = {
    "01_plant_and_identification": """
import numpy as _np
# the kept model reproduces the state-space FRF over the excited band (independent: plant.frequency_response)
assert not sweep["diverged"][best].any()
assert _np.median(err_db[:, 1]) < -25.0, _np.median(err_db[:, 1])   # unsprung: fast mode measured about -49 dB
assert _np.median(err_db[:, 0]) < -15.0, _np.median(err_db[:, 0])   # sprung (150-tap truncation): about -25 dB
# no frozen model beats the least-squares floor (numpy QR), and the kept one is within 2x of it
_ok = ~sweep["diverged"].any(axis=1)
assert _np.all(sweep["frozen_pct"][_ok] >= floor.rms_error_pct * (1 - 1e-6)), (sweep["frozen_pct"], floor.rms_error_pct)
assert _np.all(ratio_to_floor[best] < 2.0), ratio_to_floor[best]   # fast mode: measured 1.10 / 1.70
assert sweep["diverged"][-1].all()  # mu_n = 1.5 is beyond the stability limit
# a vmapped grid point equals a single identify_plant call of the same step
_one = lms.identify_plant(x, y, MU_N_GRID[0] / (N_TAPS * jnp.mean(x**2)), N_TAPS)
assert _np.allclose(_np.asarray(_one.weights), sweep["weights"][0], rtol=1e-9, atol=1e-12)
""",
    "02_fxlms_convergence": """
import numpy as _np
_k0 = index[tuple(sorted(base.items()))]
assert not out["diverged"][_k0].any()
assert out["db"][_k0, 1] > 15.0, out["db"][_k0]          # unsprung error power reduced (fast mode: measured ~21 dB)
# no run's final error is far below its Wiener floor (least squares on the true plant, numpy)
_ok = ~out["diverged"].any(axis=1)
assert _np.all(out["rms_pct"][_ok] > 0.8 * wf[_ok]), (out["rms_pct"][_ok], wf[_ok])
# more taps never raise the floor (nested least-squares problems)
_f_short = configs[index[tuple(sorted(dict(base, n_taps=min(TAPS_GRID)).items()))]]["wiener_pct"]
_f_base = configs[_k0]["wiener_pct"]   # base N > min(TAPS_GRID)
assert N_TAPS > min(TAPS_GRID) and _np.all(_f_base <= _f_short * (1 + 1e-9)), (_f_short, _f_base)
# the controller inverts the unsprung path over part of the desired band
assert iq.band_hz[0] < 10.0 and iq.band_hz[1] > 30.0, iq.band_hz
""",
    "03_sweep_results": """
import math as _m
from qcar_jax.spec import rig_settings as _s
_back = _s.load(export_dir / "best.yaml")
for _p in PATHS:   # the exported unit-free steps are the picked row's
    assert _m.isclose(_back["control"]["mu_normalized"][_p], float(res[f"mu_normalized_{_p}"][pick]), rel_tol=1e-6)
assert pick == summary["selected"]["row"]
assert _back["control"]["delay"] == int(res["control.delay"][pick])
# the selected group is the best eligible one in the heatmap data (independent of summary.json's ranking)
_vals = [v for v in gval.values() if _m.isfinite(v)]
assert _m.isclose(summary["selected"][summary["selection"]["aggregate"]], min(_vals), rel_tol=1e-8)  # results.csv holds 9 significant digits (<= 5e-9 relative)
assert rig["stop_reason"] == "completed", rig["stop_reason"]
assert rig["metrics_flat"]["rms_error_pct_unsprung"] < 60.0, rig["metrics_flat"]
""",
    "04_four_post": """
import numpy as _np
# the FRF matrix plotted = C (jωI − A)⁻¹ B + D of the same state space, by numpy per frequency
_A, _B, _C, _D = (_np.asarray(m) for m in css_np)
_ref = _np.stack([_C @ _np.linalg.solve(2j * _np.pi * f * _np.eye(_A.shape[0]) - _A, _B) + _D for f in freqs])
assert _np.allclose(H, _ref, rtol=0, atol=1e-9 * _np.abs(H).max()), _np.abs(H - _ref).max()
# 7 modes: the body's three below 2 Hz, four wheel hops 10-12 Hz
_m = plant.full_car_modes(params)
assert len(_m) == 7 and sorted(x["natural_hz"] < 2.0 for x in _m) == [False] * 4 + [True] * 3
# the 32 models: a path's validation error is its own contribution's (direct numpy convolution, one path)
_c = _np.convolve(u_val[:, 0], models[4, 0])[: u_val.shape[0]]
_ref = 100 * _np.sqrt(_np.mean((contrib[:, 4, 0] - _c) ** 2) / _np.mean(contrib[:, 4, 0] ** 2))
assert _np.isclose(path_pct[4, 0], _ref, rtol=1e-9), (path_pct[4, 0], _ref)
assert path_pct.max() < 10.0, path_pct.max()   # fast mode: measured <= 5.7 %
# FxLMS: finite, near its floor (the least-squares fixed controller on the true plant, numpy)
assert not last["diverged_any"] and _np.all(fx_pct > 0.8 * fl.rms_error_pct) and _np.all(fx_pct < 3.0 * fl.rms_error_pct), (fx_pct, fl.rms_error_pct)
# TWR: every channel better after the last playback than after the first
assert _np.all(twr_pct[-1] < twr_pct[0]) and not bool(tw.diverged), twr_pct
""",
}
MIN_FIGURES = {"01_plant_and_identification": 4, "02_fxlms_convergence": 4, "03_sweep_results": 2, "04_four_post": 4}

@pytest.fixture(scope="module")
def kernel_specs(tmp_path_factory):
    """A kernel spec manager that knows exactly one kernel, ``python3`` = this interpreter."""
    return _run.kernel_specs(tmp_path_factory.mktemp("kernels"))


@pytest.fixture(scope="module")
def timings():
    out: dict[str, dict] = {}
    yield out
    if out:
        wall = sum(t["wall_s"] for t in out.values())
        cpu = sum(t["cpu_s"] for t in out.values())
        print(
            f"\nnotebooks (fast mode): {wall:.1f} s wall, {cpu:.1f} s CPU in total; "
            + ", ".join(f"{k[:2]} {t['wall_s']:.1f} s / {t['cpu_s']:.1f} s" for k, t in out.items())
        )


def test_notebooks_match_their_sources_and_carry_no_outputs():
    assert NOTEBOOKS == ["01_plant_and_identification", "02_fxlms_convergence", "03_sweep_results", "04_four_post"]
    for src in _build.sources():
        path = _build.target(src)
        assert path.exists(), f"{path.name} missing: run python notebooks/_build.py"
        assert path.read_text(encoding="utf-8") == _build.build(src), (
            f"{path.name} is stale: run python notebooks/_build.py"
        )
        nb = nbformat.read(path, as_version=4)
        nbformat.validate(nb)
        code = [c for c in nb.cells if c.cell_type == "code"]
        assert all(not c.outputs and c.execution_count is None for c in code)
        assert "parameters" in code[0].metadata.get("tags", []), (
            "the first code cell is the parameters cell"
        )
        assert "QCAR_FAST" in code[0].source


def test_parse_percent_format():
    cells = _build.parse(
        'header\n# %% [markdown]\n# # Title\n#\n# text\n\n# %% tags=["parameters"]\nA = 1\n\n# %%\nprint(A)\n'
    )
    assert cells == [
        {"cell_type": "markdown", "source": "# Title\n\ntext", "tags": []},
        {"cell_type": "code", "source": "A = 1", "tags": ["parameters"]},
        {"cell_type": "code", "source": "print(A)", "tags": []},
    ]
    with pytest.raises(ValueError, match="not a comment"):
        _build.parse("# %% [markdown]\nx = 1\n")


@pytest.mark.parametrize("name", NOTEBOOKS)
def test_notebook_runs_in_fast_mode(name, kernel_specs, timings, tmp_path):
    run = _run.execute(name, tmp_path, kernel_specs, extra_cells=(CHECKS[name],))
    timings[name] = {"wall_s": run.wall_s, "cpu_s": run.cpu_s}
    print(f"{name}: {run.wall_s:.1f} s wall, {run.cpu_s:.1f} s CPU, {run.figures} figures")
    assert run.figures >= MIN_FIGURES[name]
    errors = [
        o
        for c in run.notebook.cells
        if c.cell_type == "code"
        for o in c.outputs
        if o.get("output_type") == "error"
    ]
    assert not errors
