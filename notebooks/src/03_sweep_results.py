# %% [markdown]
# # 03 · Sweep results: read a run, compare, pick, export for the rig
#
# `qcar sweep FILE.yaml` runs every combination of the settings a sweep file lists and writes a
# **run directory**:
#
# | file | what it holds |
# |---|---|
# | `results.csv` | one row per configuration: every swept value under its dotted name, raw and unit-free μ, per path the RMS error %, dB reduction, convergence time, Wiener floor, divergence flag |
# | `summary.json` | the grid, timings, the selection rule and the selected configuration, the ranked top groups, the baseline |
# | `best.yaml` | the selected settings in the rig schema `qcar-rig-settings/1` (`docs/rig-settings.md`), read by `qcar rig` |
# | `best_models.npz` | the identified FIR models of the selected configuration, `models (2, L_id)` |
# | `*.png` | heatmaps, learning curves, desired vs actual (unless plots were off) |
#
# This notebook reads such a directory, draws the metric over every pair of swept settings,
# compares the best configurations with each other, with the baseline and with their Wiener
# floors, lets you **pick** a configuration (the sweep's choice or another) and **exports** it
# as a rig settings file — and finally runs it on the simulated rig with `qcar rig`.
#
# Point `RUN_DIR` at your own run. Left at `None`, the notebook makes one: in fast mode
# (`QCAR_FAST=1`) a tiny sweep (14 configurations, 10 s each) in a temporary directory,
# otherwise `sweeps/quickstart.yaml` into `runs/quickstart` (≈2 min on 2 CPU cores).

# %% tags=["parameters"]
import os

FAST = os.environ.get("QCAR_FAST", "0").strip().lower() not in ("", "0", "false", "no")

RUN_DIR = None  # a sweep run directory; None: make one (see above)
METRIC = None  # a results.csv column to map; None: the sweep's selection metric
PICK = None  # the results.csv "config" row to export; None: the sweep's selection
EXPORT_DIR = None  # where the picked settings go; None: <RUN_DIR>/picked
RIG_ID_DURATION_S = 3.0 if FAST else None  # simulated rig run (None: the settings' own)
RIG_DURATION_S = 5.0 if FAST else 120.0  # control on the simulated rig [s]

# %%
import copy
import csv
import json
import math
import pathlib
import shutil
import subprocess
import sys
import tempfile

import matplotlib.pyplot as plt
import numpy as np
from IPython.display import Image, Markdown, display
from matplotlib.ticker import FormatStrFormatter

from qcar_jax.spec import rig_settings

plt.rcParams.update({"axes.grid": False})
PATHS = ("sprung", "unsprung")


def repo_root():
    """The checkout this notebook lives in (the folder holding sweeps/), or None."""
    for p in [pathlib.Path.cwd(), *pathlib.Path.cwd().parents]:
        if (p / "sweeps" / "quickstart.yaml").exists():
            return p
    return None


def qcar(*args, ok=(0,)):
    """Run the ``qcar`` command line with this kernel's interpreter; returns its stdout.
    Exit statuses other than ``ok`` raise (2 = bad input, with the message)."""
    proc = subprocess.run(
        [sys.executable, "-m", "qcar_jax.cli", *map(str, args)],
        capture_output=True,
        text=True,
        check=False,
    )
    if proc.returncode not in ok:
        raise RuntimeError(
            f"qcar {' '.join(map(str, args))} failed ({proc.returncode}):\n{proc.stderr}"
        )
    return proc.stdout


print(f"fast mode: {FAST}")

# %% [markdown]
# ## A run directory
#
# The fast-mode sweep below is a complete sweep file: control stage on the thesis plant,
# unit-free steps, a 3 × 2 grid over the controller's step size and delay, two seeds, and a
# smaller-step baseline (the same filter length: one compiled shape for every run). It goes through the sweep package's Python API (`load_sweep` →
# `run_sweep` → `write_outputs`), which is exactly what `qcar sweep FILE` does.

# %%
TINY_SWEEP = """\
name: notebook-tiny
description: tiny control sweep (notebook 03, fast mode)
stage: control
plant: {preset: thesis}
fs: 1000
duration_s: 10                          # control run [s]
id:
  excitation: {filters: [{order: 4, cutoff_hz: 60}], rms: 0.05}   # road velocity, m/s
  n_taps: 150
  mu_normalized: 0.6
  duration_s: 5
control:
  desired: {filters: [{order: 4, cutoff_hz: 50}], rms: 0.05, plant_method: zoh}
  n_taps: 300
  delay: 115
  mu_ratio_sprung_raw: 2.0              # the thesis' raw mu_sprung = 2 mu_unsprung
parameters:
  control.mu_normalized: {values: [0.03, 0.1, 0.3]}
  control.delay: {values: [60, 115]}
  seed: {values: [0, 1]}
baseline:
  label: smaller step
  settings: {control.mu_normalized: 0.05, control.delay: 115}
metric: {name: rms_error_pct_max, goal: minimize, aggregate: max_over_seeds}
engine: {final_window: 5000}
output: {plots: false, keep_best: 1}
"""

if RUN_DIR is None and FAST:
    from qcar_jax.sweep import load_sweep, run_sweep, write_outputs

    work = pathlib.Path(tempfile.mkdtemp(prefix="qcar-nb03-"))
    (work / "tiny.yaml").write_text(TINY_SWEEP)
    RUN_DIR = work / "run"
    sweep = load_sweep(str(work / "tiny.yaml"))
    result = run_sweep(sweep, quiet=True)
    write_outputs(result, str(RUN_DIR), plots=False, log=lambda *a: None)
    print(f"ran {len(sweep)} configurations in {result.timings['total_s']:.1f} s")
elif RUN_DIR is None:
    root = repo_root()
    if root is None:
        raise FileNotFoundError(
            "set RUN_DIR to a sweep run directory (no sweeps/quickstart.yaml found above "
            f"{pathlib.Path.cwd()})"
        )
    RUN_DIR = root / "runs" / "quickstart"
    if not (RUN_DIR / "summary.json").exists():
        print(qcar("sweep", root / "sweeps" / "quickstart.yaml", "--out", RUN_DIR, "--quiet"))
RUN_DIR = pathlib.Path(RUN_DIR)
print("run directory:", RUN_DIR, "—", ", ".join(sorted(p.name for p in RUN_DIR.iterdir())))

# %% [markdown]
# ## Load it
#
# `results.csv` is plain CSV (numbers, `true`/`false`, list-valued settings as JSON), so no
# pandas is needed: `load_results` returns one numpy array per column. `best.yaml` is read
# with `qcar_jax.spec.rig_settings.load`, which validates it against the schema.


# %%
def _cell(text):
    """One results.csv cell as a python value (float, bool, JSON list/dict, or the text)."""
    if text in ("true", "false"):
        return text == "true"
    try:
        return float(text)
    except ValueError:
        pass
    if text[:1] in "[{":
        return json.loads(text)
    return text


def load_results(path):
    """``results.csv`` → ``{column: np.ndarray}`` (object arrays for non-numeric columns)."""
    with open(path, newline="") as fh:
        rows = list(csv.reader(fh))
    header, body = rows[0], rows[1:]
    out = {}
    for j, name in enumerate(header):
        vals = [_cell(r[j]) for r in body]
        if all(isinstance(v, bool) for v in vals):
            out[name] = np.array(vals, bool)
        elif all(isinstance(v, float) for v in vals):
            out[name] = np.array(vals, float)
        else:
            out[name] = np.array(vals + [None], object)[:-1]  # keep lists as python objects
    return out


def key(v):
    """A hashable, comparable key of a setting value (numbers by value, the rest as JSON)."""
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        return json.dumps(v, sort_keys=True)
    return float(f"{float(v):.9g}")


def label(v):
    return (
        f"{v:g}"
        if isinstance(v, (int, float)) and not isinstance(v, bool)
        else json.dumps(v).replace('"', "")
    )


res = load_results(RUN_DIR / "results.csv")
summary = json.loads((RUN_DIR / "summary.json").read_text())
best = rig_settings.load(RUN_DIR / "best.yaml")
metric = METRIC or summary["metric"]["name"]
if metric not in res or res[metric].dtype != float:
    raise ValueError(
        f"METRIC must be a numeric column of results.csv, got {metric!r}; e.g. "
        + ", ".join(k for k in res if k.startswith(("rms_error_pct", "db_reduction")))
    )
goal = summary["metric"]["goal"]
axes_all = [a for a in summary["grid"]["axes"] if a["path"] != "seed"]
grid_rows = ~res["baseline"]
print(
    f"sweep {summary['name']!r}: stage {summary['stage']}, {len(res['config'])} configurations "
    f"({summary['grid']['n_grid']} grid + {summary['grid']['n_baseline']} baseline), precision {summary['precision']}"
)
print(
    "axes: "
    + "; ".join(f"{a['path']} = {[label(v) for v in a['values']]}" for a in summary["grid"]["axes"])
)
print(
    f"selection: {summary['selection']['metric']} ({goal}, {summary['selection']['aggregate']}); "
    f"{summary['selection']['n_eligible']} of {summary['selection']['n_groups']} groups eligible, "
    f"{summary['selection']['n_diverged_groups']} diverged"
)
for note in summary.get("notes", []):
    print("note:", note)

# %% [markdown]
# ## Heatmaps
#
# The metric for every pair of swept settings: seeds aggregated as the selection does (e.g. the
# worst seed), then the best over the remaining axes. A configuration with a diverged seed is
# not eligible; a cell whose every configuration diverged is marked ✕. The framed cell with
# the star holds the selected configuration. Lower is better for RMS errors, higher for dB reductions.

# %%
AGGREGATES = {
    "max_over_seeds": np.max,
    "mean_over_seeds": np.mean,
    "median_over_seeds": np.median,
    "min_over_seeds": np.min,
}
AGG = AGGREGATES.get(summary["selection"]["aggregate"])
if AGG is None:  # e.g. "robust" (worst case over seeds and plant variants): show the worst seed
    AGG = np.max if goal == "minimize" else np.min
    print(
        f"note: aggregate {summary['selection']['aggregate']!r}: the maps show the worst seed of each group"
    )
UNITS = {"rms_error_pct": "%", "db_reduction": "dB", "convergence_time_s": "s", "wiener_ratio": "×"}
unit = next((u for p, u in UNITS.items() if metric.startswith(p)), "")


def group_values(metric):
    """Aggregated metric per group (NaN where a seed diverged): ``{group: value}``."""
    out = {}
    for g in np.unique(res["group"][grid_rows]):
        rows = grid_rows & (res["group"] == g)
        v = res[metric][rows]
        out[g] = (
            float(AGG(v))
            if not res["diverged"][rows].any() and np.all(np.isfinite(v))
            else math.nan
        )
    return out


gval = group_values(metric)
sel_row = summary["selected"]["row"] if summary["selected"] else None


def heatmap(ax, a, b):
    va, vb = [key(v) for v in a["values"]], [key(v) for v in b["values"]]
    grid = np.full((len(vb), len(va)), np.nan)
    for g, v in gval.items():
        row = int(np.flatnonzero(grid_rows & (res["group"] == g))[0])
        i, j = vb.index(key(res[b["path"]][row])), va.index(key(res[a["path"]][row]))
        if math.isfinite(v):
            grid[i, j] = (
                np.nanmin([grid[i, j], v]) if goal == "minimize" else np.nanmax([grid[i, j], v])
            )
    im = ax.imshow(
        grid, origin="lower", aspect="auto", cmap="viridis_r" if goal == "minimize" else "viridis"
    )
    for i in range(len(vb)):
        for j in range(len(va)):
            if np.isnan(grid[i, j]):
                ax.text(j, i, "✕", ha="center", va="center", color="red", fontsize=12)
            else:
                r, g, b_, _ = im.cmap(im.norm(grid[i, j]))
                ax.text(
                    j,
                    i,
                    f"{grid[i, j]:.3g}",
                    ha="center",
                    va="center",
                    fontsize=9,
                    color="k" if 0.3 * r + 0.6 * g + 0.1 * b_ > 0.5 else "w",
                )
    if sel_row is not None:
        j, i = va.index(key(res[a["path"]][sel_row])), vb.index(key(res[b["path"]][sel_row]))
        ax.add_patch(plt.Rectangle((j - 0.5, i - 0.5), 1, 1, fill=False, ec="orange", lw=3))
        ax.plot(j + 0.35, i + 0.35, "*", color="orange", ms=12, mec="k")
    ax.set_xticks(range(len(va)), [label(v) for v in a["values"]])
    ax.set_yticks(range(len(vb)), [label(v) for v in b["values"]])
    ax.set_xlabel(a["path"])
    ax.set_ylabel(b["path"])
    plt.colorbar(im, ax=ax, label=f"{metric} [{unit}]" if unit else metric)


pairs = [(a, b) for i, a in enumerate(axes_all) for b in axes_all[i + 1 :]][:6]
if pairs:
    fig, axs = plt.subplots(1, len(pairs), figsize=(max(7.0, 5.5 * len(pairs)), 4.5), squeeze=False)
    for ax, (a, b) in zip(axs[0], pairs):
        heatmap(ax, a, b)
    fig.suptitle(
        f"{summary['name']}: {metric}\n({summary['selection']['aggregate']}, best over the other axes; "
        "framed: selected)",
        fontsize=10,
    )
    fig.tight_layout()
    plt.show()
elif axes_all:  # one swept setting: a line
    a = axes_all[0]
    xs = [label(v) for v in a["values"]]
    ys = [
        np.nanmin(
            [
                v
                for g, v in gval.items()
                if key(res[a["path"]][np.flatnonzero(res["group"] == g)[0]]) == key(x)
            ]
            or [np.nan]
        )
        for x in a["values"]
    ]
    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.plot(xs, ys, "o-")
    ax.set_xlabel(a["path"])
    ax.set_ylabel(f"{metric} [{unit}]")
    plt.show()

# %% [markdown]
# ## Compare configurations
#
# The ranked groups (settings up to the seed) from `summary.json`, the baseline, and what each
# achieves per path against its Wiener floor — the best fixed FIR of the same length and delay
# on the same data. A ratio near 1 means the adaptation has nothing left to win; a large ratio
# means a different step, a schedule, or a longer run could still help.

# %%
top = summary["top"][:5]
entries = [
    (
        f"#{k + 1}"
        + (
            " (selected)"
            if summary["selected"] and t["rows"] == summary["selected"]["rows"]
            else ""
        ),
        t,
    )
    for k, t in enumerate(top)
]
if summary.get("baseline"):
    entries.append((f"baseline: {summary['baseline']['label']}", summary["baseline"]))


def over(t, name, stat="max"):
    return (t["over_seeds"].get(name) or {}).get(stat)


def fmt(v, f="{:.3g}"):
    return "n/a" if v is None or (isinstance(v, float) and not math.isfinite(v)) else f.format(v)


lines = [
    "| rank | settings | "
    + " | ".join(f"{p} RMS % (floor)" for p in PATHS)
    + " | slowest convergence [s] | diverged |",
    "|---|---|" + "---|" * (len(PATHS) + 2),
]
for name, t in entries:
    sets = ", ".join(f"`{k}` = {label(v)}" for k, v in t["settings"].items()) or "base settings"
    cells = [
        f"{fmt(over(t, f'rms_error_pct_{p}'))} ({fmt(over(t, f'wiener_rms_error_pct_{p}'))})"
        for p in PATHS
    ]
    conv = max((over(t, f"convergence_time_s_{p}") or math.nan) for p in PATHS)
    lines.append(
        f"| {name} | {sets} | "
        + " | ".join(cells)
        + f" | {fmt(conv)} | {'yes' if t['diverged'] else 'no'} |"
    )
display(Markdown("Worst seed of each group:\n\n" + "\n".join(lines)))

fig, axs = plt.subplots(1, 2, figsize=(12, 4), sharey=True)
xk = np.arange(len(entries))
for ax, p in zip(axs, PATHS):
    got = [over(t, f"rms_error_pct_{p}") for _, t in entries]
    flo = [over(t, f"wiener_rms_error_pct_{p}") for _, t in entries]
    ax.bar(xk - 0.2, [np.nan if v is None else v for v in got], 0.4, label="achieved (worst seed)")
    ax.bar(xk + 0.2, [np.nan if v is None else v for v in flo], 0.4, label="Wiener floor")
    ax.set_yscale("log")
    ax.yaxis.set_major_formatter(FormatStrFormatter("%g"))
    ax.yaxis.set_minor_formatter(FormatStrFormatter("%g"))
    ax.tick_params(axis="y", which="minor", labelsize=7)
    ax.set_xticks(xk, [n.split(" ")[0] for n, _ in entries], rotation=20)
    ax.set_title(f"{p}: final RMS error")
    ax.set_ylabel("RMS error [%]")
    ax.legend(fontsize=8)
fig.tight_layout()
plt.show()
for png in sorted(RUN_DIR.glob("*.png"))[:4]:  # the sweep's own plots, when it made them
    print(png.name)
    display(Image(filename=str(png), width=720))

# %% [markdown]
# ## Pick and export for the rig
#
# `PICK = None` keeps the sweep's selection; any other `config` number of `results.csv` exports
# that row instead. The export starts from `best.yaml` (so identification, excitation and
# provenance stay as the sweep wrote them) and replaces what the picked row changes: the swept
# controller and identification settings, the **unit-free** steps μ_n per path as that row ran
# them, the filtered-reference powers it was tuned at, and its metrics. `qcar_jax.spec.rig_settings.dump`
# validates the result against `qcar-rig-settings/1` before writing — a bad value names its
# key and nothing is written. The rig runner measures its own signal powers and turns μ_n
# back into raw steps for the rig it is connected to.

# %%
pick = sel_row if PICK is None else int(PICK)
if pick is None:
    raise ValueError(
        "every configuration diverged: there is nothing to export (set PICK to a row anyway?)"
    )
if not 0 <= pick < len(res["config"]):
    raise ValueError(
        f"PICK must be a config number 0..{len(res['config']) - 1} of results.csv, got {PICK!r}"
    )
RIG_CONTROL = (
    "variant",
    "reference",
    "n_taps",
    "delay",
    "leakage",
    "drive_limit",
    "power_normalization",
)
RIG_ID = ("n_taps", "mu_normalized", "normalized", "leakage", "duration_s")

picked = copy.deepcopy(best)
notes = []
for a in summary["grid"]["axes"]:
    section, _, name = a["path"].partition(".")
    value = res[a["path"]][pick] if a["path"] in res else None
    if a["path"] == "seed" or a["path"] == "control.mu_normalized":
        continue  # the seed only picks the simulated signals; mu_n is taken per path below
    if section == "control" and name in RIG_CONTROL:
        picked["control"][name] = int(value) if name in ("n_taps", "delay") else value
    elif section == "id" and name in RIG_ID:
        picked["identification"][name] = int(value) if name == "n_taps" else value
    else:
        notes.append(
            f"{a['path']} = {label(value)} has no rig-settings field (a property of the simulation)"
        )
picked["control"]["mu_normalized"] = {p: float(res[f"mu_normalized_{p}"][pick]) for p in PATHS}
if "filtered_reference_power_sprung" in res:
    picked.setdefault("tuned_at", {})["filtered_reference_power"] = {
        p: float(res[f"filtered_reference_power_{p}"][pick]) for p in PATHS
    }
picked["metrics"] = {
    k: (bool(v[pick]) if v.dtype == bool else float(v[pick]))
    for k, v in res.items()
    if k.startswith(
        ("rms_error_pct", "db_reduction", "convergence_time_s", "wiener", "id_rms", "diverged")
    )
    and v.dtype != object
    and (v.dtype == bool or math.isfinite(v[pick]))
}
if res["diverged"][pick]:
    notes.append(f"config {pick} DIVERGED in the sweep — exporting it anyway, as asked")

export_dir = pathlib.Path(EXPORT_DIR) if EXPORT_DIR else RUN_DIR / "picked"
export_dir.mkdir(parents=True, exist_ok=True)
rig_settings.dump(picked, export_dir / "best.yaml")  # validated, written atomically
same_id = sel_row is not None and all(
    key(res[a["path"]][pick]) == key(res[a["path"]][sel_row])
    for a in summary["grid"]["axes"]
    if a["path"].startswith(("id.", "plant.")) or a["path"] == "seed"
)
if same_id and (RUN_DIR / "best_models.npz").exists():
    shutil.copyfile(
        RUN_DIR / "best_models.npz", export_dir / "best_models.npz"
    )  # same identification
reloaded = rig_settings.load(export_dir / "best.yaml")
print(
    f"exported config {pick}"
    + (" (the sweep's selection)" if pick == sel_row else "")
    + f" to {export_dir}/best.yaml"
)
for note in notes:
    print("note:", note)


def differs(a, b):
    """True when two settings values differ (numbers beyond 1e-6 relative: CSV keeps 9 digits)."""
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() != b.keys() or any(differs(a[k], b[k]) for k in a)
    if isinstance(a, (int, float)) and isinstance(b, (int, float)) and not isinstance(a, bool):
        return not math.isclose(a, b, rel_tol=1e-6)
    return a != b


changed = [
    f"{sec}.{k}: {best[sec][k]} → {reloaded[sec][k]}"
    for sec in ("identification", "control")
    for k in reloaded[sec]
    if differs(reloaded[sec][k], best[sec][k])
]
print("changed vs the sweep's best.yaml:", "; ".join(changed) or "nothing")
print()
print((export_dir / "best.yaml").read_text())

# %% [markdown]
# ## On the (simulated) rig
#
# The exported file is what goes to the lab: `qcar rig --settings …/best.yaml` identifies the
# rig, holds, then runs FxLMS on the desired response, with stroke and velocity limits, a
# watchdog and a per-sample log (`docs/rig.md`). `--backend sim` puts the simulated quarter
# car behind the same loop (`--fast`: as fast as it runs, not in real time). On a real rig the
# same command takes `--backend udp` or `--backend daqmx` and `--desired road_run.csv`. If the
# runner's safety layer stops the run (stroke or velocity limit, divergence, lost samples), it
# ramps the drive down, exits with status 3 and says why — below, that is reported, not raised:
# a setting that faults here must not go to hardware.

# %%
rig_dir = export_dir / "rig-sim"
cmd = [
    "rig",
    "--settings",
    export_dir / "best.yaml",
    "--backend",
    "sim",
    "--fast",
    "--duration",
    RIG_DURATION_S,
    "--log",
    rig_dir,
    "--quiet",
]
if RIG_ID_DURATION_S is not None:
    cmd += ["--id-duration", RIG_ID_DURATION_S]
print("qcar " + " ".join(map(str, cmd)))
print(
    qcar(*cmd, ok=(0, 3))
)  # 3: stopped by a fault (after the orderly ramp-down) — a result, not a crash
rig = json.loads((rig_dir / "summary.json").read_text())
print("stopped:", rig["stop_reason"])
for fault in rig["faults"]:
    print(
        f"fault: {fault['reason']} in {fault['state']} at t = {fault['t_s']:.3f} s: {fault['detail']}"
    )
sim_d = (summary["selected"] or {}).get("settings_full", {}).get("duration_s")
sim_txt = f"{sim_d:g} s of control" if sim_d else "its control run"
lines = [
    "| final RMS error [%] | " + " | ".join(PATHS) + " |",
    "|---|---|---|",
    f"| sweep (simulation, {sim_txt}) | "
    + " | ".join(fmt(picked["metrics"].get(f"rms_error_pct_{p}")) for p in PATHS)
    + " |",
    f"| `qcar rig --backend sim` ({RIG_DURATION_S:g} s of control) | "
    + " | ".join(fmt(rig["metrics_flat"].get(f"rms_error_pct_{p}")) for p in PATHS)
    + " |",
]
display(
    Markdown(
        "\n".join(lines)
        + "\n\n(The rig run identifies its own models and measures its own powers; "
        "a shorter run is less converged.)"
    )
)
print(qcar("rig-log", "summarize", rig_dir, "--plot", rig_dir / "summary.png").splitlines()[0])
display(Image(filename=str(rig_dir / "summary.png"), width=720))

# %% [markdown]
# ## What to take away
#
# * The selection is a rule (`metric`, `goal`, `aggregate` in the sweep file); the heatmaps
#   and the Wiener ratios say how sharp the optimum is and what is left to win.
# * Exported settings are unit-free (μ_n): the rig runner re-derives raw steps from the powers
#   it measures, and reports how far they are from the `tuned_at` powers of the simulation.
# * A short simulated rig run (as above, `--fast`) checks a settings file end to end before
#   anyone drives hardware with it.
