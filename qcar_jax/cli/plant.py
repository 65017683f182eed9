"""``qcar plant``: print the model, its modes and resonances; save a Bode plot like Fig 5-2.

Imports JAX lazily inside ``run`` (``add_arguments`` is cheap).
"""

from __future__ import annotations

import argparse

PRESETS = ("thesis", "full_car")
UNITS = {"m": "kg", "i": "kg m^2", "k": "N/m", "c": "N s/m", "a": "m", "b": "m", "t": "m"}


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--preset", default="thesis", choices=PRESETS, help="parameter preset (default: thesis)")
    p.add_argument("--fs", type=float, default=1000.0, help="sample rate for the discrete model [Hz] (default 1000)")
    p.add_argument("--method", default="tustin", choices=("tustin", "zoh"), help="discretisation (default tustin, §5.1.3)")
    p.add_argument("--bode", metavar="FILE.png", help="save a Bode plot of both paths (full_car: each output's own corner)")


def preset_params(name: str):
    """The parameters of a preset: ``thesis`` (the quarter car) or ``full_car`` (the 7-DOF car)."""
    from qcar_jax import plant

    return plant.FullCarParams.full_car() if name == "full_car" else plant.QuarterCarParams.thesis()


def unit_of(name: str) -> str:
    """The SI unit of a model parameter, from its name (``k_roll_*``: N m/rad)."""
    return "N m/rad" if name.startswith("k_roll") else UNITS[name[0]]


def bode_figure(params, fs: float, method: str):
    """Matplotlib figure: magnitude [dB re 1 G/(m/s)] and phase of both paths, continuous and discrete."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from qcar_jax import plant

    c = plant.continuous_ss(params)
    d = plant.discretize(c, fs, method)
    f = np.geomspace(0.5, fs / 2 * 0.98, 800)
    hc = np.asarray(plant.frequency_response_matrix(c, f))
    hd = np.asarray(plant.frequency_response_matrix(d, f))
    names = plant.output_names(params)
    own_input = [j % hc.shape[2] for j in range(len(names))]  # full car: output i's own corner
    hc = hc[:, np.arange(len(names)), own_input]
    hd = hd[:, np.arange(len(names)), own_input]
    fig, (ax1, ax2) = plt.subplots(2, 1, sharex=True, figsize=(8, 6))
    for j, name in enumerate(names):
        col = f"C{j}"
        ax1.semilogx(f, 20 * np.log10(np.abs(hc[:, j])), col, label=f"{name} (continuous)")
        ax1.semilogx(f, 20 * np.log10(np.abs(hd[:, j])), col + "--", label=f"{name} ({method} {fs:g} Hz)")
        ax2.semilogx(f, np.degrees(np.unwrap(np.angle(hc[:, j]))), col)
        ax2.semilogx(f, np.degrees(np.unwrap(np.angle(hd[:, j]))), col + "--")
    ax1.set_ylabel("|H| [dB re 1 G/(m/s)]")
    ax1.legend(fontsize=8)
    ax1.grid(True, which="both", alpha=0.3)
    ax2.set_ylabel("phase [deg]")
    ax2.set_xlabel("frequency [Hz]")
    ax2.grid(True, which="both", alpha=0.3)
    if len(names) == 2:
        fig.suptitle("Quarter car: road velocity → acceleration (cf. thesis Fig 5-2)")
    else:
        fig.suptitle("Full car: each corner's pan velocity → its mount / wheel acceleration")
    fig.tight_layout()
    return fig


def run(args) -> int:
    from qcar_jax import plant

    params = preset_params(args.preset)
    if isinstance(params, plant.FullCarParams):
        return print_full_car(params, args)
    c = plant.continuous_ss(params)
    d = plant.discretize(c, args.fs, args.method)
    print(f"Quarter-car model, preset {args.preset!r} (SI):")
    for k, v in params.as_dict().items():
        unit = {"m_s": "kg", "m_u": "kg", "k_s": "N/m", "k_u": "N/m", "c_s": "N s/m"}[k]
        print(f"  {k:4s} = {v:12.4f} {unit}")
    print("Modes (continuous eigenvalues):")
    for m in plant.modes(c):
        print(f"  natural {m['natural_hz']:7.3f} Hz   damped {m['damped_hz']:7.3f} Hz   zeta {m['zeta']:.3f}")
    rc, rd = plant.resonances(c), plant.resonances(d)
    print("Resonance peaks of |H| (thesis Fig 5-2: 5.3 / 26 Hz; rig FIR model Fig 6-17: 5.2 / 29 Hz):")
    print(f"  sprung   {rc['sprung']:7.3f} Hz continuous, {rd['sprung']:7.3f} Hz {args.method} @ {args.fs:g} Hz")
    print(f"  unsprung {rc['unsprung']:7.3f} Hz continuous, {rd['unsprung']:7.3f} Hz {args.method} @ {args.fs:g} Hz")
    write_bode(params, args)
    return 0


def print_full_car(params, args) -> int:
    """``qcar plant --preset full_car``: parameters, the 7 modes (named), resonances per output."""
    from qcar_jax import plant

    c = plant.continuous_ss(params)
    d = plant.discretize(c, args.fs, args.method)
    print(f"Full-car model (7 DOF, corners FL FR RL RR; 4 pan velocities in, 8 accelerations out), preset {args.preset!r} (SI):")
    for k, v in params.as_dict().items():
        print(f"  {k:12s} = {v:12.4f} {unit_of(k)}")
    print("Modes (continuous eigenvalues):")
    for m in plant.full_car_modes(params):
        print(f"  natural {m['natural_hz']:7.3f} Hz   damped {m['damped_hz']:7.3f} Hz   zeta {m['zeta']:.3f}   "
              f"{m['label']} ({100 * m['share']:.0f} % of its kinetic energy)")
    rc, rd = plant.resonances(c), plant.resonances(d)
    print("Resonance peaks of |H| per output (RMS over the 4 inputs):")
    for name in plant.output_names(params):
        print(f"  {name:12s} {rc[name]:7.3f} Hz continuous, {rd[name]:7.3f} Hz {args.method} @ {args.fs:g} Hz")
    write_bode(params, args)
    return 0


def write_bode(params, args) -> None:
    """Save the Bode plot to ``args.bode`` (atomically), when asked."""
    import os

    from qcar_jax.common.io import atomic_path

    if not args.bode:
        return
    fig = bode_figure(params, args.fs, args.method)
    os.makedirs(os.path.dirname(os.path.abspath(args.bode)), exist_ok=True)
    with atomic_path(args.bode) as tmp:
        fig.savefig(tmp, dpi=120, format="png")
    print(f"Bode plot written to {args.bode}")
