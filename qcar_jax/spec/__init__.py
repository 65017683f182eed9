"""The typed settings layer (no JAX): what a user writes or a command exports.

Imports only :mod:`qcar_jax.common`; everything above (the JAX core, engines, studies, the
rig runner, the commands) reads its settings through here.

  limits        bounds on the sizes a settings file may ask for (sweep, compare, tune, TWR)
  signals       Butterworth filter specs, shaped noise, excitation / desired-response sources
  plant         PlantSpec: a sweep's plant (preset, overrides, method, input delay, effects)
  twr           TwrSettings: the TWR / RPC batch method's knobs, defaults and validator
  sweep         a sweep's run-level sections: MetricSpec, EngineSpec, OutputSpec, GridSpec
  compare       a ``qcar compare`` file: CompareSpec, CompareCase and their parts
  tune          TuneSettings: a tune file's ``tune:`` section, its defaults and validator
  stepsize      the one unit-free step conversion μ_n ↔ μ and the power floor
  schedules     step-size schedules (optax formulas restated in numpy)
  drift         ``plant.drift``: relative parameter drift over rig time
  rig_settings  the rig-settings file ``best.yaml`` (``qcar-rig-settings/1``) and its model files
"""
