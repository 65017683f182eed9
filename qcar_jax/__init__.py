"""qcar-jax: a JAX engine for a quarter-car suspension test rig.

Modules (import what you need; the package import itself is light):
  plant     the linear two-mass model: params, state space, discretise, simulate, FRF
  signals   Butterworth designs, lfilter/sosfilt with state in/out, shaped noise, power envelopes
"""

__version__ = "0.1.0"

__all__ = ["__version__"]
