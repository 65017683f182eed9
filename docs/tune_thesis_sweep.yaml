# qcar sweep docs/tune_thesis_sweep.yaml   (the grid: 5 step sizes x 2 seeds)
# qcar tune  docs/tune_thesis.yaml         (gradient tuning from the grid's best.yaml)
#
# Thesis-size control study (§5.3.3: 150-tap identification, 350-tap controller, delay 115),
# 60 s runs instead of 600 s so that the example runs in minutes on a laptop CPU.
name: tune-thesis
stage: control
fs: 1000.0
precision: float32
duration_s: 60.0
plant: {preset: thesis, method: tustin}
id: {n_taps: 150, mu_normalized: 0.2, duration_s: 60.0}
control: {n_taps: 350, delay: 115, mu_normalized: 0.1, mu_ratio_sprung: 0.05}
metric: {name: rms_error_pct_max, aggregate: mean_over_seeds}
output: {dir: runs/tune-thesis}
parameters:
  seed: {values: [0, 1]}
  control.mu_normalized: {values: [0.02, 0.05, 0.1, 0.2, 0.4]}
