"""Selection and the run directory: ``results.csv``, ``summary.json``, ``best.yaml`` (+
``best_models.npz``) and the plots — every file written atomically (temp file + rename).

A run's files are written together into a hidden staging folder of the run directory and
then swapped in (:func:`qcar_jax.common.io.staged_outputs`): every file an earlier run left there
that the sweep owns (:func:`owns`) is removed first, so a rerun that selects nothing (every
configuration diverged) leaves no earlier ``best.yaml``, ``best_models.npz``, plot or
``summary.json`` beside its ``results.csv``. ``summary.json`` is moved in last: its presence
marks a complete set.

Selection (:func:`select`): configurations are grouped by their settings up to the seed; a
group is eligible only if no seed diverged and its aggregated metric is finite; the best
eligible group by ``metric.goal`` wins, and groups within ``metric.tolerance`` (relative) of
it are ties, broken by the faster convergence (mean over seeds of the slower path's
convergence time). The row exported to ``best.yaml`` is the winning group's seed whose metric
is nearest the aggregate (for ``max_over_seeds``: its worst seed).
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import re

import numpy as np

from qcar_jax.common.io import (
    read_bytes_bounded,
    staged_outputs,
    write_json_atomic,
    write_text_atomic,
)
from qcar_jax.sweep import robust
from qcar_jax.sweep.config import Sweep

_METRIC_PREFIXES = ("validation_rms_error_pct", "misalignment_db", "running_rms_error_pct", "rms_error_pct",
                    "db_reduction", "convergence_time_s", "wiener", "id_", "diverged")

__all__ = ["OWNED_FILES", "owns", "result_columns", "select", "write_outputs", "write_results_csv"]

# every file a sweep may write into its run directory (besides resume/): a rerun replaces them all
OWNED_FILES = ("results.csv", "summary.json", "best.yaml", "best_models.npz", "best_controller.npz", "learning_curves.png", "detail.png",
               "twr_iterations.csv", "best_twr.yaml", "best_drive.npy")
_OWNED_PLOT = re.compile(r"(metric|heatmap)_[A-Za-z0-9_.\-]*\.png")

def select(sweep: Sweep, rows: dict) -> dict:
    """Pick the best configuration; returns a dict with ``index`` (row for best.yaml, or None),
    ``group`` rows, the aggregated ``value``, and a ranked ``top`` list of groups."""
    m = sweep.metric
    name, goal, agg, tol = m.name, m.goal, robust.aggregate_fn(m.aggregate, m.goal), m.tolerance
    _gid, members = robust.selection_groups(sweep)
    vals = np.asarray(rows[name], float)
    div = np.asarray(rows["diverged"], bool)
    conv = np.asarray(rows["convergence_time_s_max"], float)
    table = []
    for g, idx in enumerate(members):
        diverged = bool(div[idx].any())
        value = robust.group_value(vals[idx], div[idx], agg)
        c = conv[idx]
        table.append({"group": g, "rows": idx, "value": value, "diverged": diverged,
                      "convergence_time_s": float(np.mean(c)) if np.all(np.isfinite(c)) else math.inf})
    ok = [t for t in table if math.isfinite(t["value"])]
    sign = 1.0 if goal == "minimize" else -1.0
    ranked = sorted(ok, key=lambda t: (sign * t["value"], t["convergence_time_s"]))
    out = {"metric": name, "goal": goal, "aggregate": m.aggregate, "n_groups": len(table),
           "n_eligible": len(ok), "n_diverged_groups": sum(t["diverged"] for t in table)}
    if not ranked:
        out.update(index=None, group=None, value=None, top=[], ties=0)
        return out
    best_v = ranked[0]["value"]
    ties = [t for t in ranked if abs(t["value"] - best_v) <= tol * abs(best_v)]
    best = min(ties, key=lambda t: t["convergence_time_s"])
    idx = best["rows"]
    rep = idx[int(np.argmin(np.abs(vals[idx] - best["value"])))]
    out.update(index=int(rep), group=best, value=best["value"], ties=len(ties) - 1,
               top=[t for t in ranked[:10]])
    return out


# --------------------------------------------------------------------------- results.csv
def result_columns(sweep: Sweep, rows: dict) -> list[str]:
    axis = [p for p in sweep.axis_paths if p != "seed"]
    lead = ["config", "group", "baseline", "seed"] + axis
    return lead + [k for k in rows if k not in lead]


def _fmt(v) -> str:
    if isinstance(v, (bool, np.bool_)):
        return "true" if v else "false"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, (float, np.floating)):
        v = float(v)
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return f"{v:.9g}"
    if v is None:
        return ""
    if isinstance(v, (dict, list)):
        return json.dumps(v, separators=(",", ":"))
    return str(v)


def results_table(sweep: Sweep, rows: dict) -> tuple[list[str], list[list]]:
    gid, _ = robust.selection_groups(sweep)
    cols = result_columns(sweep, rows)
    axis = [p for p in sweep.axis_paths if p != "seed"]
    axis_cols = {p: sweep.column(p) for p in axis}
    seeds = sweep.column("seed")
    data = []
    for i in range(len(sweep)):
        r = [i, int(gid[i]), bool(sweep.is_baseline[i]), seeds[i]] + [axis_cols[p][i] for p in axis]
        r += [rows[k][i] for k in cols[len(r):]]
        data.append(r)
    return cols, data


def write_results_csv(path: str, sweep: Sweep, rows: dict) -> None:
    cols, data = results_table(sweep, rows)
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(cols)
    for r in data:
        w.writerow([_fmt(v) for v in r])
    write_text_atomic(path, buf.getvalue())


# --------------------------------------------------------------------------- summary / best
def _metrics_of(rows: dict, i: int) -> dict:
    out = {}
    for k, v in rows.items():
        x = v[i]
        if isinstance(x, (np.bool_, bool)):
            out[k] = bool(x)
        else:
            x = float(x)
            out[k] = x if math.isfinite(x) else None
    return out


def _group_summary(sweep: Sweep, rows: dict, g: dict, name: str) -> dict:
    idx = g["rows"]
    keys = [k for k in rows if k.startswith(_METRIC_PREFIXES) and k != "diverged"]
    agg = {}
    for k in keys:
        v = np.asarray(rows[k], float)[idx]
        agg[k] = {"mean": _num(np.mean(v)), "max": _num(np.max(v)), "min": _num(np.min(v))}
    over = robust.over_paths(sweep)
    overrides = {q: v for q, v in sweep.rows[idx[0]].items() if q not in over}
    return {"settings": overrides, "seeds": [sweep.value(i, "seed") for i in idx], "rows": idx,
            "diverged": bool(g["diverged"]), name: g["value"], "over_seeds": agg}


def _num(x):
    x = float(x)
    return x if math.isfinite(x) else None


def _rig_settings(stage, i: int, trace: dict):
    """The stage's ``RigSettings`` of configuration ``i`` (None: the stage has none); a selection
    the rig cannot run is an error naming best.yaml and the key."""
    try:
        return stage.rig_settings(i, trace)
    except ValueError as exc:
        raise ValueError(f"best.yaml: the selected configuration has no rig-settings form: {exc}") from None


def _dump_settings(settings, metrics: dict, models, path: str) -> None:
    """``best.yaml`` (``settings``: the stage's checked ``RigSettings``, written by its ``dump``)
    and ``best_models.npz``. A selection the rig cannot run is an error naming best.yaml and the
    key (never an unchecked file)."""
    from qcar_jax.common.model_files import dump_models

    try:
        settings.replace(metrics=metrics).dump(path)
    except ValueError as exc:
        raise ValueError(f"best.yaml: the selected configuration has no rig-settings form: {exc}") from None
    if models is not None:
        dump_models(os.path.join(os.path.dirname(path), "best_models.npz"), models)


def _plain(o):
    if isinstance(o, dict):
        return {str(k): _plain(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_plain(v) for v in o]
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, float) and not math.isfinite(o):
        return None
    return o


def _listed_files(out_dir: str) -> set[str]:
    """The file names an earlier run's ``summary.json`` lists (empty when there is none)."""
    try:
        listed = json.loads(read_bytes_bounded(os.path.join(out_dir, "summary.json"), max_bytes=64 * 2**20)).get("files", [])
    except (ValueError, AttributeError, FileNotFoundError):
        return set()
    return {f for f in listed if isinstance(f, str) and f and os.path.basename(f) == f and not f.startswith(".")} \
        if isinstance(listed, list) else set()


def owns(name: str, listed: frozenset | set = frozenset()) -> bool:
    """Whether ``name`` (a file of a run directory) is a sweep output (or one ``listed`` by the
    earlier run's summary.json): the files a rerun replaces."""
    return name in OWNED_FILES or bool(_OWNED_PLOT.fullmatch(name)) or name in listed


def write_outputs(result, out_dir: str, *, plots: bool = True, log=print) -> dict:
    """Write the run directory for a :class:`~qcar_jax.sweep.engine.SweepResult`; returns the summary.

    The files are staged and swapped in together: an earlier run's outputs never stay beside
    this run's (see the module docstring)."""
    listed = _listed_files(out_dir)
    with staged_outputs(out_dir, owned=lambda nm: owns(nm, listed), last="summary.json") as stage_dir:
        return _write_run_files(result, stage_dir, plots=plots)


def _write_run_files(result, out_dir: str, *, plots: bool) -> dict:
    import time

    from qcar_jax import __version__

    sweep, stage, rows = result.sweep, result.stage, result.rows
    t0 = time.perf_counter()
    sel = select(sweep, rows)
    notes = list(stage.notes)
    write_results_csv(os.path.join(out_dir, "results.csv"), sweep, rows)
    files = ["results.csv"]
    traces = {}
    best_i = sel["index"]
    keep = sweep.output.keep_best
    top_rows = []
    for t in sel["top"][:keep]:
        r = t["rows"][int(np.argmin(np.abs(np.asarray(rows[sel["metric"]], float)[t["rows"]] - t["value"])))]
        top_rows.append(int(r))
    if best_i is not None and best_i not in top_rows:
        top_rows.insert(0, best_i)
    base_rows = [i for i, b in enumerate(sweep.is_baseline) if b]
    t_tr = time.perf_counter()
    for i in top_rows + base_rows[:1]:
        traces[i] = stage.trace(i)
    trace_s = time.perf_counter() - t_tr
    settings = _rig_settings(stage, best_i, traces[best_i]) if best_i is not None else None
    if settings is not None:  # (None: the stage has no on-line rig settings, e.g. stage twr)
        metrics = {k: v for k, v in _metrics_of(rows, best_i).items() if v is not None and k.startswith(_METRIC_PREFIXES)}
        _dump_settings(settings, metrics, traces[best_i].get("models"), os.path.join(out_dir, "best.yaml"))
        notes += [n for n in stage.notes if n not in notes]  # what best.yaml cannot carry
        files += ["best.yaml", "best_models.npz"]
        if traces[best_i].get("kind") == "control":  # its final controller: control.init: file on the rig
            from qcar_jax.common.model_files import dump_controller

            dump_controller(os.path.join(out_dir, "best_controller.npz"), traces[best_i]["weights"])
            files.append("best_controller.npz")
    best_metrics = _metrics_of(rows, best_i) if best_i is not None else {}
    files += stage.write_extra(out_dir, best_i, traces.get(best_i), best_metrics)  # stage twr: best_twr.yaml, best_drive.npy
    if plots:
        from qcar_jax.sweep import plots as plotmod

        files += plotmod.write_plots(out_dir, sweep, rows, sel, traces, base_rows[:1])
    summary = {
        "name": sweep.name,
        "stage": sweep.stage,
        "description": sweep.config.get("description", ""),
        "sweep_file": sweep.source,
        "sweep_sha256": sweep.sha256,
        "package_version": __version__,
        "precision": result.dtype,
        "grid": {
            "axes": [{"path": a.path, "values": list(a.values), "spec": a.spec} for a in sweep.axes],
            "n_configurations": len(sweep),
            "n_grid": len(sweep) - sum(sweep.is_baseline),
            "n_baseline": sum(sweep.is_baseline),
            "dropped": sweep.dropped,
        },
        "engine": {
            "tap_strategy": stage.tap_strategy,
            "chunks": result.chunks,
        },
        "timings": {**{k: round(v, 3) for k, v in result.timings.items()}, "traces_s": round(trace_s, 3)},
        "metric": sweep.metric.to_dict(),
        "selection": {k: v for k, v in sel.items() if k not in ("group", "top")},
        "selected": None,
        "baseline": None,
        "top": [_group_summary(sweep, rows, t, sel["aggregate"]) for t in sel["top"]],
        "robust": robust.summary(sweep, rows, sel, robust.selection_groups(sweep)[1]),
        "notes": notes,
        "files": files + ["summary.json"],
    }
    if best_i is not None:
        summary["selected"] = {"row": best_i, **_group_summary(sweep, rows, sel["group"], sel["aggregate"]),
                               "metrics": _metrics_of(rows, best_i), "settings_full": _plain(sweep.settings(best_i))}
        summary["selected"]["settings_full"].pop("parameters", None)
    if base_rows:
        bvals = np.asarray(rows[sel["metric"]], float)[base_rows]
        bdivs = np.asarray(rows["diverged"], bool)[base_rows]
        g = {"rows": base_rows, "value": robust.group_value(bvals, bdivs, robust.aggregate_fn(sel["aggregate"], sel["goal"])),
             "diverged": bool(bdivs.any())}
        summary["baseline"] = {"label": sweep.baseline_label, **_group_summary(sweep, rows, g, sel["aggregate"]),
                               "metrics": [_metrics_of(rows, i) for i in base_rows]}
    summary["timings"]["outputs_s"] = round(time.perf_counter() - t0, 3)
    write_json_atomic(os.path.join(out_dir, "summary.json"), _plain(summary))
    return summary
