"""``qcar sweep FILE``: run a YAML-defined sweep and write its run directory.

``add_arguments`` is cheap (no JAX import); everything heavy is imported in ``run``.
Bad input (the sweep file, the options) raises ``ValueError`` → exit status 2, before
anything is written to the run directory.
"""

from __future__ import annotations

import argparse
import os


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("file", metavar="FILE", help="sweep file (YAML, see docs/sweeps.md)")
    p.add_argument("--out", metavar="DIR", help="run directory (default: output.dir of the file, else runs/<name>)")
    p.add_argument("--max-memory", default="2GB", metavar="SIZE",
                   help="memory budget that sizes the chunks of configurations, e.g. 500MB (default 2GB)")
    p.add_argument("--max-configs", type=int, default=100_000, metavar="N",
                   help="refuse grids with more configurations (default 100000)")
    p.add_argument("--precision", choices=("float32", "float64"), help="override the file's precision (default float32)")
    p.add_argument("--tap-strategy", choices=("auto", "masked", "grouped"),
                   help="override engine.tap_strategy (how different n_taps share a scan)")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    p.add_argument("--quiet", action="store_true", help="no progress bar or summary table")
    from qcar_jax.sweep.execution import add_arguments as add_scaling_arguments

    add_scaling_arguments(p)  # --devices, --resume, --distributed ... (docs/scaling.md)


def _check_out_dir(path: str) -> None:
    if os.path.exists(path) and not os.path.isdir(path):
        raise ValueError(f"--out {path}: exists and is not a directory")
    parent = os.path.dirname(os.path.abspath(path))
    while not os.path.exists(parent):
        parent = os.path.dirname(parent)
    if not os.access(parent if not os.path.isdir(path) else path, os.W_OK):
        raise ValueError(f"--out {path}: not writable")


def run(args) -> int:
    import qcar_jax

    # one CPU device per core (before JAX starts): chunks and fast kernels split over them
    qcar_jax.use_cpu_cores(strict=False)
    from qcar_jax.sweep.config import SweepError, load_sweep, parse_memory

    budget = parse_memory(args.max_memory)
    if args.max_configs < 1:
        raise ValueError(f"--max-configs: must be an integer >= 1, got {args.max_configs}")
    sweep = load_sweep(args.file, max_configs=args.max_configs, precision=args.precision)  # (errors name the file)
    out_dir = args.out or sweep.output.dir
    _check_out_dir(out_dir)

    if sweep.config["precision"] == "float64":
        import jax

        jax.config.update("jax_enable_x64", True)
    from qcar_jax.sweep.engine import run_sweep
    from qcar_jax.sweep.execution import make_executor
    from qcar_jax.sweep.outputs import write_outputs

    executor = make_executor(args, sweep, out_dir, budget)  # joins --distributed, checks --resume
    if not args.quiet and executor.is_writer:
        print(f"sweep {sweep.name!r}: stage {sweep.stage}, {len(sweep)} configurations "
              f"({' x '.join(str(len(a.values)) for a in sweep.axes) or '1'}"
              f"{' + ' + str(sum(sweep.is_baseline)) + ' baseline' if any(sweep.is_baseline) else ''}), "
              f"{sweep.config['precision']}")
    try:
        result = run_sweep(sweep, max_memory=budget, quiet=args.quiet or not executor.is_writer,
                           tap_strategy=args.tap_strategy, executor=executor)
    except SweepError as exc:  # a stage's own check of the settings
        raise exc.in_file(args.file) from None
    if not executor.is_writer:
        return executor.finish()  # process 0 writes the outputs
    summary = write_outputs(result, out_dir, plots=not (args.no_plots or not sweep.output.plots))
    executor.finish()  # the run is complete: its resume records go
    if not args.quiet:
        _print_summary(summary, out_dir)
    if summary["selected"] is None:
        print(f"qcar sweep: every configuration diverged or produced no finite {summary['metric']['name']}; "
              "no best.yaml written", flush=True)
        return 1
    return 0


def _print_summary(summary: dict, out_dir: str) -> None:
    t = summary["timings"]
    parts = [f"{k[:-2]} {v:.1f}" for k, v in t.items() if k not in ("total_s", "traces_s", "wiener_s", "outputs_s")]
    parts += [f"floors {t.get('wiener_s', 0):.1f}", f"outputs {t.get('outputs_s', 0):.1f}"]
    print(f"done in {t['total_s'] + t.get('outputs_s', 0):.1f} s ({', '.join(parts)})")
    sel = summary["selected"]
    m = summary["metric"]
    if sel is not None:
        print(f"selected ({m['name']}, {m['goal']}, {m['aggregate']}): {sel['settings'] or 'base settings'}")
        mm = sel["metrics"]
    if sel is not None and "rms_error_pct_sprung_fl" in mm:  # the full car: one line per channel
        from qcar_jax.common.plant_numpy import FULL_CAR_OUTPUTS

        for c in FULL_CAR_OUTPUTS:
            extra = (f"  (Wiener floor {_f(mm.get(f'wiener_rms_error_pct_{c}'))} %, ratio {_f(mm.get(f'wiener_ratio_{c}'))})"
                     if f"wiener_rms_error_pct_{c}" in mm else "")
            print(f"  {c:12s} rms error {_f(mm.get(f'rms_error_pct_{c}'))} %{extra}")
        if "rms_error_pct_max_path" in mm:
            print(f"  worst of the 32 paths {_f(mm['rms_error_pct_max_path'])} % (validation, models held fixed)")
    elif sel is not None:
        for p in ("sprung", "unsprung"):
            w, ratio = mm.get(f"wiener_rms_error_pct_{p}"), mm.get(f"wiener_ratio_{p}")
            if f"validation_rms_error_pct_{p}" in mm:  # identification: the frozen models on fresh data
                print(f"  {p:8s} validation error {_f(mm[f'validation_rms_error_pct_{p}'])} %  "
                      f"(misalignment {_f(mm.get(f'misalignment_db_{p}'))} dB; Wiener floor {_f(w)} %, ratio {_f(ratio)}; "
                      f"running error {_f(mm.get(f'running_rms_error_pct_{p}'))} %)")
                continue
            print(f"  {p:8s} rms error {_f(mm.get(f'rms_error_pct_{p}'))} %  (Wiener floor {_f(w)} %, ratio {_f(ratio)})  "
                  f"reduction {_f(mm.get(f'db_reduction_{p}'))} dB  converged {_f(mm.get(f'convergence_time_s_{p}'))} s")
            if f"id_validation_rms_error_pct_{p}" in mm:
                print(f"  {'':8s} models used: validation error {_f(mm[f'id_validation_rms_error_pct_{p}'])} %")
    b = summary.get("baseline")
    if b is not None:
        mm = b["over_seeds"]
        col = "validation_rms_error_pct" if "validation_rms_error_pct_sprung" in mm else "rms_error_pct"
        print(f"baseline {b['label']!r}: {col.replace('_', ' ').replace(' pct', ' %')} " + ", ".join(
            f"{p} {_f(mm.get(f'{col}_{p}', {}).get('max'))} %" for p in ("sprung", "unsprung"))
            + (" (diverged)" if b["diverged"] else ""))
    for note in summary.get("notes", []):
        print(f"note: {note}")
    print(f"results in {out_dir}/: " + ", ".join(summary["files"]))


def _f(x) -> str:
    return "n/a" if x is None else f"{x:.3g}"
