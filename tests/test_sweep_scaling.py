"""Sweeps beyond one device: the configuration axis sharded over 4 forced host devices equals
one device; two ``jax.distributed`` processes on 127.0.0.1 equal one process; a sweep killed
mid-run and continued with ``--resume`` ends with a byte-identical ``results.csv``; a resume
after the sweep file (or an option) changed is refused with exit status 2.

The reference for all of them is one uninterrupted in-process run of the same tiny control
sweep (ID phase + control phase, so both scans are covered). XLA's device count is fixed
when JAX starts, so the multi-device and multi-process runs are subprocesses.
"""

import csv
import json
import math
import os
import shutil
import signal
import socket
import subprocess
import sys
import time

import numpy as np
import pytest
import yaml

from qcar_jax import cli

SWEEP = {
    "name": "scaling-test",
    "stage": "control",
    "precision": "float64",
    "duration_s": 2.5,
    "id": {"n_taps": 20, "mu_normalized": 0.3, "duration_s": 1.5},
    "control": {"n_taps": 20, "delay": 5, "mu_normalized": 0.1, "mu_ratio_sprung": 0.2},
    # max_chunk 2: the 16 control configurations run as 8 chunks (4 with 4 devices)
    "engine": {"final_window": 800, "kernel": "scan", "max_chunk": 2},
    "output": {"keep_best": 1, "plots": False},
    "parameters": {
        "control.mu_normalized": {"values": [0.05, 0.1, 0.3, 60.0]},
        "control.delay": {"values": [4, 6]},
        "seed": {"values": [0, 1]},
    },
}
TIMEOUT_S = 240  # per subprocess (generous: the machine is shared); a hang fails, never blocks CI

_MAIN = "import sys; from qcar_jax.cli import main; sys.exit(main(sys.argv[1:]))"


def _env(devices: int | None = None) -> dict:
    """The subprocess environment: ``devices`` host CPU devices (None: 1, like this pytest
    process — ``qcar sweep`` would otherwise make one per core, and a resumed run must see the
    device count it was recorded with)."""
    env = dict(os.environ, JAX_PLATFORMS="cpu", MPLBACKEND="Agg")
    flags = [f for f in env.get("XLA_FLAGS", "").split() if "force_host_platform_device_count" not in f]
    flags.append(f"--xla_force_host_platform_device_count={devices or 1}")
    env["XLA_FLAGS"] = " ".join(flags)
    return env


def _qcar(args, devices=None, **kw) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-c", _MAIN, *map(str, args)], env=_env(devices),
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, **kw)


def _finish(p: subprocess.Popen) -> tuple[int, str]:
    try:
        out, _ = p.communicate(timeout=TIMEOUT_S)
    except subprocess.TimeoutExpired:
        p.kill()
        out, _ = p.communicate()
        pytest.fail(f"subprocess timed out after {TIMEOUT_S} s:\n{out[-3000:]}")
    return p.returncode, out


def _csv(path):
    with open(path, newline="") as fh:
        return list(csv.reader(fh))


def _chunks(run_dir):
    with open(os.path.join(run_dir, "summary.json")) as fh:
        return json.load(fh)["engine"]["chunks"]


def _records(run_dir):
    d = os.path.join(run_dir, "resume", "process-0")
    return sorted(f for f in os.listdir(d) if f.endswith(".npz")) if os.path.isdir(d) else []


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    import jax

    # this pytest process runs on ONE CPU device whatever ran before: start JAX's backend now,
    # before `qcar sweep` (in-process) would make one device per core (use_cpu_cores)
    assert len(jax.devices("cpu")) == 1 or "force_host_platform_device_count" in os.environ.get("XLA_FLAGS", "")
    tmp = tmp_path_factory.mktemp("scaling")
    path = tmp / "sweep.yaml"
    path.write_text(yaml.safe_dump(SWEEP, sort_keys=False))
    out = tmp / "reference"
    assert cli.main(["sweep", str(path), "--out", str(out), "--quiet"]) == 0
    assert not (out / "resume").exists()  # a finished run leaves no records
    return tmp, str(path), str(out)


def test_sharded_over_4_devices_equals_one_device(reference):
    tmp, path, ref = reference
    out = tmp / "devices4"
    script = (
        "import sys, types\n"
        "from qcar_jax.cli import main\n"
        f"rc = main(['sweep', {path!r}, '--out', {str(out)!r}, '--quiet'])\n"
        "from qcar_jax.sweep import sharding\n"
        "print('MESH', sharding.local_mesh().size, sharding.local_mesh(2).size)\n"
        "sys.exit(rc)\n"
    )
    p = subprocess.Popen([sys.executable, "-c", script], env=_env(devices=4), stdout=subprocess.PIPE,
                         stderr=subprocess.STDOUT, text=True)
    rc, log = _finish(p)
    assert rc == 0, log
    assert "MESH 4 2" in log, log  # all visible devices by default, --devices N takes the first N
    chunks = _chunks(out)
    # every chunk ran through the sharded scan on 4 devices, padded to a multiple of 4, and
    # each chunk holds 4x the one-device chunk (max_chunk applies per device)
    assert chunks and all(c["devices"] == 4 and c["padded_to"] % 4 == 0 for c in chunks), chunks
    ctl4 = [c for c in chunks if c["phase"] == "control"]
    ctl1 = [c for c in _chunks(ref) if c["phase"] == "control"]
    assert (len(ctl1), len(ctl4)) == (8, 2) and [c["configs"] for c in ctl4] == [8, 8]
    a, b = _csv(os.path.join(ref, "results.csv")), _csv(out / "results.csv")
    assert a[0] == b[0] and len(a) == len(b) == 17
    n_num = 0
    for ra, rb in zip(a[1:], b[1:]):
        for col, x, y in zip(a[0], ra, rb):
            try:
                fx, fy = float(x), float(y)
            except ValueError:
                assert x == y, col
                continue
            n_num += 1
            assert (math.isnan(fx) and math.isnan(fy)) or fx == pytest.approx(fy, rel=1e-9, abs=1e-12), (col, x, y)
    assert n_num > 16 * 20


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_two_processes_equal_one_process(reference):
    tmp, path, ref = reference
    out = tmp / "two-processes"
    port = _free_port()
    common = ["sweep", path, "--out", out, "--quiet", "--distributed", "--coordinator", f"127.0.0.1:{port}",
              "--num-processes", 2, "--distributed-timeout", 60]
    procs = [_qcar(common + ["--process-id", i]) for i in (0, 1)]
    results = [_finish(p) for p in procs]
    for rc, log in results:
        assert rc == 0, log
    with open(os.path.join(ref, "results.csv"), "rb") as fa, open(out / "results.csv", "rb") as fb:
        assert fa.read() == fb.read()
    chunks = _chunks(out)
    owners = {c["process"] for c in chunks}
    assert owners == {0, 1} and all(c["process"] == c["chunk"] % 2 for c in chunks)
    assert all(isinstance(c["seconds"], float) for c in chunks)  # the other process's timings gathered too
    assert not (out / "resume").exists()


@pytest.fixture(scope="module")
def interrupted(reference):
    """A run killed (SIGKILL) after its ID chunk and 2+ control chunks were recorded; returns
    two copies of its run directory and the number of records it left."""
    tmp, path, _ = reference
    out = tmp / "killed"
    p = _qcar(["sweep", path, "--out", out, "--quiet"])
    t0 = time.monotonic()
    while len(_records(out)) < 3:
        if p.poll() is not None or time.monotonic() - t0 > TIMEOUT_S:
            p.kill()
            pytest.fail("the sweep ended (or hung) before 3 chunks were recorded:\n" + p.communicate()[0][-3000:])
        time.sleep(0.01)
    p.send_signal(signal.SIGKILL)
    p.communicate()
    assert p.returncode == -signal.SIGKILL
    n = len(_records(out))
    assert 3 <= n < 9 and not (out / "results.csv").exists()
    copy = tmp / "killed-copy"
    shutil.copytree(out, copy)
    return str(out), str(copy), n


def test_kill_and_resume_equals_uninterrupted(reference, interrupted, capsys):
    _, path, ref = reference
    out, _, n = interrupted
    assert cli.main(["sweep", path, "--out", out, "--resume"]) == 0
    assert f"reused {n} recorded chunk(s)" in capsys.readouterr().err
    with open(os.path.join(ref, "results.csv"), "rb") as fa, open(os.path.join(out, "results.csv"), "rb") as fb:
        assert fa.read() == fb.read()
    chunks = _chunks(out)
    assert len(chunks) == 9
    # the recorded chunks were loaded, not rerun; the others were computed
    assert sum(bool(c.get("resumed")) for c in chunks) == n
    assert [bool(c.get("resumed")) for c in chunks] == [True] * n + [False] * (9 - n)
    assert not os.path.exists(os.path.join(out, "resume"))


def _snapshot(d):
    return {f: os.stat(os.path.join(r, f)).st_mtime_ns for r, _, fs in os.walk(d) for f in fs}


@pytest.mark.parametrize("change, argv, words", [
    ("file", [], "changed since the interrupted run"),
    (None, ["--max-memory", "1GB"], "--max-memory (bytes) was 2000000000"),
])
def test_resume_after_a_change_is_refused(reference, interrupted, tmp_path, capsys, change, argv, words):
    _, path, _ = reference
    _, out, n = interrupted
    before = _snapshot(out)
    edited = tmp_path / "sweep.yaml"  # the same sweep, its file edited (a different step size)
    raw = json.loads(json.dumps(SWEEP))
    if change == "file":
        raw["parameters"]["control.mu_normalized"]["values"][0] = 0.06
        edited.write_text(yaml.safe_dump(raw, sort_keys=False))
    else:
        shutil.copy(path, edited)
    assert cli.main(["sweep", str(edited), "--out", out, "--quiet", "--resume"] + argv) == 2
    err = capsys.readouterr().err
    assert words in err and "without --resume" in err, err
    assert _snapshot(out) == before and len(_records(out)) == n  # nothing touched


@pytest.mark.parametrize("argv, words", [
    (["--devices", "0"], "--devices must be >= 1"),
    (["--devices", "999"], "--devices 999: only"),
    (["--process-id", "1"], "--process-id needs --distributed"),
    # the ID phase fits (and records its chunk), the control phase does not: no records left
    (["--max-memory", "200kB"], "is too small for control"),
])
def test_bad_scaling_options_exit_2_and_nothing_written(reference, tmp_path, capsys, argv, words):
    _, path, _ = reference
    out = tmp_path / "run"
    assert cli.main(["sweep", path, "--out", str(out), "--quiet"] + argv) == 2
    assert words in capsys.readouterr().err
    assert not out.exists()


def test_multi_device_plan_fits_the_budget_per_device():
    """The plan against a brute-force search: the largest D·c whose per-device share plus
    the chunk's replicated group signals fit the budget."""
    from types import SimpleNamespace

    from qcar_jax.sweep import sharding
    from qcar_jax.sweep.chunks import plan_chunks, split_jobs

    groups = np.repeat(np.arange(6), 10)  # 60 jobs in 6 groups
    b = SimpleNamespace(groups=groups, jobs=np.arange(60), config_bytes=100, group_bytes=1000, max_chunk=1 << 30,
                        group_pure=False, kernel="scan", label="fake")
    budget = 3000
    for D in (1, 2, 4):
        size, g = sharding.plan(b, budget, 4096, D)

        def fits(c, D=D):
            need = max(len(set(groups[ch].tolist())) for ch in split_jobs(np.arange(60), D * c))
            return c * 100 + need * 1000 <= budget

        best = max(c for c in range(1, 61) if fits(c) and D * c <= 60 + D - 1)
        assert size == D * best and size % D == 0, (D, size, best)
        if D == 1:
            assert (size, g) == plan_chunks(b, budget, 4096)
    kernel = SimpleNamespace(**{**vars(b), "kernel": "fast"})
    assert sharding.plan(kernel, budget, 4096, 4) == plan_chunks(kernel, budget, 4096)  # kernels: one device


def test_distributed_arguments_from_flags_else_environment():
    from qcar_jax.sweep.distributed import resolve_args

    env = {"JAX_COORDINATOR_ADDRESS": "node1:1234", "JAX_NUM_PROCESSES": "4", "JAX_PROCESS_ID": "3"}
    assert resolve_args(environ=env) == {"coordinator_address": "node1:1234", "num_processes": 4, "process_id": 3}
    assert resolve_args("10.0.0.1:99", 2, 0, environ=env) == {"coordinator_address": "10.0.0.1:99", "num_processes": 2, "process_id": 0}
    assert resolve_args(environ={}) == {"coordinator_address": None, "num_processes": None, "process_id": None}  # auto-detect
    for kw, words in [({"coordinator": "node1"}, "HOST:PORT"), ({"num_processes": 0}, "--num-processes must be >= 1"),
                      ({"num_processes": 2, "process_id": 2}, "must be < --num-processes 2"),
                      ({"environ": {"JAX_PROCESS_ID": "x"}}, "JAX_PROCESS_ID must be an integer")]:
        with pytest.raises(ValueError, match=words):
            resolve_args(**{"environ": {}, **kw})
