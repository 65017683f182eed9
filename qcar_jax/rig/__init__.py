"""The rig runner: a plain-numpy port that drives a quarter-car rig at 1 kHz from exported
settings (``best.yaml``) — identify, hold, control, safety, logging.

Importing this package (or running ``qcar rig``) never imports JAX. Modules:

  lms          per-sample LMS / NLMS identification with ring buffers (eq 21)
  fxlms        per-sample FxLMS / modified / prewhitened control with ring buffers (eq 23)
  schedules    optax step-size schedules restated in numpy (μ multipliers)
  plant_numpy  the linear quarter car in numpy, shaped noise, simulated desired responses
  backends     the I/O protocol: sim (numpy plant), udp (datagram per sample), NI-DAQmx
  wire         the UDP wire format: session handshake with nonces, optional HMAC-SHA256 key
  server       ``qcar rig-sim-server``: a plant behind the UDP protocol (127.0.0.1 only)
  runner       the state machine idle → identify → hold → control → ramp-down → stopped
  log          the chunked on-disk sample log and its reader
  command      the ``qcar rig``, ``qcar rig-sim-server`` and ``qcar rig-log`` subcommands
"""
