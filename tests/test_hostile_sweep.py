"""Hostile input to the sweep side (issue 17): ``qcar sweep`` / ``tune`` / ``compare`` /
``fit-plant`` given what a careless or hostile user would give them.

Every bad input must end in exit status 2 with ONE line on stderr that names the key, file
or flag, no traceback, quickly (before any JAX compile: sizes are bounded before anything is
expanded or allocated), and nothing written. A rerun never leaves an earlier run's outputs
beside its own; a damaged resume record is set aside, not a dead end.
"""

import json
import os
import time

import numpy as np
import pytest
import yaml

from qcar_jax import cli
from qcar_jax.studies import fit
from qcar_jax.common.io import atomic_path, load_yaml_bounded, short_repr, staged_outputs

ID_SWEEP = {
    "name": "hostile",
    "stage": "id",
    "id": {"n_taps": 8, "duration_s": 0.6},
    "engine": {"final_window": 200, "kernel": "scan"},
    "output": {"keep_best": 1, "detail_s": 0.2},
    "parameters": {"id.mu_normalized": {"values": [0.1, 0.3]}},
}
CONTROL_TUNE = {
    "name": "hostile-tune",
    "stage": "control",
    "duration_s": 1.5,
    "id": {"n_taps": 48, "mu_normalized": 0.2, "duration_s": 2.0},
    "control": {"n_taps": 32, "delay": 10, "mu_normalized": 0.01, "mu_ratio_sprung": 0.05},
}
BILLION_LAUGHS = "\n".join(
    ['name: bomb', 'stage: id', 'a0: &a0 ["lol","lol","lol","lol","lol","lol","lol","lol","lol"]']
    + [f"a{i}: &a{i} [" + ",".join([f"*a{i - 1}"] * 9) + "]" for i in range(1, 9)]
    + ["description: *a8", ""])  # 709 bytes; 9**9 strings when expanded


def _write(path, obj) -> str:
    path.write_text(obj if isinstance(obj, str) else yaml.safe_dump(obj, default_flow_style=None, width=200))
    return str(path)


def _sweep_file(tmp_path, mod=None, name="s.yaml") -> str:
    raw = json.loads(json.dumps(ID_SWEEP))
    if mod is not None:
        mod(raw)
    return _write(tmp_path / name, raw)


def _bad(capsys, argv, *words, seconds=10.0):
    """Run ``qcar ARGV``: exit 2, one stderr line naming ``words``, no traceback, fast."""
    t0 = time.perf_counter()
    rc = cli.main(argv)
    elapsed = time.perf_counter() - t0
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert rc == 2, err
    assert len(lines) == 1, err
    assert "Traceback" not in err and len(lines[0]) < 1200, err
    for w in words:
        assert w in lines[0], lines[0]
    assert elapsed < seconds, f"{elapsed:.1f} s: {lines[0]}"
    return lines[0]


def _set(path: str, value):
    """A ``mod`` for :func:`_sweep_file` setting a dotted path."""
    def mod(raw):
        node = raw
        *head, last = path.split(".")
        for k in head:
            node = node.setdefault(k, {})
        node[last] = value
    return mod


# --------------------------------------------------------------------------- item 2: stale outputs
def test_rerun_with_every_configuration_diverged_leaves_no_earlier_outputs(tmp_path, capsys):
    out = tmp_path / "run"
    assert cli.main(["sweep", _sweep_file(tmp_path), "--out", str(out), "--quiet"]) == 0
    first = set(os.listdir(out))
    assert {"best.yaml", "best_models.npz", "summary.json", "results.csv", "detail.png", "learning_curves.png",
            "metric_id.mu_normalized.png"} <= first
    (out / "notes.txt").write_text("mine")  # not a sweep output: never touched
    # a bad-input rerun (exit 2) leaves the earlier complete set as it was
    bad = _sweep_file(tmp_path, _set("id.n_taps", 10**9), name="bad.yaml")
    _bad(capsys, ["sweep", bad, "--out", str(out)], "id.n_taps", "65536")
    assert set(os.listdir(out)) == first | {"notes.txt"}
    # a rerun in which every configuration diverges: exit 1, only its own files
    div = _sweep_file(tmp_path, _set("parameters", {"id.mu_normalized": {"values": [1.0e6, 1.0e7]}}), name="div.yaml")
    assert cli.main(["sweep", div, "--out", str(out), "--quiet", "--no-plots"]) == 1
    assert "no best.yaml written" in capsys.readouterr().out
    assert sorted(os.listdir(out)) == ["notes.txt", "results.csv", "summary.json"]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["selected"] is None and summary["files"] == ["results.csv", "summary.json"]
    assert summary["sweep_file"] == div
    rows = (out / "results.csv").read_text().splitlines()
    assert len(rows) == 3 and all(r.endswith(",true") or ",true," in r for r in rows[1:])


def test_staged_outputs_replace_the_owned_set_and_keep_it_on_failure(tmp_path):
    out = tmp_path / "o"
    out.mkdir()
    for nm in ("a.txt", "done.json", "other.txt"):
        (out / nm).write_text("old")
    owned = {"a.txt", "b.txt", "done.json"}.__contains__
    with pytest.raises(RuntimeError), staged_outputs(out, owned=owned, last="done.json") as stage:
        with open(os.path.join(stage, "b.txt"), "w") as fh:
            fh.write("new")
        raise RuntimeError("killed while writing")
    assert not [nm for nm in os.listdir(out) if nm.startswith(".")]  # no staging folder left
    assert {nm: (out / nm).read_text() for nm in os.listdir(out)} == {"a.txt": "old", "done.json": "old", "other.txt": "old"}
    with staged_outputs(out, owned=owned, last="done.json") as stage:
        for nm in ("b.txt", "done.json"):
            with open(os.path.join(stage, nm), "w") as fh:
                fh.write("new")
    assert {nm: (out / nm).read_text() for nm in os.listdir(out)} == {"b.txt": "new", "done.json": "new", "other.txt": "old"}


# --------------------------------------------------------------------------- item 7: sizes bounded first
BIG_INT = int("9" * 400)


@pytest.mark.parametrize("mod, words", [
    (_set("parameters", {"id.mu_normalized": {"min": 0.01, "max": 1, "num": 1000000000}}),
     ("parameters", "1000000000 configurations", 'parameters["id.mu_normalized"]', "--max-configs 100000")),
    (_set("parameters", {"id.mu_normalized": {"min": 0.01, "max": 1, "num": "3e6"}}),
     ("parameters", "3000000 configurations", "--max-configs")),
    (_set("parameters", {"seed": {"min": 0, "max": 199999, "num": 200000}}), ("200000 configurations", "--max-configs")),
    (_set("parameters", {"seed": {"values": list(range(200001))}}), ("200001 configurations", "parameters.seed")),
    (_set("parameters", {"id.mu_normalized": {"values": [0.1, 0.2]}, "seed": {"min": 0, "max": 99999, "num": 60000}}),
     ("at least 120000 configurations", "parameters.seed has 60000 values")),
    (_set("id.n_taps", 1000000000), ("id.n_taps", "<= 65536", "1000000000")),
    (_set("id.n_taps", BIG_INT), ("id.n_taps", "integer of 1329 bits")),
    (_set("parameters", {"id.n_taps": {"values": [8, BIG_INT]}}), ('parameters["id.n_taps"].values[1]', "1329 bits")),
    (_set("id.duration_s", 1e9), ("id.duration_s", "1e+12 samples", "100000000")),
    (lambda r: r.update(stage="control", duration_s=1e306), ("duration_s", "more than the 100000000 allowed")),
    (lambda r: r.update(fs=1e7, id={"n_taps": 8}), ("id.duration_s", "the default 60 s", "6e+08 samples")),
    (_set("id.excitation", {"filters": [{"order": 10**6, "cutoff_hz": 50}], "rms": 0.05}),
     ("id.excitation.filters[0].order", "<= 20")),
    (_set("output.keep_best", 10**6), ("output.keep_best", "<= 100")),
    (_set("description", list(range(10**5))), ("description", "must be a string", "[0, 1, 2, 3, ...]")),
], ids=["num-1e9", "num-3e6-string", "int-axis-200k", "values-200k", "grid-product", "n_taps-1e9",
        "n_taps-400-digits", "axis-400-digits", "id-duration-1e9", "duration-1e306", "fs-1e7-default-duration",
        "filter-order", "keep_best", "description-list"])
def test_sizes_are_bounded_before_anything_is_expanded(tmp_path, capsys, mod, words):
    f = _sweep_file(tmp_path, mod)
    out = tmp_path / "run"
    # bounded work, not a speed test: parsing the 200 001-value YAML list alone takes ~5 s on a busy
    # 2-core machine; the unbounded forms took minutes or died allocating 7 GiB
    msg = _bad(capsys, ["sweep", f, "--out", str(out)], *words, seconds=30.0)
    assert msg.startswith(f"qcar sweep: error: {f}: ")
    assert not out.exists()


def test_long_values_within_the_bounds_are_fine(tmp_path):
    from qcar_jax.sweep.config import load_sweep

    s = load_sweep(_sweep_file(tmp_path, lambda r: (r.update(description="x" * 10**6),
                                                    r["parameters"].update(seed={"min": 0, "max": 99, "num": 100}))))
    assert len(s.config["description"]) == 10**6 and len(s) == 200
    ints = load_sweep(_sweep_file(tmp_path, _set("parameters", {"id.n_taps": {"min": 1, "max": 60, "num": 200}})))
    assert ints.axes[0].values == tuple(range(1, 61))  # rounded, de-duplicated, in order


@pytest.mark.parametrize("text, words", [
    (BILLION_LAUGHS, ("expands to more than 1000000 nodes", "aliases")),
    ("name: r\nstage: id\ndescription: &a [1, *a]\n", ("recursive alias",)),
    ("name: d\nstage: id\ndescription: " + "[" * 3000 + "]" * 3000 + "\n", ("nest",)),  # libyaml: nesting depth
    ("name: i\nstage: id\nseed: 1" + "0" * 5000 + "\n", ("not valid YAML", "4300 digits")),
    ("name: y\nstage: id\nid: {n_taps: [1, 2}\n", ("not valid YAML",)),
    ("name: t\nstgae: id\n", ("stgae: unknown key (did you mean 'stage'?)",)),
    ("name: t\nstage: id\nid:\n  n_tap: 3\n", ("id.n_tap: unknown key (did you mean 'n_taps'?)",)),
    ("- just\n- a list\n", ("must be a YAML mapping",)),
], ids=["billion-laughs", "recursive-alias", "deep-nesting", "5000-digit-int", "syntax", "stgae", "n_tap", "list"])
def test_yaml_is_loaded_with_bounds(tmp_path, capsys, text, words):
    f = _write(tmp_path / "y.yaml", text)
    _bad(capsys, ["sweep", f, "--out", str(tmp_path / "run")], f, *words, seconds=5.0)
    assert not (tmp_path / "run").exists()


def test_bounded_yaml_and_short_reprs_directly():
    with pytest.raises(ValueError, match="expands to more than 1000000 nodes"):
        load_yaml_bounded(BILLION_LAUGHS, "f.yaml")
    shared = [list(range(10))] * 10
    assert load_yaml_bounded("a: &x [1, 2]\nb: *x\n", "f.yaml") == {"a": [1, 2], "b": [1, 2]}  # aliases as such are fine
    assert len(short_repr(shared)) <= 80 and short_repr(shared).startswith("[[0, 1, 2, 3, ...]")
    assert len(short_repr("x" * 10**6)) <= 80 and len(short_repr(BIG_INT)) <= 80


@pytest.mark.parametrize("tune, words", [
    ({"starts": "1e8"}, ("tune.starts", "<= 1024")),
    ({"starts": 10**8}, ("tune.starts", "<= 1024")),
    ({"starts": BIG_INT}, ("tune.starts",)),
    ({"duration_s": 1e9}, ("tune.duration_s", "1e+12 samples")),
    ({"iterations": 10**12}, ("tune.iterations", "<= 100000")),
    ({"seeds": list(range(2000))}, ("tune.seeds", "2000 seeds")),
    ({"checkpoint_chunk": 0, "duration_s": 3000.0}, ("tune: the gradient needs about", "--max-memory", "checkpoint_chunk")),
    ({"starts": 1000, "duration_s": 600.0}, ("the gradient needs about", "1000 starts")),
    ({"parms": ["control.mu_normalized"]}, ("tune.parms: unknown key (did you mean 'params'?)",)),
], ids=["starts-1e8-string", "starts-1e8", "starts-400-digits", "duration-1e9", "iterations", "seeds",
        "no-checkpoint-memory", "starts-memory", "typo"])
def test_tune_sizes_are_bounded(tmp_path, capsys, tune, words):
    f = _write(tmp_path / "t.yaml", {**CONTROL_TUNE, "tune": tune})
    _bad(capsys, ["tune", f, "--out", str(tmp_path / "out")], *words, seconds=5.0)
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("argv, words", [
    (["--starts", "100000"], ("--starts", "[1, 1024]")),
    (["--iterations", "-1"], ("--iterations",)),
    (["--max-memory", "lots"], ("--max-memory",)),
    (["--max-memory", "1kB"], ("--max-memory", "the gradient needs about")),
], ids=["starts", "iterations", "memory-syntax", "memory-small"])
def test_tune_flags_are_bounded(tmp_path, capsys, argv, words):
    f = _write(tmp_path / "t.yaml", CONTROL_TUNE)
    _bad(capsys, ["tune", f, "--out", str(tmp_path / "out"), *argv], *words, seconds=5.0)
    assert not (tmp_path / "out").exists()


def test_compare_sizes_are_bounded(tmp_path, capsys):
    for case, words in [
        ({"name": "a", "desired": {"generate": {"duration_s": 1.0e9}}}, ("cases[0].desired.generate.duration_s", "1e+12")),
        ({"name": "a", "desired": {"generate": {}}, "fxlms": {"variants": [{"n_taps": 10**9}]}},
         ("cases[0].fxlms.variants[0].n_taps", "<= 65536")),
        ({"name": "a", "desired": {"generate": {}}, "fxlms": {"passes": BIG_INT}}, ("cases[0].fxlms.passes",)),
    ]:
        f = _write(tmp_path / "c.yaml", {"cases": [case]})
        _bad(capsys, ["compare", f, "--out", str(tmp_path / "out")], *words, seconds=5.0)
    assert not (tmp_path / "out").exists()


# --------------------------------------------------------------------------- item 8: tracebacks for user errors
@pytest.mark.parametrize("command", ["sweep", "tune", "compare"])
@pytest.mark.parametrize("kind", ["dev-zero", "folder", "huge", "missing"])
def test_unreadable_definition_files(tmp_path, capsys, command, kind):
    path = {"dev-zero": "/dev/zero", "folder": str(tmp_path), "huge": str(tmp_path / "huge.yaml"),
            "missing": str(tmp_path / "missing.yaml")}[kind]
    if kind == "huge":
        with open(path, "wb") as fh:
            fh.truncate(5 * 2**20)  # sparse: 5 MiB of zeros, more than the 4 MiB allowed
    words = {"dev-zero": ("not a regular file",), "folder": ("not a regular file (a directory)",),
             "huge": ("5242880 bytes", "4194304"), "missing": ("no such file",)}[kind]
    _bad(capsys, [command, path, "--out", str(tmp_path / "out")], path, *words, seconds=5.0)
    assert not (tmp_path / "out").exists()


def test_tune_sweep_reference_and_signal_files(tmp_path, capsys):
    f = _write(tmp_path / "t.yaml", {"sweep": "/dev/zero", "tune": {}})
    _bad(capsys, ["tune", f, "--out", str(tmp_path / "out")], f, "sweep: sweep file /dev/zero", "not a regular file")
    f = _write(tmp_path / "t.yaml", {**CONTROL_TUNE, "tune": {"start": "/dev/zero"}})
    _bad(capsys, ["tune", f, "--out", str(tmp_path / "out")], "tune.start: /dev/zero is not a regular file")
    s = _sweep_file(tmp_path, _set("id.excitation", {"file": "/dev/zero"}))
    _bad(capsys, ["sweep", s, "--out", str(tmp_path / "out")], "id.excitation.file", "/dev/zero is not a regular file")
    c = _write(tmp_path / "c.yaml", {"cases": [{"name": "a", "desired": {"file": "/dev/zero"}}]})
    _bad(capsys, ["compare", c, "--out", str(tmp_path / "out")], "cases[0].desired.file", "/dev/zero is not a regular file")
    _bad(capsys, ["fit-plant", "/dev/zero", "--out", str(tmp_path / "out")], "/dev/zero", "not a regular file")
    assert not (tmp_path / "out").exists()


def _interrupted_records(tmp_path, monkeypatch):
    """A finished sweep whose resume records were kept (as if it had been killed before the
    end): its run directory, and the records."""
    from qcar_jax.sweep import resume

    out = tmp_path / "run"
    f = _sweep_file(tmp_path)
    with monkeypatch.context() as m:
        m.setattr(resume.ChunkStore, "discard", lambda self: None)
        assert cli.main(["sweep", f, "--out", str(out), "--quiet", "--no-plots"]) == 0
    records = sorted((out / "resume" / "process-0").glob("*.npz"))
    assert records
    return f, out, records


@pytest.mark.parametrize("damage", ["not-a-zip", "truncated", "wrong-length"])
def test_a_damaged_resume_record_is_set_aside_and_recomputed(tmp_path, capsys, monkeypatch, damage):
    f, out, records = _interrupted_records(tmp_path, monkeypatch)
    expected = (out / "results.csv").read_text()
    (out / "results.csv").unlink()
    bad = records[-1]
    if damage == "not-a-zip":
        bad.write_bytes(b"this is not a zip archive")
    elif damage == "truncated":
        bad.write_bytes(bad.read_bytes()[: bad.stat().st_size // 2])
    else:
        with np.load(bad) as z:
            data = {k: z[k] for k in z.files}
        np.savez(bad, **{k: (v if k.startswith("__") else v[:-1]) for k, v in data.items()})
    capsys.readouterr()
    assert cli.main(["sweep", f, "--out", str(out), "--quiet", "--no-plots", "--resume"]) == 0
    err = capsys.readouterr().err
    assert f"the record {bad} is unreadable" in err and "set aside" in err and "computed again" in err, err
    assert "Traceback" not in err
    assert (out / "results.csv").read_text() == expected  # the same numbers as without the damage
    assert not (out / "resume").exists()  # the finished run removed its records (and the set-aside one)


def test_a_non_mapping_resume_manifest_is_no_record(tmp_path, capsys, monkeypatch):
    f, out, _ = _interrupted_records(tmp_path, monkeypatch)
    (out / "resume" / "process-0" / "manifest.json").write_text("[1, 2, 3]\n")
    assert cli.main(["sweep", f, "--out", str(out), "--quiet", "--no-plots", "--resume"]) == 0
    assert "nothing recorded" in capsys.readouterr().err


# --------------------------------------------------------------------------- item 10: messages that name the thing
def test_non_utf8_files_are_named(tmp_path, capsys):
    s = tmp_path / "latin1.yaml"
    s.write_bytes("name: t\nstage: id\ndescription: caf\xe9\n".encode("latin-1"))
    _bad(capsys, ["sweep", str(s), "--out", str(tmp_path / "o")], str(s), "not UTF-8", "byte 34")
    _bad(capsys, ["tune", str(s), "--out", str(tmp_path / "o")], str(s), "not UTF-8")
    _bad(capsys, ["compare", str(s), "--out", str(tmp_path / "o")], str(s), "not UTF-8")
    csv_path = tmp_path / "exc.csv"
    csv_path.write_bytes(b"v\n1\n\xff\n")
    f = _sweep_file(tmp_path, _set("id.excitation", {"file": str(csv_path)}))
    _bad(capsys, ["sweep", f, "--out", str(tmp_path / "o")], "id.excitation.file", str(csv_path), "not UTF-8")
    data = tmp_path / "data.csv"
    data.write_bytes(b"time_s,road_velocity_m_s,sprung_g,unsprung_g\n0,1,2,3\n0.001,1,2,\xe9\n")
    _bad(capsys, ["fit-plant", str(data), "--out", str(tmp_path / "o")], str(data), "not UTF-8")
    assert not (tmp_path / "o").exists()


def test_a_byte_order_mark_is_accepted(tmp_path):
    rng = np.random.default_rng(1)
    rec = fit.Recording(rng.standard_normal(64), rng.standard_normal((64, 2)), 500.0, "x")
    plain = tmp_path / "plain.csv"
    fit.write_csv(plain, rec)
    bom = tmp_path / "bom.csv"
    bom.write_bytes(b"\xef\xbb\xbf" + plain.read_bytes())
    got = fit.load_csv(bom)
    assert got.fs == 500.0
    np.testing.assert_allclose(got.accel_g, rec.accel_g, rtol=1e-9)
    np.testing.assert_allclose(got.road_velocity_m_s, rec.road_velocity_m_s, rtol=1e-9)
    (tmp_path / "exc.csv").write_bytes(b"\xef\xbb\xbfvelocity\n" + b"".join(f"{v}\n".encode() for v in rng.standard_normal(50)))
    from qcar_jax.sweep import recorded

    assert recorded.load_excitation(str(tmp_path / "exc.csv"), "velocity", "id.excitation.file").shape == (50,)


def test_errors_about_a_csv_never_echo_its_contents(tmp_path, capsys):
    outside = tmp_path / "elsewhere"
    outside.mkdir()
    sweep_dir = tmp_path / "sweeps"
    sweep_dir.mkdir()
    cases = {
        "passwd.csv": "root:x:0:0:root:/root:/bin/bash\nsecret-line-two:x:1:1\n",
        "row.csv": "a,b\n1,2\n3,secret-value\n",
        "header.csv": "1.5,secret-header\n1,2\n",
    }
    for name, text in cases.items():
        (outside / name).write_text(text)
        f = _sweep_file(sweep_dir, _set("id.excitation", {"file": str(outside / name), "column": "a"}))
        msg = _bad(capsys, ["sweep", f, "--out", str(tmp_path / "o")], "id.excitation.file", str(outside / name))
        assert "secret" not in msg and "root:x" not in msg, msg
    data = outside / "fit.csv"
    data.write_text("time_s,road_velocity_m_s,sprung_g,unsprung_g\n0,1,2,3\n0.001,1,2,secret-value\n")
    msg = _bad(capsys, ["fit-plant", str(data), "--out", str(tmp_path / "o")], str(data), "row 3, field 4")
    assert "secret" not in msg
    data.write_text("secret-header,b,c,d\n0,1,2,3\n")
    msg = _bad(capsys, ["fit-plant", str(data), "--out", str(tmp_path / "o")], str(data), "header must be")
    assert "secret" not in msg


def test_object_dtype_models_name_the_file_and_key(tmp_path, capsys):
    models = tmp_path / "models.npz"
    np.savez(models, models=np.array([[1, "a"], [2, "b"]], dtype=object))
    f = _sweep_file(tmp_path, lambda r: r.update(stage="control", control={"models": {"file": str(models)}}))
    _bad(capsys, ["sweep", f, "--out", str(tmp_path / "o")], "control.models.file", str(models), "key 'models'")


def test_an_unwritable_output_path_is_named_not_its_temp_file(tmp_path):
    target = tmp_path / "nonexistent" / "x.png"
    with pytest.raises(FileNotFoundError) as e, atomic_path(target):
        pass
    assert str(target) in str(e.value) and ".tmp" not in str(e.value)
    assert not (tmp_path / "nonexistent").exists()


# --------------------------------------------------------------------------- cases that already passed
@pytest.mark.parametrize("mod, argv, words", [
    (None, ["--max-memory", "10kB"], ("is too small",)),
    (None, ["--max-configs", "0"], ("--max-configs",)),
    (None, ["--max-memory", "lots"], ("--max-memory",)),
    (None, ["--max-memory", "9" * 400 + "GB"], ("--max-memory", "below 4 EiB")),
    (_set("parameters", {"id.mu_normalized": {"values": []}}), [], ('parameters["id.mu_normalized"].values', "empty")),
    (_set("parameters", {"id.mu_normalised": {"values": [0.1]}}), [], ("did you mean 'id.mu_normalized'",)),
    (_set("parameters", {"fs": {"values": [500, 1000]}}), [], ("parameters.fs", "cannot be swept")),
    (_set("id.mu_normalized", -1), [], ("id.mu_normalized",)),
    (_set("id.mu_normalized", float("nan")), [], ("id.mu_normalized",)),
    (_set("id.excitation", {"filters": [{"order": 4, "cutoff_hz": 600}], "rms": 0.05}), [], ("cutoff_hz", "fs/2")),
    (_set("id.excitation", {"file": "missing.csv"}), [], ("id.excitation.file", "not found")),
    (lambda r: r.update(stage="control", control={"n_taps": 10, "delay": 20}), [], ("control.delay", "no FIR")),
    (_set("metric", {"name": "rms"}), [], ("metric.name",)),
], ids=["memory-small", "max-configs-0", "memory-syntax", "memory-400-digits", "empty-axis", "axis-typo", "run-key-axis", "negative-mu",
        "nan-mu", "cutoff", "missing-signal", "delay-ge-taps", "metric-name"])
def test_bad_input_that_was_already_handled(tmp_path, capsys, mod, argv, words):
    f = _sweep_file(tmp_path, mod)
    out = tmp_path / "run"
    _bad(capsys, ["sweep", f, "--out", str(out), "--quiet", *argv], *words, seconds=60.0)
    assert not out.exists()


def test_out_is_a_file(tmp_path, capsys):
    (tmp_path / "file").write_text("x")
    _bad(capsys, ["sweep", _sweep_file(tmp_path), "--out", str(tmp_path / "file")], "--out", "not a directory")
    _bad(capsys, ["tune", _write(tmp_path / "t.yaml", CONTROL_TUNE), "--out", str(tmp_path / "file")], "--out")
    assert (tmp_path / "file").read_text() == "x"
