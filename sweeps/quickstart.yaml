# Quick start (< 2 min on 2 cores): identify the thesis plant, then tune the FxLMS inverse
# controller over step size and reference, and export the best settings for the rig runner.
#   qcar sweep sweeps/quickstart.yaml        ->  runs/quickstart/{results.csv, summary.json, best.yaml, *.png}
# See docs/sweeps.md for every key. The full-size studies are sweeps/id_grid.yaml and
# sweeps/fxlms_grid.yaml (both paths <= 0.5 % / <= 2 % on the thesis plant).
name: quickstart
description: ID then prewhitened FxLMS on the thesis plant, 120 s of control, 6 configurations
stage: control
plant: {preset: thesis}
# scenarios (docs/sweeps.md): a drifting rig over rig time from the start of identification,
#   plant: {preset: thesis, drift: {c_s: -0.3, k_u: -0.1, duration_s: 1800}}
# and a new recording (prepare on this desired response A, then replicate B; new_recording_* columns):
#   new_recording: {seed: 1, prepare_playbacks: 2}      # B: same spectrum, another realisation (or desired: {file: B.npy})
fs: 1000
duration_s: 120                       # control run, s
id:
  excitation: {filters: [{order: 4, cutoff_hz: 60}], rms: 0.05}   # road velocity, m/s (§5.2.2)
  n_taps: 500
  mu_normalized: 0.6                  # mu = mu_n / (n_taps * P_x)
  duration_s: 30
control:
  desired: {filters: [{order: 4, cutoff_hz: 50}], rms: 0.05, plant_method: zoh}   # §5.3.2
  variant: prewhitened
  n_taps: 1000
  delay: 400
  mu_ratio_sprung: 1.0
parameters:
  control.mu_normalized: {values: [0.1, 0.2, 0.4]}
  control.reference: {values: [unsprung, [1.0, 0.2]]}
metric: {name: rms_error_pct_max, goal: minimize, aggregate: max_over_seeds}
output: {dir: runs/quickstart}
