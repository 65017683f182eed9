"""The shared no-JAX layer: numpy/scipy pieces that the JAX side and the numpy rig runner both use.

Nothing here imports JAX, the settings layer (:mod:`qcar_jax.spec`) or anything above it.

  io             atomic writes, bounded reads of untrusted files, YAML loading, staged outputs
  validation     identified models held fixed on fresh data: validation error, misalignment
  wiener         least-squares (Wiener) FIR floors and the joint fixed controller (float64)
  warmstart      the initial controller W₀ of ``control.init: zeros | wiener | file``
  plant_numpy    the linear quarter car in numpy, shaped noise, simulated desired responses
  effects_numpy  the rig-like plant in numpy and its effect presets (shared with the JAX twin)
"""
