# TWR / RPC-style iterative drive correction (qcar_jax.twr) on the thesis plant, as a sweep:
# learning factor x regularisation x FRF resolution x seed. Tiny (about a minute on 2 cores).
# Columns: last playback's RMS error % / dB per path, convergence_time_s_* = rig time (ID +
# n playbacks) when the error settles; per-playback metrics in twr_iterations.csv; the pick
# goes to best_twr.yaml + best_drive.npy (TWR has no online rig settings: no best.yaml).
#   qcar sweep sweeps/twr_grid.yaml
name: twr-grid
description: "TWR alpha x regularization x nperseg x seed, 30 s playbacks, thesis plant"
stage: twr
plant: {preset: thesis, method: tustin}
fs: 1000
duration_s: 30                  # playback length = the desired response's length
control:
  desired: {filters: [{order: 4, cutoff_hz: 15}], rms: 0.05, plant_method: zoh}   # §6.4.2 15 Hz data
twr:
  id_duration_s: 30
  excitation: {filters: [{order: 4, cutoff_hz: 60}], rms: 0.05}
  band_hz: [0.5, 40.0]
  n_iter: 6
  reference: unsprung
parameters:
  twr.alpha: {values: [0.5, 1.0]}
  twr.regularization: {values: [1.0e-3, 1.0e-2]}
  twr.nperseg: {values: [1024, 4096]}
  seed: {values: [0, 1]}
metric: {name: rms_error_pct_max, goal: minimize, aggregate: max_over_seeds}
engine: {final_window: 10000}
output: {dir: runs/twr-grid, keep_best: 1}
