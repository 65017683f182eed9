"""Sweep files: validation (every bad-input case names its YAML path), grid expansion, recorded
signals. Pure python: no JAX compilation."""

import copy

import numpy as np
import pytest

from qcar_jax.sweep.config import SweepError, parse_memory, parse_sweep

BASE = {
    "name": "t",
    "stage": "control",
    "duration_s": 2.0,
    "id": {"n_taps": 20, "mu_normalized": 0.2, "duration_s": 1.0},
    "control": {"n_taps": 30, "delay": 5, "mu_normalized": 0.1},
    "parameters": {
        "control.mu_normalized": {"min": 0.01, "max": 1.0, "num": 3, "scale": "log"},
        "control.n_taps": {"values": [30, 40]},
        "seed": {"values": [0, 1]},
    },
}


def sweep(mod=None, **kw):
    raw = copy.deepcopy(BASE)
    if mod:
        mod(raw)
    return parse_sweep(raw, **kw)


def err(mod, **kw) -> str:
    with pytest.raises(SweepError) as e:
        sweep(mod, **kw)
    return str(e.value)


def test_grid_is_the_cartesian_product_in_file_order():
    s = sweep()
    assert len(s) == 3 * 2 * 2
    np.testing.assert_allclose(s.axes[0].values, [0.01, 0.1, 1.0], rtol=1e-12)  # log spacing
    assert s.rows[0] == {"control.mu_normalized": 0.01, "control.n_taps": 30, "seed": 0}
    assert s.rows[1]["seed"] == 1 and s.rows[2]["control.n_taps"] == 40
    assert s.column("control.delay") == [5] * 12  # unswept: the base value
    assert s.group_key(0) == s.group_key(1) != s.group_key(2)  # rows differing only in seed share a group


def test_linear_axis_and_integer_rounding():
    s = sweep(lambda r: r["parameters"].update({"control.n_taps": {"min": 30, "max": 40, "num": 3}}))
    assert s.axes[1].values == (30, 35, 40)
    s = sweep(lambda r: r["parameters"].update({"control.delay": {"min": 1, "max": 2, "num": 4}}))
    assert s.axes[-1].values == (1, 2)  # rounded and de-duplicated


def test_nested_axis_resolves_inside_its_setting():
    def mod(r):
        r["control"]["mu_schedule"] = {"exponential_decay": {"decay_rate": 0.5, "transition_s": 1.0}}
        r["parameters"] = {"control.mu_schedule.exponential_decay.decay_rate": {"values": [0.1, 0.5]}}

    s = sweep(mod)
    assert [c["exponential_decay"]["decay_rate"] for c in s.column("control.mu_schedule")] == [0.1, 0.5]
    assert s.settings(0)["control"]["mu_schedule"]["exponential_decay"] == {"decay_rate": 0.1, "transition_s": 1.0}


def test_baseline_rows_one_per_seed():
    s = sweep(lambda r: r.update(baseline={"label": "thesis", "settings": {"control.n_taps": 35, "control.delay": 4}}))
    assert len(s) == 14 and s.is_baseline[-2:] == [True, True]
    assert [s.value(i, "seed") for i in (12, 13)] == [0, 1]
    assert s.value(12, "control.n_taps") == 35 and s.value(12, "control.mu_normalized") == 0.1


@pytest.mark.parametrize(
    "mod, path, words",
    [
        (lambda r: r["control"].update(n_tapps=3), "control.n_tapps", "did you mean 'n_taps'"),
        (lambda r: r.update(stgae="id"), "stgae", "did you mean 'stage'"),
        (lambda r: r.update(stage="contrl"), "stage", "did you mean 'control'"),
        (lambda r: r["parameters"].update({"control.dealy": {"values": [1]}}), 'parameters["control.dealy"]', "did you mean 'control.delay'"),
        (lambda r: r["control"].update(mu_schedule={"exponential_decy": {}}), "control.mu_schedule.exponential_decy", "did you mean 'exponential_decay'"),
        (lambda r: r["control"].update(mu_schedule={"exponential_decay": {"decay_rat": 0.1, "transition_s": 1}}),
         "control.mu_schedule.exponential_decay.decay_rat", "did you mean 'decay_rate'"),
        (lambda r: r["parameters"]["seed"].update(valus=[1]), "parameters.seed.valus", "did you mean 'values'"),
        # wrong types
        (lambda r: r["control"].update(n_taps="many"), "control.n_taps", "integer"),
        (lambda r: r["control"].update(n_taps=3.5), "control.n_taps", "integer"),
        (lambda r: r["id"].update(normalized="yes"), "id.normalized", "true or false"),
        (lambda r: r["control"].update(reference="wheel"), "control.reference", "unsprung"),
        (lambda r: r.update(parameters=[1, 2]), "parameters", "mapping"),
        (lambda r: r["parameters"].update({"control.n_taps": {"values": [30, "x"]}}), 'parameters["control.n_taps"].values[1]', "integer"),
        # empty axes
        (lambda r: r["parameters"].update({"control.n_taps": {"values": []}}), 'parameters["control.n_taps"].values', "empty"),
        (lambda r: r["parameters"].update({"control.n_taps": {"min": 30, "max": 40, "num": 0}}), 'parameters["control.n_taps"].num', ">= 1"),
        # mu <= 0
        (lambda r: r["control"].update(mu_normalized=0), "control.mu_normalized", "> 0"),
        (lambda r: r["id"].update(mu_normalized={"sprung": 0.1, "unsprung": -1}), "id.mu_normalized.unsprung", "> 0"),
        (lambda r: r["parameters"].update({"control.mu_normalized": {"min": 0, "max": 1, "num": 3}}), 'parameters["control.mu_normalized"].min', "> 0"),
        (lambda r: r["parameters"].update({"control.mu_normalized": {"values": [0.1, -0.1]}}), 'parameters["control.mu_normalized"].values[1]', "> 0"),
        # n_taps longer than the data
        (lambda r: r["parameters"].update({"control.n_taps": {"values": [30, 2001]}}), 'parameters["control.n_taps"]', "longer than the control data"),
        (lambda r: r["id"].update(n_taps=1001), "id.n_taps", "longer than the identification data"),
        # a delay no FIR of that length can use
        (lambda r: r["control"].update(delay=30), "control.delay", "no FIR of that length"),
        (lambda r: r["parameters"].update({"control.delay": {"values": [5, 35]}}), 'parameters["control.delay"]', "no FIR of that length"),
        # cutoff above Nyquist, run keys as axes, overlapping axes
        (lambda r: r["id"].update(excitation={"filters": [{"order": 4, "cutoff_hz": 600}], "rms": 1}), "id.excitation.filters[0].cutoff_hz", "fs/2"),
        (lambda r: r["parameters"].update({"fs": {"values": [500]}}), "parameters.fs", "cannot be swept"),
        (lambda r: r["parameters"].update({"control.mu_schedule": {"values": ["constant"]},
                                           "control.mu_schedule.linear": {"values": [1]}}), 'parameters["control.mu_schedule.linear"]', ""),
        (lambda r: r["control"].update(mu_normalized={"sprung": 0.1, "unsprung": 0.2}, mu_ratio_sprung=0.5), "control.mu_ratio_sprung", "either"),
        (lambda r: r.update(stage="id", duration_s=3), "duration_s", "id.duration_s"),
        (lambda r: r["control"].update(mu_ratio_sprung=0.5, mu_ratio_sprung_raw=2.0), "control.mu_ratio_sprung_raw", "not both"),
        (lambda r: r.update(baseline={"settings": {"control.n_tap": 3}}), 'baseline.settings["control.n_tap"]', "did you mean 'control.n_taps'"),
        (lambda r: r.update(baseline={"settings": {"control.delay": 300}}), 'baseline.settings["control.delay"]', "no FIR of that length"),
    ],
)
def test_bad_input_names_the_yaml_path(mod, path, words):
    msg = err(mod)
    assert msg.startswith((path + ":", path + " / ")), msg
    assert words in msg, msg


def test_grid_larger_than_max_configs():
    assert err(None, max_configs=11).startswith("parameters:")
    assert "more than --max-configs 11" in err(None, max_configs=11)
    assert len(sweep(max_configs=12)) == 12


def test_skip_invalid_drops_unusable_combinations():
    s = sweep(lambda r: (r["parameters"].update({"control.delay": {"values": [5, 35]}}), r.update(grid={"skip_invalid": True})))
    assert len(s) == 3 * 2 * 2 * 2 - 3 * 2  # delay 35 needs > 35 taps: only n_taps 40 keeps it
    assert all(s.value(i, "control.delay") < s.value(i, "control.n_taps") for i in range(len(s)))
    assert s.dropped and "no FIR of that length" in s.dropped[0]


def test_recorded_signals_csv_and_npy(tmp_path):
    n = 2500
    rng = np.random.default_rng(0)
    (tmp_path / "road.csv").write_text("time_s,sprung,unsprung,vel\n" + "\n".join(
        f"{k / 1000},{a},{b},{c}" for k, (a, b, c) in enumerate(rng.standard_normal((n, 3)))) + "\n")
    np.save(tmp_path / "exc.npy", rng.standard_normal(n))

    def mod(r):
        r["control"]["desired"] = {"file": "road.csv"}
        r["id"]["excitation"] = {"file": "exc.npy"}
        r.pop("duration_s")
        r["id"].pop("duration_s")

    s = sweep(mod, base_dir=str(tmp_path))
    assert s.config["control"]["desired"]["n_samples"] == n and s.config["id"]["excitation"]["n_samples"] == n
    from qcar_jax.sweep.config import run_samples

    assert run_samples(s, 0, "control") == n and run_samples(s, 0, "id") == n
    # a column that is not there, a CSV without a header, a mis-shaped npy, a missing file, too short
    for desired, words in [
        ({"file": "road.csv", "columns": ["sprung", "wheel"]}, "no column(s) ['wheel']"),
        ({"file": "exc.npy"}, "(n, 2)"),
        ({"file": "missing.csv"}, "not found"),
    ]:
        msg = err(lambda r, desired=desired: (mod(r), r["control"].update(desired=desired)), base_dir=str(tmp_path))
        assert msg.startswith("control.desired.file:") and words in msg, msg
    (tmp_path / "nohead.csv").write_text("1,2\n3,4\n")
    msg = err(lambda r: (mod(r), r["control"].update(desired={"file": "nohead.csv"})), base_dir=str(tmp_path))
    assert "header" in msg
    msg = err(lambda r: (mod(r), r.update(duration_s=10.0)), base_dir=str(tmp_path))
    assert msg.startswith("duration_s:") and "longer than control.desired.file" in msg
    msg = err(lambda r: (mod(r), r["id"].update(excitation={"file": "road.csv"})), base_dir=str(tmp_path))
    assert msg.startswith("id.excitation.file:") and "name one with 'column:'" in msg


def test_parse_memory():
    assert parse_memory("2GB") == 2_000_000_000
    assert parse_memory("500MB") == 500_000_000
    assert parse_memory("1.5GiB") == int(1.5 * 2**30)
    with pytest.raises(ValueError, match="--max-memory"):
        parse_memory("lots")


def test_twr_section_defaults_are_the_twr_defaults():
    """The sweep's twr: section, parse_twr and compare read one set of defaults
    (spec/twr.py's TwrSettings); only seed differs (null: the configuration's seed)."""
    from qcar_jax.spec.twr import TwrSettings

    defaults = TwrSettings().to_dict()
    got = parse_sweep({"name": "twr-defaults", "stage": "twr", "duration_s": 2.0}).value(0, "twr")
    assert set(got) == set(defaults)
    for k, v in defaults.items():
        if k == "seed":
            assert got[k] is None
        elif k == "excitation":
            assert got[k] == {"filters": [{**f, "btype": "low"} for f in v["filters"]], "rms": v["rms"]}
        else:
            assert got[k] == v, k
