# The full car (issue #19): identification of its 32 FIR paths (8 outputs x 4 wheel pans) as a
# sweep: step size x excitation mode. Small (a few minutes on 2 cores); the acceptance-size run
# (120 s, 2500 taps, every path <= 1 %) is `qcar study four-post` (docs/four_post.md).
#   python -m qcar_jax.cli sweep sweeps/four_post_id.yaml   ->  runs/four_post_id/{results.csv, summary.json}
# Columns (docs/sweeps.md "Full car"): rms_error_pct_<output> (validation: the final models held
# fixed on a fresh record), rms_error_pct_<output>_from_<corner> per path, rms_error_pct_max
# (worst output), rms_error_pct_max_path (worst of the 32 paths: the selection metric here).
name: four_post_id
description: full car, 32-path multi-input LMS, mu_n x simultaneous | sequential, 20 s, 300 taps
stage: id
plant: {preset: full_car}            # tustin, one sample of command delay (the rig model)
fs: 1000
id:
  excitation: {filters: [{order: 8, cutoff_hz: 250}], rms: 0.05}   # each pan, m/s
  n_taps: 300
  duration_s: 20                      # the whole record (sequential: 4 segments and 3 gaps)
  gap_s: 0.3                          # sequential: silence between actuators, s (>= n_taps / fs)
  validation_s: 5
parameters:
  id.mu_normalized: {values: [0.2, 0.8]}    # mu_oi = mu_n / (n_taps * rms^2)
  id.mode: {values: [simultaneous, sequential]}
metric: {name: rms_error_pct_max_path, goal: minimize}
output: {dir: runs/four_post_id}
