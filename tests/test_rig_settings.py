"""``qcar_jax.spec.rig_settings``: the qcar-rig-settings/1 schema — round trip, defaults, errors that
name the key, atomic writes, the models file."""

import copy
import dataclasses
import re

import numpy as np
import pytest
import yaml

from qcar_jax.spec import rig_settings as settings

BRIEF_EXAMPLE = """
schema: qcar-rig-settings/1
fs: 1000.0                       # Hz
identification:
  excitation: {filters: [{order: 4, cutoff_hz: 60}], rms: 0.05}   # rms of road velocity, m/s
  n_taps: 150
  mu_normalized: {sprung: 0.2, unsprung: 0.2}    # unit-free: mu = mu_n / (n_taps * P_x)
  normalized: false               # true = NLMS (then mu_normalized is the NLMS step)
  leakage: 0.0
  duration_s: 60.0
control:
  variant: fxlms                  # fxlms | modified | (others the sweep adds)
  reference: unsprung             # unsprung | sprung | [w_sprung, w_unsprung]
  n_taps: 350
  delay: 115                      # samples
  mu_normalized: {sprung: 0.01, unsprung: 0.2}   # mu_i = mu_n,i / (n_taps * P_f,i)
  mu_schedule: constant           # or {exponential_decay: {decay_rate: 0.1, transition_s: 300}} etc.
  leakage: 0.0
  power_normalization: null       # or {floor: 0.002}
  drive_limit: null               # m/s of road velocity, or null
tuned_at:                         # powers of the signals in the simulation it was tuned on
  excitation_power: 0.0025        # (m/s)^2
  filtered_reference_power: {sprung: 1.0e-6, unsprung: 4.0e-5}
  desired_power: {sprung: 1.0e-4, unsprung: 4.0e-4}   # G^2
metrics: {rms_error_pct_sprung: 1.2, rms_error_pct_unsprung: 0.9}
provenance: {sweep: name, sweep_sha256: abc123, package_version: 0.1.0, created: "2024-01-01T00:00:00Z"}
"""


def test_the_brief_example_loads_and_round_trips(tmp_path):
    s = settings.loads(BRIEF_EXAMPLE)
    assert s["identification"]["n_taps"] == 150 and s["control"]["delay"] == 115
    assert s["control"]["mu_normalized"] == {"sprung": 0.01, "unsprung": 0.2}
    assert s["tuned_at"]["filtered_reference_power"]["unsprung"] == 4.0e-5
    assert s["provenance"]["package_version"] == "0.1.0"
    path = tmp_path / "best.yaml"
    settings.dump(s, path)
    assert settings.load(path) == s
    assert settings.loads(settings.dumps(s)) == s
    # the written file is plain YAML (no python tags) in the schema's key order
    raw = yaml.safe_load(path.read_text())
    assert list(raw) == ["schema", "fs", "identification", "control", "tuned_at", "metrics", "provenance"]


def test_defaults_and_normalisation():
    minimal = {
        "schema": "qcar-rig-settings/1",
        "fs": 1000,
        "identification": {"excitation": {"filters": [{"order": 2, "cutoff_hz": 100}], "rms": 0.1}, "n_taps": 100,
                           "mu_normalized": 0.3},
        "control": {"n_taps": np.int64(200), "delay": 50, "mu_normalized": {"sprung": np.float32(0.01), "unsprung": 0.1},
                    "mu_schedule": {"exponential_decay": {"decay_rate": 0.1, "transition_s": 300}}, "reference": [0.5, 1]},
    }
    s = settings.validate(minimal)
    assert s["identification"]["mu_normalized"] == {"sprung": 0.3, "unsprung": 0.3}
    assert s["identification"]["normalized"] is False and s["identification"]["duration_s"] == 60.0
    assert s["control"]["variant"] == "fxlms" and s["control"]["power_normalization"] is None
    assert type(s["control"]["n_taps"]) is int and type(s["control"]["mu_normalized"]["sprung"]) is float
    assert s["control"]["reference"] == [0.5, 1.0]
    assert s["control"]["mu_schedule"] == {"exponential_decay": {"decay_rate": 0.1, "transition_s": 300}}
    assert "tuned_at" not in s
    assert settings.validate(s) == s  # idempotent
    assert settings.example()["control"]["n_taps"] == 350


def _with(path, value):
    s = copy.deepcopy(yaml.safe_load(BRIEF_EXAMPLE))
    node = s
    keys = path.split(".")
    for k in keys[:-1]:
        node = node[k]
    if value is KeyError:
        del node[keys[-1]]
    else:
        node[keys[-1]] = value
    return s


@pytest.mark.parametrize(
    "path,value,message",
    [
        ("schema", "qcar-rig-settings/2", "schema: must be 'qcar-rig-settings/1'"),
        ("fs", -5, "fs: must be a number > 0 and <= 20000, got -5"),
        ("fs", KeyError, "fs: missing (required)"),
        ("identification.n_taps", 0, "identification.n_taps: must be an integer >= 1 and <= 20000, got 0"),
        ("identification.n_taps", 10**9, "identification.n_taps: must be an integer >= 1 and <= 20000, got 1000000000"),
        ("control.n_taps", 10**400, "control.n_taps: must be an integer >= 1 and <= 20000, got an integer of 1329 bits"),
        ("control.delay", 350, "control.delay: must be < control.n_taps = 350"),
        ("fs", 1e9, "fs: must be a number > 0 and <= 20000, got 1000000000"),
        ("identification.duration_s", 1e7, "identification.duration_s: must be a number > 0 and <= 3600"),
        ("tuned_at.excitation_power", 10**400, "tuned_at.excitation_power: must be a number >= 0 or null, got an integer of 1329 bits"),
        ("identification.n_taps", 1.5, "identification.n_taps: must be an integer"),
        ("identification.ntaps", 3, "identification.ntaps: unknown key (did you mean 'n_taps'?)"),
        ("identification.mu_normalized", {"sprung": 0.1}, "identification.mu_normalized.unsprung: missing (required)"),
        ("identification.mu_normalized", {"sprung": -0.1, "unsprung": 0.1}, "identification.mu_normalized.sprung: must be a number >= 0, got -0.1"),
        ("identification.excitation", {"filters": [{"order": 4, "cutoff_hz": 600}], "rms": 0.05}, "identification.excitation.filters[0].cutoff_hz: must be below fs/2 = 500 Hz, got 600"),
        ("identification.excitation", {"filters": [{"order": 4, "cutof_hz": 60}], "rms": 0.05}, "identification.excitation.filters[0].cutof_hz: unknown key (did you mean 'cutoff_hz'?)"),
        ("identification.excitation", {"filters": [{"order": 4, "cutoff_hz": 60}], "rms": 0}, "identification.excitation.rms: must be a number > 0 and <= 10, got 0"),
        # the checks a sweep makes (sweep.config): a shaping filter, a delay the FIR can use, data for the taps
        ("identification.excitation", {"filters": [], "rms": 0.05}, "identification.excitation.filters: must be a non-empty list of filter specs"),
        ("identification.duration_s", 0.1, "identification.n_taps: must be at most the identification data, duration_s x fs = 100 samples, got 150"),
        ("control.delay", 400, "control.delay: must be < control.n_taps = 350 (a causal FIR of n taps places the delayed inverse at lags 0..n-1), got 400"),
        ("identification.normalized", "yes", "identification.normalized: must be true or false"),
        ("control.delay", -1, "control.delay: must be an integer >= 0 and <= 20000, got -1"),
        ("control.reference", "both", "control.reference: must be 'unsprung', 'sprung' or"),
        ("control.reference", [0, 0], "control.reference: mixing weights [w_sprung, w_unsprung] must not both be 0"),
        ("control.variant", "", "control.variant: must be a non-empty string"),
        ("control.power_normalization", {"flor": 0.1}, "control.power_normalization.flor: unknown key"),
        ("control.power_normalization", {"floor": 0}, "control.power_normalization.floor: must be a number > 0"),
        ("control.drive_limit", "fast", "control.drive_limit: must be a number"),
        ("control.mu_schedule", {"exponential_decay": {"decay_rate": 0.1}}, "control.mu_schedule.exponential_decay.transition_steps: missing"),
        ("control.mu_schedule", "decaying", "control.mu_schedule: must be 'constant'"),
        ("tuned_at.excitation_pwr", 1.0, "tuned_at.excitation_pwr: unknown key"),
        ("provenance.sweep", ["a"], "provenance.sweep: must be a string"),
        ("metrics.rms", [1, 2], "metrics.rms: must be a number"),
        ("extra", 1, "extra: unknown key"),
    ],
)
def test_bad_settings_name_the_key(path, value, message):
    pattern = message if "\\" in message else re.escape(message)  # entries with a backslash are regexes
    with pytest.raises(ValueError, match=pattern):
        settings.validate(_with(path, value))


def test_load_errors_name_the_file(tmp_path):
    p = tmp_path / "bad.yaml"
    p.write_text("schema: [unclosed\n")
    with pytest.raises(ValueError, match="bad.yaml: not valid YAML"):
        settings.load(p)
    p.write_text("")
    with pytest.raises(ValueError, match="bad.yaml: empty settings file"):
        settings.load(p)
    p.write_text(BRIEF_EXAMPLE.replace("n_taps: 350", "n_taps: -3"))
    with pytest.raises(ValueError, match="bad.yaml: control.n_taps"):
        settings.load(p)
    with pytest.raises(FileNotFoundError):
        settings.load(tmp_path / "missing.yaml")


def test_dump_is_atomic_and_writes_nothing_on_bad_input(tmp_path):
    p = tmp_path / "best.yaml"
    good = settings.loads(BRIEF_EXAMPLE)
    settings.dump(good, p)
    before = p.read_text()
    with pytest.raises(ValueError, match="control.delay"):
        settings.dump(_with("control.delay", -1), p)
    assert p.read_text() == before
    with pytest.raises(ValueError):
        settings.dump(_with("control.delay", -1), tmp_path / "new.yaml")
    assert sorted(x.name for x in tmp_path.iterdir()) == ["best.yaml"]  # no temp files left


def test_models_file(tmp_path):
    m = np.random.default_rng(0).standard_normal((2, 150))
    p = tmp_path / settings.MODELS_FILE
    settings.dump_models(p, m)
    np.testing.assert_array_equal(settings.load_models(p, 150), m)
    assert settings.models_path(tmp_path / "best.yaml") == str(p)
    with pytest.raises(ValueError, match="150 taps but identification.n_taps is 100"):
        settings.load_models(p, 100)
    np.savez(tmp_path / "x.npz", weights=m)
    with pytest.raises(ValueError, match="no array 'models'"):
        settings.load_models(tmp_path / "x.npz")
    np.savez(tmp_path / "y.npz", models=m[0])
    with pytest.raises(ValueError, match=r"shape \(2, L_id\)"):
        settings.load_models(tmp_path / "y.npz")
    (tmp_path / "z.npz").write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="not a readable .npz"):
        settings.load_models(tmp_path / "z.npz")
    with pytest.raises(ValueError, match=r"shape \(2, L_id\)"):
        settings.dump_models(tmp_path / "w.npz", m[0])


def test_cli_rig_reports_bad_settings_with_exit_2(tmp_path, capsys):
    from qcar_jax.cli import main

    p = tmp_path / "best.yaml"
    p.write_text(BRIEF_EXAMPLE.replace("delay: 115", "dealy: 115"))
    assert main(["rig", "--settings", str(p), "--fast"]) == 2
    err = capsys.readouterr().err
    assert "control.dealy: unknown key (did you mean 'delay'?)" in err


def test_the_sweeps_schedules_in_best_yaml_words():
    """One conversion (spec.schedules.rig_form) for the sweep and tune: an exponential decay from 1
    in seconds gets end_value_ratio; any other schedule is written as it is, and the rig reads it."""
    from qcar_jax.spec import schedules

    exp = {"exponential_decay": {"decay_rate": 0.5, "transition_s": 10.0, "end_value": 0.2, "transition_begin_s": 1.0}}
    assert schedules.rig_form(exp) == {"exponential_decay": {"decay_rate": 0.5, "transition_s": 10.0,
                                                             "transition_begin_s": 1.0, "end_value_ratio": 0.2}}
    assert schedules.sweep_form(schedules.rig_form(exp)) == exp
    steps = {"exponential_decay": {"decay_rate": 0.5, "transition_steps": 100.0, "transition_begin": 5.0}}
    lin = {"linear": {"end_value": 0.5, "transition_s": 10.0}}
    for spec in (steps, lin, "constant"):
        assert schedules.rig_form(spec) == spec
        s = settings.validate(_with("control.mu_schedule", schedules.rig_form(spec)))
        assert s["control"]["mu_schedule"] == spec
    # 0.5^((k - 1000)/10000) from k = 1000 (1 s), floored at 0.2
    np.testing.assert_allclose(schedules.multipliers(schedules.rig_form(exp), 40001, 1000.0)[[0, 1000, 11000, 21000, 40000]],
                               [1.0, 1.0, 0.5, 0.25, 0.2])
    with pytest.raises(ValueError, match="control.mu_schedule.linear.end_value: missing"):
        schedules.rig_form({"linear": {"transition_s": 10.0}})


def test_typed_settings_round_trip_and_raw_steps():
    s = settings.RigSettings.from_rig(settings.loads(BRIEF_EXAMPLE))
    assert s.identification.step.values == (0.2, 0.2) and s.control.step.to_mapping() == {"sprung": 0.01, "unsprung": 0.2}
    assert s.control.delay == 115 and s.tuned_at.filtered_reference_power == (1.0e-6, 4.0e-5)
    assert settings.RigSettings.from_rig(s.to_rig()) == s
    # μ = μ_n / (L · P): 0.2 / (150 · 0.0025) for identification; 0.01 / (350 · 1e-6), 0.2 / (350 · 4e-5) for control
    np.testing.assert_allclose(s.identification.raw_steps(0.0025), [0.2 / 0.375, 0.2 / 0.375], rtol=1e-15)
    np.testing.assert_allclose(s.control.raw_steps(np.array([1e-6, 4e-5]), np.array([9.0, 9.0])),
                               [0.01 / 350e-6, 0.2 / (350 * 4e-5)], rtol=1e-12)
    pn = s.replace(control=dataclasses.replace(s.control, power_normalization=settings.PowerNormalization(floor_ratio=0.1)))
    np.testing.assert_allclose(pn.control.raw_steps(np.array([1e-6, 4e-5]), np.array([2.0, 3.0])),
                               [0.01 * 2 / 350e-6, 0.2 * 3 / (350 * 4e-5)], rtol=1e-12)
    with pytest.raises(ValueError, match="control.delay: must be < control.n_taps = 350"):
        s.replace(control=dataclasses.replace(s.control, delay=350))
