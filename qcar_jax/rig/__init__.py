"""The rig runner: a plain-numpy port that drives a quarter-car rig at 1 kHz from exported
settings (``best.yaml``) — identify, hold, control, safety, logging.

Importing this package (or running ``qcar rig``) never imports JAX. Modules:

  lms          per-sample LMS / NLMS identification with ring buffers (eq 21)
  fxlms        per-sample FxLMS / modified / prewhitened control with ring buffers (eq 23)
  backends     the I/O protocol: sim (numpy plant), udp (datagram per sample), NI-DAQmx
  wire         the UDP wire format: session handshake with nonces, optional HMAC-SHA256 key
  server       ``qcar rig-sim-server``: a plant behind the UDP protocol (127.0.0.1 only)
  runner       the state machine idle → identify → hold → control → ramp-down → stopped
  log          the chunked on-disk sample log and its reader
  summary      rig-log summaries: RMS errors, dB reductions, timing, faults, plots

Settings come from :mod:`qcar_jax.spec` (``best.yaml``, schedules, step sizes), the numpy
plants from :mod:`qcar_jax.common`; the ``qcar rig`` commands live in :mod:`qcar_jax.cli`.
"""
