"""The benchmark's peers and its README table (no timing here: the numbers are benchmarks')."""

from __future__ import annotations

import copy
import json

import numpy as np
import pytest

from benchmarks import baselines, readme_table

needs_numba = pytest.mark.skipif(baselines.numba is None, reason="numba not installed (bench extra)")


@needs_numba
def test_parallel_numba_equals_serial_and_numpy_lms():
    rng = np.random.default_rng(3)
    n, L = 400, 12
    x = rng.standard_normal(n)
    d = np.convolve(x, rng.standard_normal(5))[:n]
    mus = np.array([0.001, 0.004, 0.01, 0.02, 0.03, 0.05, 0.002])
    W_s, E_s = baselines.lms_numba(x, d, mus, L)
    W_p, E_p = baselines.lms_numba(x, d, mus, L, parallel=True)
    np.testing.assert_allclose(W_p, W_s, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(E_p, E_s, rtol=1e-12, atol=1e-14)
    for c in (0, 3, 6):
        W_n, e_n = baselines.lms_numpy(x, d, mus[c], L)
        np.testing.assert_allclose(W_p[c], W_n, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(E_p[c], e_n, rtol=1e-10, atol=1e-12)


@needs_numba
def test_parallel_numba_equals_numpy_fxlms():
    rng = np.random.default_rng(4)
    n, L = 300, 10
    A = np.array([[0.9, 0.1], [-0.2, 0.8]])
    B = np.array([[0.5], [0.1]])
    C = np.array([[1.0, 0.3], [0.2, -0.4]])
    D = np.array([[0.1], [0.05]])
    r = rng.standard_normal(n)
    f = rng.standard_normal((2, n))
    dd = rng.standard_normal((n, 2))
    mus = np.array([[0.001, 0.002], [0.002, 0.004], [0.0005, 0.006], [0.003, 0.001], [0.0, 0.003]])
    W_p, E_p = baselines.fxlms_numba(r, f, dd, A, B, C, D, L, mus, parallel=True)
    W_s, E_s = baselines.fxlms_numba(r, f, dd, A, B, C, D, L, mus)
    np.testing.assert_allclose(W_p, W_s, rtol=1e-12, atol=1e-14)
    for c in range(len(mus)):
        W_n, E_n = baselines.fxlms_numpy(r, f, dd, A, B, C, D, L, mus[c])
        np.testing.assert_allclose(W_p[c], W_n, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(E_p[c], E_n, rtol=1e-10, atol=1e-12)
    # float32 (the benchmark's precision) stays close to the float64 loop
    W32, _ = baselines.fxlms_numba(
        *(a.astype(np.float32) for a in (r, f, dd, A, B, C, D)), L, mus.astype(np.float32), parallel=True
    )
    np.testing.assert_allclose(W32, W_p, rtol=0, atol=1e-5 * np.max(np.abs(W_p)))


def _fake_results(kernel=12e6, par=3e6, ser=2e6):
    entry = {
        "label": "FxLMS at thesis rig sizes: controller 1700",
        "kernel_devices": 2,
        "kernel_config_samples_per_s": kernel,
        "numba_threads": 2,
        "numba_parallel_config_samples_per_s": par,
        "numba_serial_config_samples_per_s": ser,
        "speedup_vs_numba_parallel": kernel / par,
        "speedup_vs_numba_serial": kernel / ser,
        "fraction_of_matmul_peak": 0.37,
        "float32_metric_max_rel_diff": 3.2e-7,
        "numba_parallel_fraction_of_matmul_peak": 0.25,
        "speedup_vs_numba_parallel_at_matmul_peak": 4.0,
    }
    return {
        "quick": False,
        "created": "2026-01-02T03:04:05Z",
        "machine": {"cpu": "Test CPU 9000", "cpu_count": 2, "backend": "cpu",
                    "versions": {"jax": "0.1", "jaxlib": "0.1", "numpy": "2.0", "numba": "0.6"}},
        "load_avg": {"start": [0.5, 0.5, 0.5], "end": [0.7, 0.6, 0.5]},
        "matmul_peak": {"n": 4096, "gflops": 123.4},
        "fxlms_thesis_rig": {"kernel": []},
        "summary": {"fxlms_thesis_rig": entry, "criteria": {"fxlms_thesis_rig_256_ge_3x_numba_parallel": False}},
    }


def test_readme_table_numbers_come_from_the_results():
    block = readme_table.render(_fake_results())
    assert "12 M (2 devices)" in block and "3 M (2 threads)" in block
    assert "**4.00×**" in block and "6.00×" in block  # the parallel ratio is the headline
    assert "Test CPU 9000, 2 cores" in block and "numba 0.6" in block
    assert "[0.5, 0.5, 0.5] before" in block and "123 GFLOP/s" in block
    assert "37 %" in block and "3.2e-07" in block
    assert "**not met**" in block
    assert "25 % of the peak (FxLMS at thesis rig sizes: at most 4.0×)" in block


def test_readme_table_says_plainly_when_numba_wins():
    block = readme_table.render(_fake_results(kernel=2e6, par=3e6, ser=1.6e6))
    assert "**0.67×**" in block and "the parallel numba loop is faster" in block
    small = readme_table.render(_fake_results(kernel=3.6e6, par=3e6, ser=1.6e6))
    assert "the kernel's lead is small" in small
    # a prange that barely beat the serial loop (busy cores) is flagged
    busy = readme_table.render(_fake_results(par=2.1e6, ser=2e6))
    assert "gained little over the serial loop" in busy and "1.05×" in busy
    assert "gained little" not in readme_table.render(_fake_results(par=3.9e6, ser=2e6))


def test_readme_table_rewrites_only_the_marked_block(tmp_path, capsys):
    res = tmp_path / "results.json"
    res.write_text(json.dumps(_fake_results()))
    readme = tmp_path / "README.md"
    readme.write_text(f"# T\n\nbefore\n{readme_table.START}\nold 99× numbers\n{readme_table.END}\nafter\n")
    args = ["--results", str(res), "--readme", str(readme)]
    assert readme_table.main(args + ["--check"]) == 1
    assert readme_table.main(args) == 0
    text = readme.read_text()
    assert text.startswith("# T\n\nbefore\n") and text.endswith(f"{readme_table.END}\nafter\n")
    assert "old 99×" not in text and "**4.00×**" in text
    assert readme_table.main(args + ["--check"]) == 0
    capsys.readouterr()
    readme.write_text("no markers here\n")
    assert readme_table.main(args) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "bench-table:start" in err and "README.md" in err
    quick = _fake_results()
    quick["quick"] = True
    res.write_text(json.dumps(quick))
    assert readme_table.main(args) == 2
    assert "--allow-quick" in capsys.readouterr().err


@needs_numba
def test_parallel_numba_peers_equal_the_kernels():
    """The peers compute what the kernels compute: the benchmark's own problems (thesis plant,
    filtered references through the models, shared delay), tiny sizes, float64."""
    from benchmarks import run as bench
    from qcar_jax.kernels import fxlms_sweep, lms_sweep

    n, L, l_id, delay = 600, 24, 16, 7
    prob = bench.fxlms_problem(n, L, l_id, delay)
    mus = bench.fxlms_mus(prob, 5)
    lp = bench.lms_problem(n, 20)
    A, B, C, D = (np.asarray(m, float) for m in prob["dss"][:4])
    # contiguous copies (same values): the numba signatures compiled by the tests above are reused
    r, x, d = (np.ascontiguousarray(a) for a in (prob["r"], lp["x"], lp["d"]))
    W_p, E_p = baselines.fxlms_numba(r, prob["f"], prob["dd"], A, B, C, D, L, mus, parallel=True)
    W_k, E_k = fxlms_sweep(prob["r"], prob["desired"], prob["dss"], prob["models"], L, delay, mus, block=16, sub=4)
    scale = np.max(np.abs(W_p))
    np.testing.assert_allclose(np.asarray(W_k), W_p, rtol=0, atol=1e-10 * scale)
    np.testing.assert_allclose(np.asarray(E_k), E_p, rtol=0, atol=1e-10 * np.max(np.abs(E_p)))
    lmus = bench.lms_mus(lp, 5)
    W_p, E_p = baselines.lms_numba(x, d, lmus, 20, parallel=True)
    W_k, E_k = lms_sweep(lp["x"], lp["d"], lmus, 20, block=16, sub=4)
    np.testing.assert_allclose(np.asarray(W_k), W_p, rtol=0, atol=1e-10 * np.max(np.abs(W_p)))
    np.testing.assert_allclose(np.asarray(E_k)[..., 0] if np.ndim(E_k) == 3 else np.asarray(E_k), E_p,
                               rtol=0, atol=1e-10 * np.max(np.abs(E_p)))


def test_readme_table_renders_block_cost_and_sweep_overhead_from_the_results():
    res = _fake_results()
    assert "Block cost" not in readme_table.render(res) and "End to end" not in readme_table.render(res)
    load = {"start": [1.0, 1.0, 1.0], "end": [2.0, 2.0, 2.0]}
    res["block_cost"] = {
        "created": "2026-01-02T03:04:05Z", "load_avg": load,
        "problem": {"configs": 256, "devices": 2, "samples": 6000, "l_id": 700},
        "numba_parallel": {"config_samples_per_s": 2e6, "threads": 2},
        "blocks": [
            {"block": 24, "kernel_config_samples_per_s": 3e6, "kernel_vs_numba_parallel": 1.5,
             "gemm_only_config_samples_per_s": 5e6, "gemm_only_vs_numba_parallel": 2.5, "gemm_share_of_kernel_time": 0.6},
            {"block": 48, "kernel_config_samples_per_s": 2e6, "kernel_vs_numba_parallel": 1.0,
             "gemm_only_config_samples_per_s": 5.6e6, "gemm_only_vs_numba_parallel": 2.8, "gemm_share_of_kernel_time": 0.36},
        ],
        "filtered_references": {"conv_s": 0.05, "gemm_s": 0.005},
    }
    res["sweep_overhead"] = {
        "created": "2026-01-02T03:04:05Z", "load_avg": load, "configurations": 1024, "control_samples": 20000,
        "end_to_end_s": 100.0,
        "seconds": {"setup_s": 1.0, "identification_s": 9.0, "control_s": 60.0, "wiener_s": 20.0,
                    "traces_s": 4.0, "outputs_s": 6.0},
        "share": {"setup_s": 0.01, "identification_s": 0.09, "control_s": 0.6, "wiener_s": 0.2,
                  "traces_s": 0.04, "outputs_s": 0.06},
        "control": {"chunks": 16, "configs_per_chunk": 64, "first_chunk_s": 30.0, "config_samples_per_s": 0.34e6,
                    "vs_numba_parallel": 0.5, "config_samples_per_s_after_compile": 0.7e6,
                    "after_compile_vs_numba_parallel": 1.03},
        "numba_parallel": {"config_samples_per_s": 0.68e6},
    }
    block = readme_table.render(res)
    assert "| 24 | 3 M | 1.50× | 5 M | 2.50× | 60 % |" in block
    assert "| 48 | 2 M | 1.00× | 5.6 M | 2.80× | 36 % |" in block
    assert "would be 2.80× the parallel numba loop here (block 48): with these GEMMs, the most" in block
    assert "as one GEMM took 5.0 ms, XLA's convolution 50.0 ms" in block
    assert "load average [1.0, 1.0, 1.0] before, [2.0, 2.0, 2.0] after" in block
    assert "1024 control configurations × 20 s took 100.0 s" in block
    assert "Wiener floors 20.0 s (20 %)" in block and "control 60.0 s (60 %)" in block
    assert "16 chunks of 64" in block and "0.34 M = 0.50× the parallel numba loop (0.68 M)" in block
    assert "after the compile 0.7 M = 1.03×" in block
    # after: one chunk over every signal group, the compilations counted; the run before beside it
    before = copy.deepcopy(res["sweep_overhead"])
    before["code"] = "abc1234"
    before["compilations"] = {"count": 149, "seconds": 245.0, "largest": []}
    so = res["sweep_overhead"]
    so["control"] = {"chunks": 1, "configs_per_chunk": 1024, "groups_per_chunk": 16, "first_chunk_s": 20.0,
                     "config_samples_per_s": 1.02e6, "vs_numba_parallel": 1.5}
    so["compilations"] = {"count": 120, "seconds": 50.5, "largest": []}
    res["sweep_overhead_baseline"] = before
    block = readme_table.render(res)
    assert "1 chunk of 1024 (16 signal groups per chunk in one kernel call; the first 20.0 s, it compiles)" in block
    assert "1.02 M = 1.50× the parallel numba loop (0.68 M); XLA compiled 120 times in the sweep, 50.5 s in all." in block
    assert ("The same command on the code before (abc1234: 16 chunks of 64, one signal group each)" in block
            and "control 60.0 s at 0.34 M = 0.50× the parallel numba loop (0.68 M); XLA compiled 149 times, 245.0 s." in block)


def test_sweep_overhead_summary_splits_the_run_from_its_summary_json():
    from benchmarks import sweep_overhead

    chunks = [{"phase": "identification", "configs": 4, "samples": 1000, "seconds": 5.0},
              {"phase": "identification", "configs": 4, "samples": 1000, "seconds": 1.0}]
    chunks += [{"phase": "control", "configs": 64, "samples": 2000, "seconds": s} for s in (10.0, 2.0, 2.0)]
    summary = {"timings": {"setup_s": 1.0, "identification_s": 6.0, "control_s": 14.0, "wiener_s": 3.0,
                           "total_s": 24.0, "traces_s": 2.0, "outputs_s": 4.0},
               "engine": {"chunks": chunks}}
    out = sweep_overhead.summarize(summary, 2000, {"config_samples_per_s": 64_000.0})
    assert out["end_to_end_s"] == 30.0  # engine total + traces + outputs
    assert out["share"]["control_s"] == 14.0 / 30.0 and out["share"]["wiener_s"] == 0.1
    c = out["control"]
    assert (c["chunks"], c["configs_per_chunk"], c["first_chunk_s"], c["other_chunks_s"]) == (3, 64, 10.0, 4.0)
    assert c["config_samples_per_s"] == 3 * 64 * 2000 / 14.0
    assert c["config_samples_per_s_after_compile"] == 2 * 64 * 2000 / 4.0
    assert c["vs_numba_parallel"] == c["config_samples_per_s"] / 64_000.0
    assert c["after_compile_vs_numba_parallel"] == 2.0 * 64 * 2000 / 4.0 / 64_000.0
    assert out["identification"]["first_chunk_s"] == 5.0
    cfg = sweep_overhead.sweep_config(20.0, "runs/x")
    from qcar_jax.sweep.config import parse_sweep

    assert len(parse_sweep(cfg)) == 1024


def test_notebooks_benchmark_totals_and_readme_line_come_from_the_results():
    from benchmarks import notebooks

    per = {"01_a": {"wall_s": 20.0, "cpu_s": 15.0, "figures": 4}, "02_b": {"wall_s": 30.5, "cpu_s": 20.25, "figures": 2}}
    s = notebooks.summarize(per, budget_s=50.0)
    assert s == {"total_wall_s": 50.5, "total_cpu_s": 35.25, "budget_s": 50.0, "met": False}
    assert notebooks.summarize(per, budget_s=50.5)["met"] is True  # the budget is inclusive
    res = _fake_results()
    assert "Notebooks" not in readme_table.render(res)
    res["notebooks"] = {"created": "2026-01-02T03:04:05Z", "load_avg": {"start": [1.0, 1.0, 1.0], "end": [2.0, 2.0, 2.0]},
                        "xla_flags": "", "notebooks": per, **notebooks.summarize(per)}
    block = readme_table.render(res)
    assert ("took 50.5 s wall (35.2 s CPU): 01 20.0 s (15.0 s CPU), 02 30.5 s (20.2 s CPU); "
            "issue 8's budget of 180 s met." in block), block
    assert "XLA's default options" in block and "load average [1.0, 1.0, 1.0] before, [2.0, 2.0, 2.0] after" in block
    res["notebooks"].update(notebooks.summarize({"01_a": {"wall_s": 181.0, "cpu_s": 1.0, "figures": 1}}), xla_flags="--x=1")
    block = readme_table.render(res)
    assert "budget of 180 s **not met**" in block and "XLA_FLAGS `--x=1`" in block


def test_notebooks_benchmark_reports_a_failing_notebook_in_one_line_and_writes_nothing(tmp_path, monkeypatch, capsys):
    exceptions = pytest.importorskip("nbclient.exceptions")
    from benchmarks import notebooks

    def fail(names):
        raise exceptions.CellExecutionError("Traceback ...\n  cell 3\nNameError: name 'x' is not defined", "NameError", "x")

    monkeypatch.setattr(notebooks, "measure", fail)
    out = tmp_path / "results.json"
    assert notebooks.main(["--out", str(out)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["error: a notebook failed in fast mode: CellExecutionError: NameError: name 'x' is not defined"], err
    assert not out.exists()
