# The full car (issue #19): multi-channel FxLMS replaying an ISO 8608 class-C road at 20 m/s on
# all 8 channels, after identifying the 32 paths (id section), as a sweep: step size x warm start.
# Small (a few minutes on 2 cores); the acceptance-size run (600 s, 400 taps) is
# `qcar study four-post-control` (docs/four_post.md).
#   python -m qcar_jax.cli sweep sweeps/four_post_control.yaml   ->  runs/four_post_control/{results.csv, summary.json}
# Columns (docs/sweeps.md "Full car"): per channel rms_error_pct_<c>, db_reduction_<c>,
# convergence_time_s_<c>, diverged_<c>, the multi-channel Wiener floor wiener_rms_error_pct_<c>
# and wiener_ratio_<c>; rms_error_pct_max (the worst channel: the selection metric here).
name: four_post_control
description: full car, multi-channel FxLMS (modified), 4 references x 8 errors, class-C road, mu_n x init
stage: control
plant: {preset: full_car}
fs: 1000
duration_s: 40                        # the control run, s (the road is this long)
id:
  excitation: {filters: [{order: 8, cutoff_hz: 250}], rms: 0.05}
  n_taps: 300
  duration_s: 20
  mode: sequential
  gap_s: 0.3
  mu_normalized: 0.8
  validation_s: 5
control:
  desired: {road: {iso8608_class: C, speed_m_s: 20, left_right_coherence: 0}}   # seed: the configuration's
  reference: unsprung                 # the four unsprung desired responses
  error_channels: all                 # all 8 outputs adapt the controller
  variant: modified
  n_taps: 100
  delay: 30
parameters:
  control.mu_normalized: {values: [0.003, 0.01]}   # the largest channel's; the others' relative (docs)
  control.init: {values: [zeros, wiener]}
metric: {name: rms_error_pct_max, goal: minimize}
engine: {final_window: 10000}
output: {dir: runs/four_post_control}
