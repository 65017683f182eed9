"""One error syntax for every settings loader (sweep, compare, tune, TWR config, rig flags):
the full key path (names dotted, list indices and dotted keys in brackets), the file, the bad
value, and "did you mean" for typos; duplicate YAML keys are refused. No JAX compilation."""

import json

import pytest
import yaml

from qcar_jax.common.io import join_key, load_yaml_bounded
from qcar_jax.spec.schema import SpecError, key_path, setting_key, split_key


# --------------------------------------------------------------------------- the syntax
@pytest.mark.parametrize("keys, text", [
    (["control", "mu_normalized"], "control.mu_normalized"),
    (["id", "excitation", "filters", 0, "cutoff_hz"], "id.excitation.filters[0].cutoff_hz"),
    (["parameters", "control.delay", "values", 1], 'parameters["control.delay"].values[1]'),
    (["cases", 2, "twr", "frf_resolution_hz"], "cases[2].twr.frf_resolution_hz"),
    (["a", "two words", "x[1]", ""], 'a["two words"]["x[1]"][""]'),
    (["--stroke-mm"], "--stroke-mm"),
])
def test_key_path_syntax_and_its_inverse(keys, text):
    assert key_path(*keys) == text
    assert split_key(text) == keys


def test_keys_that_are_not_strings_and_setting_paths():
    assert join_key("x", None) == "x[null]" and join_key("x", True) == "x[true]" and join_key("", 3) == "[3]"
    assert setting_key("id.excitation.filters.0.cutoff_hz") == "id.excitation.filters[0].cutoff_hz"
    assert setting_key("id.excitation.filters[0].cutoff_hz") == "id.excitation.filters[0].cutoff_hz"
    assert split_key("a..b") is None and split_key("a[x]") is None  # not the syntax: left as it is
    e = SpecError("control.delay", "must be an integer >= 0, got -1").in_file("sweeps/x.yaml")
    assert str(e) == "sweeps/x.yaml: control.delay: must be an integer >= 0, got -1"
    assert (e.source, e.path, e.detail) == ("sweeps/x.yaml", "control.delay", "must be an integer >= 0, got -1")
    assert e.in_file("other.yaml") is e  # the first file named stays


# --------------------------------------------------------------------------- duplicate keys
@pytest.mark.parametrize("text, message", [
    ("a: 1\nb: 2\na: 3\n", "f.yaml: line 3: duplicate key 'a' (first at line 1)"),
    ("control:\n  delay: 5\n  n_taps: 9\n  delay: 6\n", "f.yaml: line 4: duplicate key 'delay' at control.delay (first at line 2)"),
    ("c:\n  e: [{f: 1}, {g: 1, g: 2}]\n", "f.yaml: line 2: duplicate key 'g' at c.e[1].g (first at line 2)"),
    ("parameters:\n  control.delay: {values: [1]}\n  control.delay: {values: [2]}\n",
     "f.yaml: line 3: duplicate key 'control.delay' at parameters[\"control.delay\"] (first at line 2)"),
    ("1: a\n0x1: b\n", "f.yaml: line 2: duplicate key 1 (first at line 1)"),  # the same key written two ways
])
def test_duplicate_yaml_keys_are_refused(text, message):
    with pytest.raises(ValueError) as e:
        load_yaml_bounded(text, "f.yaml")
    assert str(e.value) == message


def test_merges_aliases_and_equal_keys_in_different_mappings_are_fine():
    text = "base: &b {a: 1, b: 2}\nx:\n  <<: *b\n  a: 3\ny: *b\nz: {a: 1}\n"
    assert load_yaml_bounded(text, "f.yaml") == {"base": {"a": 1, "b": 2}, "x": {"a": 3, "b": 2}, "y": {"a": 1, "b": 2},
                                                 "z": {"a": 1}}


# --------------------------------------------------------------------------- sweep files
SWEEP = {
    "name": "t",
    "stage": "control",
    "duration_s": 2.0,
    "id": {"n_taps": 20, "mu_normalized": 0.2, "duration_s": 1.0},
    "control": {"n_taps": 30, "delay": 5, "mu_normalized": 0.1},
    "parameters": {"control.mu_normalized": {"values": [0.05, 0.1]}},
}


def _load_sweep_error(tmp_path, text) -> tuple[str, SpecError]:
    from qcar_jax.sweep.config import load_sweep

    f = tmp_path / "s.yaml"
    f.write_text(text)
    with pytest.raises(SpecError) as e:
        load_sweep(str(f))
    return str(f), e.value


def _assert_error_names(load_error, base: dict, tmp_path, mutate, where: str, words: str) -> None:
    """``base`` mutated and loaded from a file: the error names the file, then ``where``, and says ``words``."""
    raw = json.loads(json.dumps(base))
    mutate(raw)
    f, e = load_error(tmp_path, yaml.safe_dump(raw))
    assert e.path == where and str(e).startswith(f"{f}: {where}: "), str(e)
    assert words in str(e), str(e)


@pytest.mark.parametrize("mutate, where, words", [
    (lambda r: r["control"].update(dealy=3), "control.dealy", "unknown key (did you mean 'delay'?)"),
    (lambda r: r["control"].update(variant="modifed"), "control.variant", "got 'modifed' (did you mean 'modified'?)"),
    (lambda r: r["parameters"].update({"control.dealy": {"values": [1]}}), 'parameters["control.dealy"]',
     "unknown setting (did you mean 'control.delay'?)"),
    (lambda r: r["parameters"].update({"control.delay": {"values": [1, -2]}}), 'parameters["control.delay"].values[1]',
     "must be an integer >= 0 and <= 65536, got -2"),
    # an axis value's error inside the setting is named inside the axis value
    (lambda r: r["parameters"].update({"control.mu_normalized": {"values": [{"sprung": 0.1, "unsprung": -1}]}}),
     'parameters["control.mu_normalized"].values[0].unsprung', "> 0"),
    (lambda r: r["id"].update(excitation={"filters": [{"order": 4, "cutoff_hz": 600}], "rms": 0.05}),
     "id.excitation.filters[0].cutoff_hz", "below fs/2 = 500 Hz"),
    (lambda r: r.update(metric={"aggregate": "robust", "over": ["seed", "control.n_taps"]}), "metric.over[1]",
     "is not an axis of this sweep"),
    (lambda r: r.update(baseline={"settings": {"control.delay": -1}}), 'baseline.settings["control.delay"]', ">= 0"),
])
def test_a_sweep_file_error_names_the_file_the_key_and_the_value(tmp_path, mutate, where, words):
    _assert_error_names(_load_sweep_error, SWEEP, tmp_path, mutate, where, words)


def test_an_axis_key_may_index_a_list_with_brackets():
    from qcar_jax.sweep.config import parse_sweep

    raw = {"name": "t", "stage": "id", "id": {"n_taps": 8, "duration_s": 0.5}}
    dotted = parse_sweep({**raw, "parameters": {"id.excitation.filters.0.cutoff_hz": {"values": [60, 200]}}})
    bracket = parse_sweep({**raw, "parameters": {"id.excitation.filters[0].cutoff_hz": {"values": [60, 200]}}})
    assert bracket.axis_paths == dotted.axis_paths == ["id.excitation.filters.0.cutoff_hz"]
    assert [c[0]["cutoff_hz"] for c in bracket.column("id.excitation.filters")] == [60.0, 200.0]
    with pytest.raises(SpecError) as e:
        parse_sweep({**raw, "parameters": {"id.excitation.filters[0].cutoff_hz": {"values": [60, 900]}}})
    assert e.value.path == 'parameters["id.excitation.filters[0].cutoff_hz"].values[1]'


def test_duplicate_keys_in_a_sweep_file_are_refused(tmp_path):
    text = yaml.safe_dump(SWEEP, sort_keys=False).replace("  delay: 5\n", "  delay: 5\n  delay: 50\n")
    f, e = _load_sweep_error(tmp_path, text)
    assert str(e).startswith(f"{f}: line ") and "duplicate key 'delay' at control.delay (first at line" in str(e), str(e)


def test_qcar_sweep_prints_the_file_and_key_once(tmp_path, capsys):
    from qcar_jax.cli import main

    raw = json.loads(json.dumps(SWEEP))
    raw["control"]["dealy"] = 3
    f = tmp_path / "s.yaml"
    f.write_text(yaml.safe_dump(raw))
    assert main(["sweep", str(f), "--out", str(tmp_path / "run"), "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"qcar sweep: error: {f}: control.dealy: unknown key (did you mean 'delay'?)") and err.count(str(f)) == 1, err


# --------------------------------------------------------------------------- compare files
COMPARE = {
    "name": "c",
    "identification": {"duration_s": 4.0},
    "fxlms": {"id": {"n_taps": 32}, "variants": [{"n_taps": 40, "delay": 10}]},
    "twr": {"common": {"nperseg": 512}, "variants": [{"alpha": 0.5}]},
    "cases": [{"name": "a", "desired": {"generate": {"duration_s": 2.0, "fade_s": 0.1}}},
              {"name": "b", "desired": {"generate": {"duration_s": 2.0, "fade_s": 0.1}}, "twr": {"variants": [{"alpha": 0.7}]}}],
}


def _compare_error(tmp_path, text) -> tuple[str, SpecError]:
    from qcar_jax.studies import compare

    f = tmp_path / "c.yaml"
    f.write_text(text)
    with pytest.raises(SpecError) as e:
        compare.load(str(f))
    return str(f), e.value


@pytest.mark.parametrize("mutate, where, words", [
    (lambda r: r["twr"]["common"].update(alpah=1.0), "twr.common.alpah", "unknown key (did you mean 'alpha'?)"),
    (lambda r: r["twr"]["common"].update(nperseg=4), "twr.common.nperseg", "must be an integer >= 8 and <= 1e+08, got 4"),
    (lambda r: r["cases"][1]["twr"]["variants"][0].update(alpha=-1), "cases[1].twr.variants[0].alpha", "must be a number > 0"),
    (lambda r: r["fxlms"]["variants"][0].update(variant="modifed"), "fxlms.variants[0].variant", "(did you mean 'modified'?)"),
    (lambda r: r["fxlms"]["variants"][0].update(init="wienr"), "fxlms.variants[0].init", "(did you mean 'wiener'?)"),
    (lambda r: r["identification"].update(duraton_s=1.0), "identification.duraton_s", "(did you mean 'duration_s'?)"),
    (lambda r: r["cases"][0].update(identification={"duration_s": -1}), "cases[0].identification.duration_s", "> 0"),
    (lambda r: r["cases"][0]["desired"]["generate"].update(source="rigg"), "cases[0].desired.generate.source",
     "got 'rigg' (did you mean 'rig'?)"),
    (lambda r: r.update(plant={"drift": {"cs": -0.1, "duration_s": 10}}), "plant.drift.cs", "(did you mean 'c_s'?)"),
    (lambda r: r["cases"][0].update(nam="x"), "cases[0].nam", "(did you mean 'name'?)"),
])
def test_a_compare_file_error_names_the_file_the_key_and_the_value(tmp_path, mutate, where, words):
    _assert_error_names(_compare_error, COMPARE, tmp_path, mutate, where, words)


def test_duplicate_keys_in_a_compare_file_are_refused(tmp_path):
    text = "name: c\ncases:\n  - name: a\n    desired: {generate: {duration_s: 2.0}}\n    name: b\n"
    from qcar_jax.studies import compare

    p = tmp_path / "c.yaml"
    p.write_text(text)
    with pytest.raises(ValueError) as e:
        compare.load(str(p))
    assert str(e.value) == f"{p}: line 5: duplicate key 'name' at cases[0].name (first at line 3)"


# --------------------------------------------------------------------------- tune files, best.yaml
def test_a_tune_file_error_names_the_file_and_the_key(tmp_path):
    from qcar_jax.tune.command import load_tune_file

    f = tmp_path / "t.yaml"
    f.write_text(yaml.safe_dump({**SWEEP, "tune": {"iteratons": 3}}))
    with pytest.raises(SpecError) as e:
        load_tune_file(str(f))
    assert str(e.value).startswith(f"{f}: tune.iteratons: unknown key (did you mean 'iterations'?)"), str(e.value)
    f.write_text(yaml.safe_dump({**SWEEP, "tune": {"params": ["control.mu_normalized", "control.leakge"]}}))
    with pytest.raises(SpecError) as e:
        load_tune_file(str(f))
    assert str(e.value).startswith(f"{f}: tune.params[1]: 'control.leakge' cannot be tuned"), str(e.value)
    assert "(did you mean 'control.leakage'?)" in str(e.value)
    (tmp_path / "s.yaml").write_text(yaml.safe_dump({**SWEEP, "control": {**SWEEP["control"], "delay": -1}}))
    f.write_text(yaml.safe_dump({"sweep": "s.yaml", "tune": {}}))
    with pytest.raises(SpecError) as e:  # an error of the sweep file a tune file names: that file
        load_tune_file(str(f))
    assert str(e.value).startswith(f"{tmp_path / 's.yaml'}: control.delay: must be an integer >= 0"), str(e.value)
    f.write_text(yaml.safe_dump({"sweep": "s.yaml", "tunes": {}}))
    with pytest.raises(SpecError, match=r"tunes: a tune file with 'sweep: FILE' has only the keys sweep and tune \(did you mean 'tune'\?\)"):
        load_tune_file(str(f))
    f.write_text("tune: {}\ntune: {starts: 2}\n")
    with pytest.raises(ValueError, match=r"t\.yaml: line 2: duplicate key 'tune' \(first at line 1\)"):
        load_tune_file(str(f))


BEST_YAML = """schema: qcar-rig-settings/1
fs: 1000.0
identification:
  excitation: {filters: [{order: 4, cutoff_hz: 60}], rms: 0.05}
  n_taps: 150
  mu_normalized: {sprung: 0.2, unsprung: 0.2}
  duration_s: 60.0
control:
  n_taps: 350
  delay: 115
  mu_normalized: {sprung: 0.01, unsprung: 0.2}
"""


def test_duplicate_keys_in_best_yaml_are_refused(tmp_path):
    from qcar_jax.spec import rig_settings

    f = tmp_path / "best.yaml"
    f.write_text(BEST_YAML)
    assert rig_settings.load(str(f))["control"]["delay"] == 115  # the file is valid without the duplicate
    f.write_text(BEST_YAML.replace("  delay: 115\n", "  delay: 115\n  delay: 10\n"))
    with pytest.raises(ValueError, match=r"best\.yaml: line 11: duplicate key 'delay' at control\.delay \(first at line 10\)"):
        rig_settings.load(str(f))


# --------------------------------------------------------------------------- TWR config, rig flags
def test_twr_settings_name_the_key_under_its_section():
    from qcar_jax.spec.twr import parse_twr

    with pytest.raises(SpecError) as e:
        parse_twr({"alpah": 1.0}, 1000.0, where="twr")
    assert str(e.value).startswith("twr.alpah: unknown key (did you mean 'alpha'?); allowed: ['alpha',")
    with pytest.raises(SpecError) as e:
        parse_twr({"excitation": {"filters": [{"order": 4, "cutoff_hz": 700}], "rms": 0.05}}, 1000.0)
    assert str(e.value) == "excitation.filters[0].cutoff_hz: must be below fs/2 = 500 Hz, got 700"
    with pytest.raises(SpecError, match=r"^reference: must be one of \['unsprung', 'sprung', 'both'\], got 'spring' \(did you mean 'sprung'\?\)$"):
        parse_twr({"reference": "spring"})


def test_rig_flags_are_named_as_flags(tmp_path, capsys):
    from qcar_jax.cli.rig import check_range, make_plant

    with pytest.raises(SpecError) as e:
        check_range("--stroke-mm", 300.0, 0.0, 250.0, low_open=True)
    assert e.value.path == "--stroke-mm" and str(e.value) == "--stroke-mm: must be a finite number in (0, 250], got 300.0"
    with pytest.raises(ValueError, match=r"^--plant: unknown plant 'rig-like' \(did you mean 'rig_like'\?\); allowed: linear, ideal, rig_like$"):
        make_plant("rig-like", 1000.0, 0.0, 0)
