"""The rig-like plant in JAX (a digital twin of the test rig beyond the linear model).

  effects  actuator servo loop, sensors, friction, nonlinear damper and spring, tyre lift-off
  loop     LMS identification and FxLMS control run around the rig-like plant
"""
