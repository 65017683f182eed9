"""qcar-jax: a JAX engine for a quarter-car suspension test rig.

Modules (import what you need; the package import itself is light and does not import JAX):
  plant      the linear two-mass model: params, state space, discretise, simulate, FRF
  signals    Butterworth designs, lfilter/sosfilt with state in/out, shaped noise, power envelopes
  lms        LMS/NLMS identification (eq 21)
  fxlms      FxLMS adaptive inverse control, two error paths (eq 23); modified, prewhitened
  metrics    RMS error %, dB reduction, convergence time, divergence, inverse band, Wiener floors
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

__all__ = ["__version__"]
