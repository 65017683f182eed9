"""qcar-jax: a JAX engine for a quarter-car suspension test rig.

Modules (import what you need; the package import itself is light and does not import JAX):
  plant      the linear two-mass model: params, state space, discretise, simulate, FRF
  signals    Butterworth designs, lfilter/sosfilt with state in/out, shaped noise, power envelopes
  lms        LMS/NLMS identification (eq 21)
  fxlms      FxLMS adaptive inverse control, two error paths (eq 23); modified, prewhitened
  metrics    RMS error %, dB reduction, convergence time, divergence, inverse band, Wiener floors
  validation identified models held fixed on fresh data: validation error, misalignment (no JAX)
  stepsize   the one unit-free step conversion mu_n <-> mu (no JAX)
  kernels    block-exact matmul kernels for LMS/FxLMS sweeps
  sweep      YAML-defined vectorised sweeps (`qcar sweep`)
  settings   the rig-settings schema (best.yaml), no JAX
  rig        the numpy rig runner (`qcar rig`), no JAX
  reproduce  the thesis simulation study (`qcar reproduce`)
  twr        the industry batch method: H1 FRF, regularised inverse, iterative correction
  compare    FxLMS vs TWR, error vs rig time (`qcar compare`)
  effects    rig-like plant effects (servo loop, sensors, friction, damper, lift-off)
  tune, fit  gradients through the scans, `qcar tune`; physical-parameter fitting
"""

__version__ = "0.1.0"

__all__ = ["__version__", "use_cpu_cores"]


def use_cpu_cores(n: int | None = None, *, strict: bool = True) -> int:
    """Make JAX's CPU backend ``n`` devices (default: one per core) so that sweeps use them all.

    XLA runs one CPU device's program mostly on one thread; the sweep kernels split their
    configurations over all local devices (:mod:`qcar_jax.kernels`), so with one device per
    core a 2-core machine runs two halves at once. This sets
    ``XLA_FLAGS=--xla_force_host_platform_device_count=n`` and must run before JAX starts
    its CPU backend (before the first array is made). An explicit device count already in
    ``XLA_FLAGS`` is kept. Returns the device count in effect (the one in XLA_FLAGS).

    Raises RuntimeError when JAX's backends are already initialised with another count
    (``strict=False``: returns the count JAX has instead).
    """
    import os
    import re
    import sys

    flags = os.environ.get("XLA_FLAGS", "")
    m = re.search(r"--xla_force_host_platform_device_count=(\d+)", flags)
    if m:
        return int(m.group(1))
    if n is None:
        n = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    n = int(n)
    if n < 1:
        raise ValueError(f"n must be >= 1 (CPU devices), got {n}")
    if "jax" in sys.modules:
        from jax._src import xla_bridge

        if xla_bridge.backends_are_initialized():
            import jax

            have = len(jax.devices("cpu"))
            if have != n and strict:
                raise RuntimeError(
                    f"use_cpu_cores({n}) must run before JAX starts; it already has {have} CPU device(s)"
                )
            return have
    os.environ["XLA_FLAGS"] = (flags + f" --xla_force_host_platform_device_count={n}").strip()
    return n
