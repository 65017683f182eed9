"""The sweep engine against independent references: every vmapped row equals an individual
run of the algorithms module scored by qcar_jax.metrics; masked tap counts equal grouped
(exact-length) runs; the streaming accumulator equals the metrics on full traces; the Wiener
floors match metrics.wiener_bound; selection never picks a diverged configuration."""

import copy
import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from qcar_jax import fxlms, lms, metrics
from qcar_jax.sweep import signals_np
from qcar_jax.common import wiener
from qcar_jax.sweep.accumulate import Accumulator, desired_window_sums, finish
from qcar_jax.sweep.config import parse_sweep
from qcar_jax.sweep.engine import run_sweep
from qcar_jax.sweep.outputs import select
from qcar_jax.sweep.stages import schedule_fn

FS = 1000.0
FINAL = 1000

CTL = {
    "name": "engine-test",
    "stage": "control",
    "precision": "float64",
    "duration_s": 3.0,
    "id": {"n_taps": 24, "mu_normalized": 0.3, "duration_s": 2.0},
    "control": {
        "n_taps": 24, "delay": 6, "mu_normalized": 0.2, "mu_ratio_sprung": 0.3, "leakage": 1e-4,
        "mu_schedule": {"exponential_decay": {"decay_rate": 0.3, "transition_s": 2.0}},
    },
    "engine": {"final_window": FINAL, "segment_s": 1.0, "tap_strategy": "masked", "kernel": "scan", "convergence_window_s": 2.0},
    "parameters": {
        "control.variant": {"values": ["fxlms", "prewhitened"]},
        "control.mu_normalized": {"values": [0.03, 0.15]},
        "control.n_taps": {"values": [16, 24]},
        "control.delay": {"values": [4, 9]},
        "control.power_normalization": {"values": [None, {"floor": 0.3}]},
        "seed": {"values": [0, 1]},
    },
}


@pytest.fixture(scope="module")
def ctl():
    s = parse_sweep(copy.deepcopy(CTL))
    return s, run_sweep(s)


_SCHEDULES = []


def _schedule(spec):
    """schedule_fn's optax schedule, one object per spec: it is a static argument of the jitted
    fxlms.control, so reruns of one static configuration (n_taps, variant, ...) share a compile."""
    for k, fn in _SCHEDULES:
        if k == spec:
            return fn
    _SCHEDULES.append((spec, schedule_fn(spec, FS)))
    return _SCHEDULES[-1][1]


def _individual(stage, i):
    """Row i rerun alone with fxlms.control, μ from its own filtered-reference power."""
    s = stage.sweep
    job = stage.jobs[i]
    sig = stage.signals(job.group)
    desired, models = jnp.asarray(sig["desired"]), jnp.asarray(sig["models"])
    ref = s.value(i, "control.reference")
    f = fxlms.filtered_reference(fxlms.reference_signal(desired, ref), models)
    mun = np.array(job.mu_normalized)
    pn = s.value(i, "control.power_normalization")
    mu = mun / (job.n_taps * jnp.mean(f**2, axis=0))  # mu = mu_n / (N P_f), by hand
    if pn is not None:  # power-normalised: mu = mu_n * P̄ / (N * P_f), P̄ the desired's mean square
        mu = mu * np.mean(np.asarray(sig["desired"]) ** 2, axis=0)
        pn = {k: v for k, v in pn.items() if v is not None}
    plant = signals_np.state_space(sig["mats"], FS)
    res = fxlms.control(desired, plant, models, job.n_taps, job.delay, mu, reference=ref,
                        leakage=s.value(i, "control.leakage"), power_normalization=pn,
                        variant=s.value(i, "control.variant"), mu_schedule=_schedule(s.value(i, "control.mu_schedule")))
    d_del = res.error + res.response
    return {
        "rms_error_pct": np.asarray(metrics.rms_error_pct(res.error, d_del, FINAL)),
        "db_reduction": np.asarray(metrics.db_reduction(res.error, d_del, FS, FINAL)),
        "convergence_time_s": np.asarray(metrics.convergence_time_s(res.error, FS, window_s=2.0, final_window=FINAL)),
        "diverged": bool(np.any(np.asarray(metrics.diverged(res.error, d_del, FINAL)))),
    }


def test_vmapped_rows_equal_individual_runs(ctl):
    s, r = ctl
    # index = variant, mu, n_taps, delay, power normalisation, seed (2 values each, last fastest):
    # these rows cover both values of every axis in two static configurations of fxlms.control
    # (fxlms 16 taps no normalisation; prewhitened 24 taps power-normalised): two compiles
    picks = [0, 21, 43, 46]  # none of them diverges on the default plant (rig loop delay 1)
    n_div = 0
    for i in picks:
        ref = _individual(r.stage, i)
        assert bool(r.rows["diverged"][i]) == ref["diverged"]
        if not np.all(np.asarray(ref["rms_error_pct"]) < 1e3):  # blown up: flagged alike, numbers not compared
            n_div += 1
            continue
        for m in ("rms_error_pct", "db_reduction"):
            got = np.array([r.rows[f"{m}_sprung"][i], r.rows[f"{m}_unsprung"][i]])
            # a dB figure near 0 (e.g. 0.577 dB) has no relative precision of its own:
            # allow 1e-8 dB absolute (a 2e-9 relative change of the error power) on top of rtol 1e-9
            np.testing.assert_allclose(got, ref[m], rtol=1e-9, atol=1e-8 if m == "db_reduction" else 0,
                                       err_msg=f"row {i} {m}")
        got = np.array([r.rows["convergence_time_s_sprung"][i], r.rows["convergence_time_s_unsprung"][i]])
        np.testing.assert_allclose(got, ref["convergence_time_s"], atol=1e-9)
    assert len({s.value(i, "control.variant") for i in picks}) == 2
    assert n_div == 0


def test_identification_phase_equals_identify_plant(ctl):
    s, r = ctl
    st = r.stage
    for k, job in enumerate(st.id_runner.jobs):
        x, d, _px = st.id_runner.signals(job.group)
        mu = np.array(job.mu_normalized) / (job.n_taps * np.mean(x**2))
        res = lms.identify_plant(jnp.asarray(x), jnp.asarray(d), jnp.asarray(mu), job.n_taps)
        np.testing.assert_allclose(st.models[k], np.asarray(res.weights), rtol=1e-9, atol=1e-15)
        np.testing.assert_allclose(st.id_results["rms_error_pct"][k], np.asarray(metrics.rms_error_pct(res.error, d, FINAL)), rtol=1e-9)
    # rows report the ID error of the models they used
    rows = [i for i in range(len(s)) if s.value(i, "seed") == 1]
    assert np.all(r.rows["id_validation_rms_error_pct_unsprung"][rows] == r.rows["id_validation_rms_error_pct_unsprung"][rows[0]])


def test_masked_tap_counts_equal_grouped_exact_lengths(ctl):
    s, r = ctl
    raw = copy.deepcopy(CTL)
    raw["parameters"]["control.variant"] = {"values": ["fxlms"]}
    raw["engine"]["tap_strategy"] = "grouped"
    s2 = parse_sweep(raw)
    r2 = run_sweep(s2)
    assert {c["batch"] for c in r2.chunks if c["phase"] == "control"} == {"control fxlms n_taps=16", "control fxlms n_taps=24"}
    fx = [i for i in range(len(s)) if s.value(i, "control.variant") == "fxlms"]
    assert [s.rows[i] | {"control.variant": None} for i in fx] == [s2.rows[j] | {"control.variant": None} for j in range(len(s2))]
    for m in ("rms_error_pct_sprung", "rms_error_pct_unsprung", "db_reduction_unsprung", "wiener_rms_error_pct_sprung"):
        np.testing.assert_allclose(r2.rows[m], r.rows[m][fx], rtol=1e-6, err_msg=m)


def test_mu_columns_and_ratio(ctl):
    s, r = ctl
    i = 3
    assert r.rows["mu_normalized_unsprung"][i] == s.value(i, "control.mu_normalized")
    assert math.isclose(r.rows["mu_normalized_sprung"][i], 0.3 * s.value(i, "control.mu_normalized"))
    n_taps = s.value(i, "control.n_taps")
    pbar = 1.0
    if s.value(i, "control.power_normalization") is not None:  # mu_n = mu N P_f / P̄ (qcar_jax.spec.stepsize)
        pbar = float(np.mean(r.stage.signals(r.stage.jobs[i].group)["desired"][:, 1] ** 2))
    np.testing.assert_allclose(r.rows["mu_unsprung"][i] * n_taps * r.rows["filtered_reference_power_unsprung"][i] / pbar,
                               r.rows["mu_normalized_unsprung"][i], rtol=1e-12)


def test_wiener_floors_against_metrics():
    rng = np.random.default_rng(3)
    n, L = 3000, 12
    x = rng.standard_normal((n, 1))
    h = rng.standard_normal(20) * np.exp(-np.arange(20) / 4)
    d = np.convolve(x[:, 0], h)[:n, None] + 0.01 * rng.standard_normal((n, 1))
    fl = wiener.Floors(x, d, 800)
    np.testing.assert_allclose(fl.per_path(L), [metrics.wiener_bound(x[:, 0], d[:, 0], L, window=800).rms_error_pct], rtol=1e-8)
    # the band-limited control regressor of the thesis plant: never below the exact LS floor, close to it
    from qcar_jax import plant

    p = plant.QuarterCarParams.thesis()
    des = signals_np.simulate(signals_np.discrete_matrices(p, FS, "zoh"),
                              signals_np.shaped_noise(0, 1, 6000, [{"order": 4, "cutoff_hz": 50.0}], 0.05, FS))
    mats = signals_np.discrete_matrices(p, FS, "tustin")
    g = signals_np.simulate(mats, des[:, 1])
    ref = metrics.wiener_control(des, signals_np.state_space(mats, FS), 80, 30, window=1500, path_weights=[0.2, 1.0])
    fl = wiener.Floors(g, des, 1500)
    per, joint = fl.per_path(80, 30), fl.joint(80, 30, [0.2, 1.0])
    assert np.all(per >= ref.per_path.rms_error_pct * (1 - 1e-9)) and np.all(per <= ref.per_path.rms_error_pct * 1.03)
    np.testing.assert_allclose(joint, ref.joint.rms_error_pct, rtol=0.03)


def test_accumulator_equals_metrics_on_full_traces():
    rng = np.random.default_rng(1)
    n, C = 2600, 3
    e = rng.standard_normal((C, n, 2)) * np.linspace(2, 0.2, n)[None, :, None]
    d = rng.standard_normal((n, 2)) * 3
    e[2, 1500, 0] = np.nan  # one diverged configuration
    acc = Accumulator(n=n, window=100, final=700, fs=FS)
    ej = jnp.asarray(e)

    @jax.jit
    def blocks(a, T_arr):
        T = T_arr.shape[0]

        def body(a, b):
            return acc(a, b * T, jax.lax.dynamic_slice_in_dim(ej, b * T, T, axis=1)), None

        return jax.lax.scan(body, a, jnp.arange(n // T))[0]

    ref = [(metrics.rms_error_pct(e[c], d, 700), metrics.db_reduction(e[c], d, FS, 700),
            metrics.convergence_time_s(e[c], FS, window_s=2.0, final_window=700)) for c in range(2)]
    for T in (1, 37):  # sample by sample; blocks straddling the 100-sample convergence blocks, a partial last block
        a = blocks(acc.init(C, jnp.float64), jnp.zeros(T))
        if n % T:
            a = acc(a, (n // T) * T, ej[:, (n // T) * T :])
        s2, senv = desired_window_sums(d, n, 700, FS)
        m = finish(a, acc, np.broadcast_to(s2, (C, 2)), np.broadcast_to(senv, (C, 2)), smooth_s=2.0)
        for c in range(2):
            np.testing.assert_allclose(m["rms_error_pct"][c], ref[c][0], rtol=1e-10)
            np.testing.assert_allclose(m["db_reduction"][c], ref[c][1], rtol=1e-9)
            np.testing.assert_allclose(m["convergence_time_s"][c], ref[c][2], atol=1e-9)
        assert list(m["diverged"]) == [False, False, True]


def test_selection_skips_diverged_and_breaks_ties_by_convergence():
    raw = {"name": "sel", "stage": "id", "id": {"duration_s": 1.0, "n_taps": 10},
           "parameters": {"id.mu_normalized": {"values": [0.1, 0.2, 0.3, 0.4]}, "seed": {"values": [0, 1]}},
           "metric": {"name": "rms_error_pct_max", "aggregate": "max_over_seeds"}}
    s = parse_sweep(raw)
    # rows: (mu, seed) in order (0.1,0),(0.1,1),(0.2,0),(0.2,1),(0.3,0),(0.3,1),(0.4,0),(0.4,1)
    rms = np.array([1.0, 3.0, 2.0, 2.5, 0.5, 0.6, 2.0, 2.5])
    conv = np.array([5.0, 5.0, 9.0, 9.0, 1.0, 1.0, 4.0, 4.0])
    div = np.array([False, False, False, False, False, True, False, False])
    rows = {"rms_error_pct_max": rms, "diverged": div, "convergence_time_s_max": conv}
    sel = select(s, rows)
    # mu 0.3 has the lowest error but diverged in seed 1: never selected; mu 0.2 and 0.4 tie at
    # max 2.5 (< 3.0 of mu 0.1) and mu 0.4 converges faster
    assert s.value(sel["index"], "id.mu_normalized") == 0.4 and sel["value"] == 2.5
    assert s.value(sel["index"], "seed") == 1  # the worst seed is exported for max_over_seeds
    rows["rms_error_pct_max"] = rms.copy()
    rows["rms_error_pct_max"][6] = 2.6
    s.metric = dataclasses.replace(s.metric, aggregate="mean_over_seeds")
    sel = select(s, rows)
    assert s.value(sel["index"], "id.mu_normalized") == 0.1 and sel["value"] == 2.0
    rows["diverged"] = np.ones(8, bool)
    assert select(s, rows)["index"] is None


def test_fast_kernels_equal_the_plain_scan():
    """engine.kernel: fast runs eligible batches through qcar_jax.kernels (ID: lms_sweep per
    path; control: fxlms_sweep) with the same streaming accumulator. The control phase's two
    signal groups (seeds) run as ONE kernel call (the groups' signals a batched argument); with
    ``engine.max_chunk: 6`` a chunk cuts a group (padded slabs): the same rows."""
    raw = {"name": "k", "stage": "control", "precision": "float64", "duration_s": 2.0,
           "id": {"n_taps": 16, "mu_normalized": 0.3, "duration_s": 1.0},
           "control": {"n_taps": 24, "delay": 5, "mu_normalized": 0.1, "mu_ratio_sprung": 0.3},
           "engine": {"final_window": 800, "kernel": "fast", "block": 16, "convergence_window_s": 0.5},
           "parameters": {"control.mu_normalized": {"values": [0.05, 0.2]}, "control.n_taps": {"values": [12, 24]},
                          "control.delay": {"values": [3, 7]}, "seed": {"values": [0, 1]}}}
    fast = run_sweep(parse_sweep(copy.deepcopy(raw)))
    assert {c["kernel"] for c in fast.chunks} == {"fast"}
    control = [c for c in fast.chunks if c["phase"] == "control"]
    assert [(c["configs"], c["groups"]) for c in control] == [(16, 2)]
    cut = copy.deepcopy(raw)
    cut["engine"]["max_chunk"] = 6
    cut = run_sweep(parse_sweep(cut))
    assert [(c["configs"], c["groups"]) for c in cut.chunks if c["phase"] == "control"] == [(6, 2), (6, 2), (4, 2)]
    raw["engine"]["kernel"] = "scan"
    plain = run_sweep(parse_sweep(raw))
    for m in ("rms_error_pct_sprung", "rms_error_pct_unsprung", "db_reduction_sprung", "convergence_time_s_unsprung",
              "id_validation_rms_error_pct_sprung", "id_validation_rms_error_pct_unsprung", "id_misalignment_db_sprung"):
        for r in (fast, cut):
            np.testing.assert_allclose(r.rows[m], plain.rows[m], rtol=1e-9, equal_nan=True, err_msg=m)
    assert list(fast.rows["diverged"]) == list(plain.rows["diverged"]) == list(cut.rows["diverged"])


def test_power_normalised_sweep_error_is_amplitude_free():
    """The sweep's power-normalised FxLMS (floor_ratio): the desired response at x0.1, x1 and x10
    (control.desired.rms axis) gives the same RMS error % to 1e-6 in float64 — mu_n is unit-free.
    (This tiny plant/model pair does not converge well; the point is that the adaptation, which
    moves the error from ~100 % here, is identical at every amplitude: with the raw step of the
    un-normalised rule it would be 100x weaker at x10 and 100x stronger at x0.1.)"""
    raw = copy.deepcopy(CTL)
    raw["duration_s"] = 8.0
    raw["control"].update(power_normalization={"floor_ratio": 1.0}, mu_schedule="constant", leakage=0.0, mu_normalized=0.01)
    raw["parameters"] = {"control.desired.rms": {"values": [0.005, 0.05, 0.5]}}
    r = run_sweep(parse_sweep(raw))
    for p in ("sprung", "unsprung"):
        v = np.asarray(r.rows[f"rms_error_pct_{p}"])
        assert np.all(np.isfinite(v)) and abs(v[1] - 100.0) > 5.0, v  # it adapted (to better or worse)
        np.testing.assert_allclose(v, v[1], rtol=1e-6, err_msg=p)


class _HalfStage:
    """A stage runner that forgets most of the protocol."""

    def __init__(self, sweep, dtype, tap_strategy=None):
        self.name, self.notes = "half", []

    def phases(self):
        return []


def test_every_registered_stage_implements_the_protocol(monkeypatch):
    """id / control (ideal and rig-like plant) and twr all build a protocol.Stage with every
    member; a runner that returns less is refused when the stage is made, naming what is missing."""
    import dataclasses

    from qcar_jax.sweep import registry
    from qcar_jax.sweep.engine import make_stage
    from qcar_jax.sweep.protocol import Phase, Stage, missing_members

    base = {"name": "protocol-test", "id": {"n_taps": 8, "duration_s": 1.0}}  # (twr: the id section is unused)
    control = {"duration_s": 2.0, "control": {"n_taps": 8, "delay": 2}}
    cases = [("id", {}), ("control", control), ("id", {"plant": {"effects": "rig-like"}}),
             ("control", {**control, "plant": {"effects": "rig-like"}}),
             ("twr", {"duration_s": 2.0, "twr": {"id_duration_s": 1.0, "nperseg": 256}})]
    kinds = set()
    for stage_name, extra in cases:
        st = make_stage(parse_sweep({**copy.deepcopy(base), "stage": stage_name, **extra}), jnp.float64)
        kinds.add(type(st).__name__)
        assert isinstance(st, Stage) and missing_members(st) == [] and st.name == stage_name
        assert isinstance(st.notes, list) and all(isinstance(p, Phase) for p in st.phases())
        if stage_name == "twr":  # no online rig settings: no best.yaml
            assert st.tap_strategy is None and st.rig_settings(0, {}) is None
        else:
            assert st.tap_strategy in ("masked", "grouped")
            assert st.write_extra("/nonexistent", 0, None, {}) == []
    assert kinds == {"IdStage", "ControlStage", "RigIdStage", "RigControlStage", "TwrStage"}
    monkeypatch.setitem(registry.STAGES, "id", dataclasses.replace(registry.STAGES["id"], runner=f"{__name__}:_HalfStage"))
    with pytest.raises(TypeError, match=r"lacks tap_strategy, rows, trace, rig_settings, write_extra of qcar_jax\.sweep\.protocol\.Stage"):
        make_stage(parse_sweep({**copy.deepcopy(base), "stage": "id"}), jnp.float64)


def test_wiener_floors_computed_once_per_signal_set(monkeypatch):
    """Rows that differ only in ID settings or the variant share their signals: their floors
    are built once per (seed, DAC delay) and equal metrics.wiener_control of each row."""
    from qcar_jax.sweep import stages

    built = []

    class CountingFloors(wiener.Floors):
        def __init__(self, *a, **k):
            built.append(1)
            super().__init__(*a, **k)

    monkeypatch.setattr(stages.wiener, "Floors", CountingFloors)
    cfg = {
        "name": "floors-once", "stage": "control", "precision": "float64", "duration_s": 2.0,
        "id": {"n_taps": 12, "mu_normalized": 0.3, "duration_s": 1.0},
        "control": {"n_taps": 16, "delay": 4, "mu_normalized": 0.1, "mu_ratio_sprung": 0.3},
        "engine": {"final_window": 800, "kernel": "scan"},
        "parameters": {
            "id.mu_normalized": {"values": [0.1, 0.3]},
            "control.variant": {"values": ["fxlms", "prewhitened"]},
            "control.dac_delay": {"values": [0, 1]},
            "seed": {"values": [3]},  # one seed: seeds only add signal sets of the same kind
        },
    }
    s = parse_sweep(cfg)
    r = run_sweep(s)
    st = r.stage
    assert len(st.group_ids.values) == 4  # ID model × variant
    assert len(built) == 2  # one per DAC delay
    for i in range(len(s)):
        sig = st.signals(st.jobs[i].group)
        lam = [r.rows["mu_sprung"][i], r.rows["mu_unsprung"][i]]
        ref = metrics.wiener_control(sig["desired"], signals_np.state_space(sig["mats"], FS), 16, 4,
                                     window=800, dac_delay=st.jobs[i].dac_delay, path_weights=lam)
        per = np.array([r.rows[f"wiener_rms_error_pct_{p}"][i] for p in ("sprung", "unsprung")])
        joint = np.array([r.rows[f"wiener_joint_rms_error_pct_{p}"][i] for p in ("sprung", "unsprung")])
        assert np.all(per >= ref.per_path.rms_error_pct * (1 - 1e-9)) and np.all(per <= ref.per_path.rms_error_pct * 1.03), i
        np.testing.assert_allclose(joint, ref.joint.rms_error_pct, rtol=0.03, err_msg=f"row {i}")
