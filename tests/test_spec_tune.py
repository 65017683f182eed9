"""spec/tune.py: the ``tune:`` section as one frozen dataclass (TuneSettings) with its defaults
once, validated by the schema kit (errors name ``tune.<key>``), read back from its to_dict()."""

import dataclasses

import pytest

from qcar_jax.spec.schema import SpecError
from qcar_jax.spec.tune import FIELDS, MAX_ITERATIONS, MAX_STARTS, TUNABLE, TuneSettings, parse_tune

# the defaults as docs/tuning.md states them (and as tune.json recorded them before the dataclass)
DEFAULTS = {
    "start": None, "params": None, "metric": "final_window", "path_weights": [0.5, 0.5], "seeds": None,
    "duration_s": None, "starts": 4, "spread": 2.0, "iterations": 30, "learning_rate": 0.1, "explode_db": 3.0,
    "lr_decay": 0.5, "min_learning_rate": 1e-3, "checkpoint_chunk": 1000,
}


def test_defaults_are_the_documented_ones_and_params_default_to_the_stage_step():
    assert TuneSettings().to_dict() == DEFAULTS
    assert list(FIELDS) == list(DEFAULTS)  # one validator per field, in the dataclass's order
    for stage in ("id", "control"):
        s = parse_tune(None, stage)
        assert s.params == (f"{stage}.mu_normalized",)
        assert s.to_dict() == {**DEFAULTS, "params": [f"{stage}.mu_normalized"]}
        assert parse_tune({}, stage) == s
    assert TuneSettings().chunk == 1000 and parse_tune({"checkpoint_chunk": 0}, "id").chunk is None


def test_round_trip_through_to_dict_keeps_every_value_and_type():
    raw = {"start": "/x/best.yaml", "params": ["control.leakage", "control.reference"], "metric": "time_weighted",
           "path_weights": [1, 0], "seeds": [3, 1], "duration_s": 12, "starts": 7, "spread": 3, "iterations": 5,
           "learning_rate": "5e-2", "explode_db": 1, "lr_decay": 0.25, "min_learning_rate": 1e-4, "checkpoint_chunk": 0}
    s = parse_tune(raw, "control")
    assert s.path_weights == (1.0, 0.0) and s.seeds == (3, 1) and s.learning_rate == 0.05
    d = s.to_dict()
    assert d == {**raw, "path_weights": [1.0, 0.0], "duration_s": 12.0, "spread": 3.0, "learning_rate": 0.05,
                 "explode_db": 1.0}
    assert [type(v) for v in d.values()] == [str, list, str, list, list, float, int, float, int, float, float, float,
                                            float, int]
    assert parse_tune(d, "control") == s  # the recorded form reads back to the same settings


@pytest.mark.parametrize("raw, stage, message", [
    ({"iteratons": 3}, "control", "tune.iteratons: unknown key (did you mean 'iterations'?)"),
    ({"starts": 0}, "control", f"tune.starts: must be an integer >= 1 and <= {MAX_STARTS}, got 0"),
    ({"starts": 2.5}, "control", "tune.starts: must be an integer"),
    ({"iterations": MAX_ITERATIONS + 1}, "id", f"tune.iterations: must be an integer >= 0 and <= {MAX_ITERATIONS}"),
    ({"metric": "final_windw"}, "id", ("tune.metric: must be one of ['final_window', 'time_weighted'], got 'final_windw' "
                                       "(did you mean 'final_window'?)")),
    ({"path_weights": [0, 0]}, "id", "tune.path_weights: must be [w_sprung, w_unsprung], both >= 0 and not both 0"),
    ({"path_weights": [1, -1]}, "id", "tune.path_weights[1]: must be a number >= 0"),
    ({"seeds": [0, -1]}, "id", "tune.seeds[1]: must be an integer >= 0"),
    ({"seeds": list(range(1001))}, "id", "tune.seeds: has 1001 seeds, more than the 1000 allowed"),
    ({"lr_decay": 1.0}, "id", "tune.lr_decay: must be < 1, got 1.0"),
    ({"spread": 0.5}, "id", "tune.spread: must be a number >= 1, got 0.5"),
    ({"duration_s": 0}, "id", "tune.duration_s: must be a number > 0 or null"),
    ({"params": ["control.leakage"]}, "id", "tune.params[0]: 'control.leakage' cannot be tuned in a stage id sweep"),
    ({"params": "id.leakge"}, "id", "tune.params: 'id.leakge' cannot be tuned in a stage id sweep (did you mean 'id.leakage'?)"),
    ({"params": ["id.leakage", "id.leakage"]}, "id", "tune.params: has repeated entries"),
    ({"params": []}, "id", "tune.params: must be a non-empty list of settings out of"),
    ([1, 2], "id", "tune: must be a mapping with keys"),
])
def test_errors_name_the_key(raw, stage, message):
    with pytest.raises(SpecError) as e:
        parse_tune(raw, stage)
    assert str(e.value).startswith(message), str(e.value)
    assert e.value.path == message.split(":")[0]


def test_a_stage_that_cannot_be_tuned_is_refused():
    assert set(TUNABLE) == {"id", "control"}
    with pytest.raises(ValueError, match=r"stage 'twr' cannot be tuned"):
        parse_tune({}, "twr")


def test_frozen_and_the_flag_overrides_keep_the_bounds():
    s = parse_tune({"starts": 3, "iterations": 9}, "control")
    with pytest.raises(dataclasses.FrozenInstanceError):
        s.starts = 5
    assert s.overridden() == s
    t = s.overridden(iterations=0, starts=MAX_STARTS)
    assert (t.iterations, t.starts) == (0, MAX_STARTS) and (s.iterations, s.starts) == (9, 3)
    assert dataclasses.replace(t, iterations=9, starts=3) == s
    with pytest.raises(SpecError, match=rf"^--starts: must be an integer in \[1, {MAX_STARTS}\], got 0$"):
        s.overridden(starts=0)
    with pytest.raises(SpecError, match=rf"^--iterations: must be an integer in \[0, {MAX_ITERATIONS}\], got -1$"):
        s.overridden(iterations=-1)
