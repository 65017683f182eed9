# Robust selection (issue 11): FxLMS step size x variant, each run on three plants — the ideal
# linear model (nominal, listed first), the rig-like preset, and a harsher rig (more friction,
# a more asymmetric damper, more sensor noise, a longer transport delay). The robust aggregate
# picks the settings whose worst case over seeds x plants is best and never a setting that
# diverged on any plant; summary.json's "robust" records the nominal pick (ideal plant only),
# the robust pick, and what the robust pick costs on the ideal plant. < 3 min on 2 cores.
#   qcar sweep sweeps/robust_grid.yaml
name: robust-grid
description: "FxLMS mu_n x variant on ideal / rig-like / harsh plants, robust selection, 40 s runs"
stage: control
plant: {preset: thesis, method: tustin, effects: ideal}
fs: 1000
duration_s: 40
id: {n_taps: 200, mu_normalized: 0.2, duration_s: 30}
control:
  desired: {filters: [{order: 4, cutoff_hz: 15}], rms: 0.05, plant_method: zoh}   # §6.4.2 15 Hz data
  n_taps: 300
  delay: 100
parameters:
  control.mu_normalized: {values: [0.003, 0.01, 0.03, 0.1]}
  control.variant: {values: [fxlms, modified]}
  plant.effects:
    values:
      - ideal
      - rig-like
      - {preset: rig-like, friction_n: 44.0, damper_asymmetry: 0.45, noise_rms_g: 0.01, delay_samples: 4}
metric: {name: rms_error_pct_max, goal: minimize, aggregate: robust, over: [seed, plant.effects]}
engine: {final_window: 10000}
output: {dir: runs/robust-grid, keep_best: 1}
