"""The typed settings layer (no JAX): what a user writes or a command exports.

Imports only :mod:`qcar_jax.common`; everything above (the JAX core, engines, studies, the
rig runner, the commands) reads its settings through here.

  stepsize      the one unit-free step conversion μ_n ↔ μ and the power floor
  schedules     step-size schedules (optax formulas restated in numpy)
  drift         ``plant.drift``: relative parameter drift over rig time
  rig_settings  the rig-settings file ``best.yaml`` (``qcar-rig-settings/1``) and its model files
"""
