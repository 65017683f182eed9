"""Sweep plots (PNG, written atomically):

* ``heatmap_<a>__<b>.png`` — the selection metric for every pair of swept settings (seeds
  aggregated as the selection does, then the best over the other axes; a cell whose every
  configuration diverged is blank); one swept setting gives ``metric_<a>.png`` (a line).
* ``learning_curves.png`` — error power in dB (1 s moving mean of e²) of the best few
  configurations and the baseline, per path, with the desired signal's power for reference.
* ``detail.png`` — desired vs actual (control) or plant vs model output (identification) over
  the last ``output.detail_s`` seconds of the best configuration, like the thesis' Fig 5-19.
"""

from __future__ import annotations

import os
import re

import numpy as np

from qcar_jax.common.io import atomic_path
from qcar_jax.sweep import robust
from qcar_jax.sweep.robust import selection_groups

PATHS = ("sprung", "unsprung")
MAX_HEATMAPS = 15


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: str) -> None:
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    _plt().close(fig)


def _slug(path: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", path)


def _label(v) -> str:
    if isinstance(v, float):
        return f"{v:.3g}"
    if isinstance(v, dict):
        return re.sub(r"[{}' ]", "", str(v))[:18]
    return str(v)


def _envelope_db(x: np.ndarray, fs: float, floor: float = 1e-30) -> np.ndarray:
    """Error power in dB: the centred 1 s moving mean of e² (positive by construction, unlike
    the thesis' 2-pole 0.3 Hz envelope, which undershoots below 0 after fast drops)."""
    w = max(1, int(fs))
    e2 = np.asarray(x, float) ** 2
    c = np.concatenate([[0.0], np.cumsum(e2)])
    lo = np.clip(np.arange(e2.shape[0]) - w // 2, 0, e2.shape[0])
    hi = np.clip(np.arange(e2.shape[0]) + w // 2 + 1, 0, e2.shape[0])
    p = (c[hi] - c[lo]) / (hi - lo)
    return 10 * np.log10(np.maximum(p, floor))


def write_plots(out_dir: str, sweep, rows: dict, sel: dict, traces: dict, base_rows: list) -> list[str]:
    files = []
    files += _heatmaps(out_dir, sweep, rows, sel)
    if any(str(t.get("kind", "")).startswith("full_car") for t in traces.values()):
        return files  # (the full car's traces carry settings and models, no time series to plot)
    if traces:
        files += _learning_curves(out_dir, sweep, sel, traces, base_rows)
    if sel["index"] is not None and sel["index"] in traces:
        files += _detail(out_dir, sweep, traces[sel["index"]])
    return files


def _heatmaps(out_dir, sweep, rows, sel) -> list[str]:
    plt = _plt()
    name = sel["metric"]
    agg = robust.aggregate_fn(sel["aggregate"], sel["goal"])  # the value select() ranks
    axes = [a for a in sweep.axes if a.path != "seed" and len(a.values) > 1]
    if not axes:
        return []
    grid_rows = [i for i, b in enumerate(sweep.is_baseline) if not b]
    gid, members = selection_groups(sweep)
    vals = np.asarray(rows[name], float)
    div = np.asarray(rows["diverged"], bool)
    gval = {}
    for g, idx in enumerate(members):
        idx = [i for i in idx if not sweep.is_baseline[i]]
        if idx:
            gval[g] = robust.group_value(vals[idx], div[idx], agg)
    best = np.nanmin if sel["goal"] == "minimize" else np.nanmax
    pos = {a.path: {repr(v): k for k, v in enumerate(a.values)} for a in axes}
    coords = {a.path: np.array([pos[a.path][repr(sweep.rows[i].get(a.path))] for i in grid_rows]) for a in axes}
    gv = np.array([gval[gid[i]] for i in grid_rows])
    files = []
    pairs = [(a, b) for k, a in enumerate(axes) for b in axes[k + 1:]][:MAX_HEATMAPS]
    if len(axes) == 1:
        a = axes[0]
        y = np.full(len(a.values), np.nan)
        for k in range(len(a.values)):
            sel_k = coords[a.path] == k
            if np.any(np.isfinite(gv[sel_k])):
                y[k] = best(gv[sel_k])
        fig, ax = plt.subplots(figsize=(6, 4))
        ax.plot(range(len(a.values)), y, "o-")
        ax.set_xticks(range(len(a.values)), [_label(v) for v in a.values], rotation=45, fontsize=8)
        ax.set_xlabel(a.path)
        ax.set_ylabel(f"{name} ({sel['aggregate']})")
        ax.grid(alpha=0.3)
        fig.tight_layout()
        fn = f"metric_{_slug(a.path)}.png"
        _save(fig, os.path.join(out_dir, fn))
        return [fn]
    for a, b in pairs:
        Z = np.full((len(b.values), len(a.values)), np.nan)
        for ia in range(len(a.values)):
            for ib in range(len(b.values)):
                m = (coords[a.path] == ia) & (coords[b.path] == ib)
                if np.any(np.isfinite(gv[m])):
                    Z[ib, ia] = best(gv[m])
        fig, ax = plt.subplots(figsize=(1.2 + 0.55 * len(a.values) + 2, 1.2 + 0.4 * len(b.values) + 1.5))
        finite = Z[np.isfinite(Z)]
        if finite.size:
            im = ax.imshow(Z, origin="lower", aspect="auto", cmap="viridis_r" if sel["goal"] == "minimize" else "viridis")
            fig.colorbar(im, ax=ax, label=name)
            if Z.size <= 150:
                for ib in range(Z.shape[0]):
                    for ia in range(Z.shape[1]):
                        t = "div" if not np.isfinite(Z[ib, ia]) else f"{Z[ib, ia]:.3g}"
                        ax.text(ia, ib, t, ha="center", va="center", fontsize=6, color="w" if np.isfinite(Z[ib, ia]) else "r")
        ax.set_xticks(range(len(a.values)), [_label(v) for v in a.values], rotation=45, fontsize=7)
        ax.set_yticks(range(len(b.values)), [_label(v) for v in b.values], fontsize=7)
        ax.set_xlabel(a.path)
        ax.set_ylabel(b.path)
        ax.set_title(f"{sweep.name}: {name}\n({sel['aggregate']}, best over the other axes)", fontsize=8)
        fig.tight_layout()
        fn = f"heatmap_{_slug(a.path)}__{_slug(b.path)}.png"
        _save(fig, os.path.join(out_dir, fn))
        files.append(fn)
    return files


def _row_label(sweep, i) -> str:
    ov = {k: v for k, v in sweep.rows[i].items() if k != "seed"}
    s = ", ".join(f"{k.split('.')[-1]}={_label(v)}" for k, v in ov.items())
    return (s or "base settings")[:70]


def _learning_curves(out_dir, sweep, sel, traces, base_rows) -> list[str]:
    plt = _plt()
    fig, axs = plt.subplots(2, 1, sharex=True, figsize=(9, 6.5))
    first = next(iter(traces.values()))
    fs = first["fs"]
    for j, p in enumerate(PATHS):
        ax = axs[j]
        tr0 = traces.get(sel["index"], first)
        ref = tr0["error"][:, j] + (tr0["response"][:, j] if tr0["kind"] == "control" else tr0["output"][:, j])
        t = np.arange(ref.shape[0]) / fs
        ref_db = _envelope_db(ref, fs)
        floor = 10 ** ((np.max(ref_db) - 120) / 10)
        ax.plot(t, ref_db, color="0.6", lw=1, label="desired signal power")
        lows = []
        for k, (i, tr) in enumerate(traces.items()):
            lab = ("baseline: " if i in base_rows else ("best: " if i == sel["index"] else "")) + _row_label(sweep, i)
            e_db = _envelope_db(tr["error"][:, j], fs, floor)
            start = int(tr.get("delay", 0)) + int(fs)  # skip the silent start and the filter's rise
            if np.isfinite(e_db[start:]).any():
                lows.append(np.nanpercentile(e_db[start:], 1))
            ax.plot(t, e_db, lw=1.2, ls="--" if i in base_rows else "-", label=lab)
        if lows:
            ax.set_ylim(min(lows) - 5, np.max(ref_db) + 10)
        _label_path_axis(ax, f"{p} error power [dB re 1 G²]", legend_fontsize=6)
    return _save_paths_figure(fig, axs, out_dir, "learning_curves.png",
                              f"{sweep.name}: learning curves (1 s moving mean of the error², dB)")


def _detail(out_dir, sweep, tr) -> list[str]:
    plt = _plt()
    fs = tr["fs"]
    n = tr["error"].shape[0]
    m = max(2, min(n, round(sweep.output.detail_s * fs)))
    t = np.arange(n - m, n) / fs
    fig, axs = plt.subplots(2, 1, sharex=True, figsize=(9, 5.5))
    for j, p in enumerate(PATHS):
        ax = axs[j]
        if tr["kind"] == "control":
            actual = tr["response"][n - m:, j]
            desired = actual + tr["error"][n - m:, j]
            ax.plot(t, desired, "k", lw=1.2, label=f"desired (delayed {tr['delay']} samples)")
            ax.plot(t, actual, "C3--", lw=1.0, label="actual")
        else:
            model = tr["output"][n - m:, j]
            plant = model + tr["error"][n - m:, j]
            ax.plot(t, plant, "k", lw=1.2, label="plant response")
            ax.plot(t, model, "C3--", lw=1.0, label="FIR model output")
        _label_path_axis(ax, f"{p} [G]", legend_fontsize=7)
    return _save_paths_figure(fig, axs, out_dir, "detail.png",
                              f"{sweep.name}: best configuration, last {m / fs:g} s (cf. thesis Fig 5-19)")


def _label_path_axis(ax, ylabel: str, legend_fontsize: float) -> None:
    """One path's axis of a figure over time: its label, a grid, the legend top right."""
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=legend_fontsize, loc="upper right")


def _save_paths_figure(fig, axs, out_dir: str, name: str, title: str) -> list[str]:
    """Finish a figure of the two paths over time (the time axis, the title) and save it as ``name``."""
    axs[-1].set_xlabel("time [s]")
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    _save(fig, os.path.join(out_dir, name))
    return [name]
