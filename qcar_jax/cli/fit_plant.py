"""``qcar fit-plant``: fit m_s, m_u, k_s, k_u, c_s to recorded input/acceleration data
(:mod:`qcar_jax.studies.fit`); writes ``fit.json`` and ``fit_frf.png``."""

from __future__ import annotations

import argparse
import os

from qcar_jax.studies import fit
from qcar_jax.studies.fit import CSV_HEADER, FIX_NAMES, PARAM_NAMES, THESIS_CORNER_MASS_KG, UNITS


def parse_fix(text: str) -> tuple[str, float]:
    """``--fix NAME=VALUE`` as ``(name, value)`` (SI)."""
    name, sep, value = text.partition("=")
    if not sep:
        raise ValueError(f"--fix must be NAME=VALUE with NAME in {', '.join(FIX_NAMES)} (SI), got {text!r}")
    try:
        return fit.check_fix((name.strip(), float(value)))
    except ValueError as exc:
        raise ValueError(f"--fix: {exc}") from None


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("data", metavar="DATA", help=f"a CSV with the header {','.join(CSV_HEADER)}, or a rig log")
    p.add_argument("--out", metavar="DIR", default="fit-plant", help="output folder (default ./fit-plant)")
    p.add_argument(
        "--fix", metavar="NAME=VALUE", default=f"total_mass={THESIS_CORNER_MASS_KG:.4f}",
        help="the scale the data cannot determine, SI: one of m_s, m_u, k_s, k_u, c_s, total_mass "
        "(default total_mass=285.7632 kg, the thesis' 630 lb corner weight)",
    )
    p.add_argument("--method", default="tustin", choices=("tustin", "zoh"), help="discretisation of the model (default tustin)")
    p.add_argument("--skip-s", type=float, default=0.5, help="seconds at the start left out of the loss (default 0.5)")
    p.add_argument("--max-iter", type=int, default=60, help="L-BFGS iterations at most (default 60)")
    p.add_argument("--input-delay", type=int, metavar="SAMPLES",
                   help="samples by which the accelerations lag the input (default 0 for a CSV, 1 for a rig log)")
    p.add_argument("--states", default="identify",
                   help="rig log only: comma-separated runner states whose rows are fitted (default identify)")


def run(args) -> int:
    import jax

    jax.config.update("jax_enable_x64", True)  # a parameter fit wants float64; set before any array

    from qcar_jax.common.io import atomic_path, write_json_atomic

    fix = parse_fix(args.fix)
    if args.max_iter < 1:
        raise ValueError(f"--max-iter must be >= 1, got {args.max_iter}")
    if not (args.skip_s >= 0):
        raise ValueError(f"--skip-s must be >= 0, got {args.skip_s}")
    if args.input_delay is not None and args.input_delay < 0:
        raise ValueError(f"--input-delay must be >= 0, got {args.input_delay}")
    states = tuple(x.strip() for x in args.states.split(",") if x.strip())
    rec = fit.load_recording(args.data, input_delay=args.input_delay, states=states)
    res = fit.fit_plant(rec.road_velocity_m_s, rec.accel_g, rec.fs, fix=fix, method=args.method,
                        skip_s=args.skip_s, max_iter=args.max_iter)
    f, H, coh = fit.h1_estimate(rec.road_velocity_m_s, rec.accel_g, rec.fs)
    fitted = res.params.as_dict()
    print(f"Fitted quarter-car parameters ({rec.source}, {rec.accel_g.shape[0]} samples at {rec.fs:g} Hz, "
          f"{args.method}); scale fixed by {fix[0]} = {fix[1]:g} {UNITS[fix[0]]}:")
    for k in PARAM_NAMES:
        print(f"  {k:4s} = {fitted[k]:14.6g} {UNITS[k]}   (initial guess {getattr(res.initial, k):.6g})")
    print("Identifiable combinations (independent of the fixed scale):")
    ratios = fit.identifiable_ratios(res.params)
    for k, v in ratios.items():
        print(f"  {k:8s} = {v:.6g}")
    print(f"Output error after the fit: {res.rms_error_pct[0]:.3f} % sprung, {res.rms_error_pct[1]:.3f} % unsprung "
          f"(RMS(e)/RMS(y)); {res.iterations} L-BFGS iterations, "
          f"{'converged' if res.converged else 'stopped at --max-iter'}")
    out = fit.fit_summary(res, rec, fix, args.method, args.skip_s)
    os.makedirs(args.out, exist_ok=True)
    fig = fit.frf_figure(f, H, coh, res.params, res.initial, rec.fs, args.method)
    png = os.path.join(args.out, "fit_frf.png")
    with atomic_path(png) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    write_json_atomic(os.path.join(args.out, "fit.json"), out)
    print(f"Wrote {os.path.join(args.out, 'fit.json')} and {png}")
    return 0
