"""spec.sweep: the run-level sections of a sweep (metric, engine, output, grid) as frozen
values with their defaults once, built by parse_sweep and read by the engine and outputs."""

import dataclasses
import os

import pytest

from qcar_jax.spec.sweep import ENGINE, GRID, OUTPUT, EngineSpec, GridSpec, MetricSpec, OutputSpec
from qcar_jax.sweep.config import SweepError, parse_sweep

BASE = {"name": "s", "stage": "id", "id": {"duration_s": 1.0, "n_taps": 8}}


def test_section_defaults_are_the_dataclasses():
    for section, cls in ((ENGINE, EngineSpec), (GRID, GridSpec)):
        assert {k: v.default for k, v in section.fields.items()} == dataclasses.asdict(cls())
    assert {k: v.default for k, v in OUTPUT.fields.items() if k != "dir"} == \
        {k: v for k, v in dataclasses.asdict(OutputSpec("x")).items() if k != "dir"}


def test_parse_sweep_builds_the_specs():
    s = parse_sweep(BASE)
    assert s.engine_spec == EngineSpec() and s.grid == GridSpec()
    assert s.output == OutputSpec(os.path.join("runs", "s"))
    assert s.metric == MetricSpec("validation_rms_error_pct_max")  # stage id's default metric
    raw = {**BASE, "parameters": {"seed": {"values": [0, 1]}, "id.n_taps": {"values": [4, 8]}},
           "metric": {"name": "rms_error_pct_unsprung", "goal": "minimize", "aggregate": "robust", "over": ["id.n_taps"], "tolerance": 0.1},
           "engine": {"final_window": 500, "kernel": "scan", "convergence_window_s": 0.5},
           "output": {"dir": os.path.join("runs", "x"), "plots": False, "keep_best": 2}, "grid": {"skip_invalid": True}}
    s = parse_sweep(raw)
    assert s.metric == MetricSpec("rms_error_pct_unsprung", "minimize", "robust", 0.1, ("id.n_taps",))
    assert s.metric.to_dict() == {"name": "rms_error_pct_unsprung", "goal": "minimize", "aggregate": "robust",
                                  "tolerance": 0.1, "over": ["id.n_taps"]} == s.config["metric"]
    assert s.engine_spec == EngineSpec(final_window=500, kernel="scan", convergence_window_s=0.5)
    assert s.output == OutputSpec(os.path.join("runs", "x"), plots=False, keep_best=2) and s.grid.skip_invalid
    with pytest.raises(dataclasses.FrozenInstanceError):
        s.engine_spec.final_window = 1
    with pytest.raises(SweepError, match="metric.over"):
        parse_sweep({**raw, "metric": {"aggregate": "robust"}})
