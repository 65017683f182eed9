# Identification grid on the thesis plant: filter length x step size x seed, 60 s of data.
# Finds settings with both paths <= 0.5 % RMS error (the thesis' 150 taps: 2.3 % / < 1 %,
# limited by the slowly decaying 5 Hz sprung mode that 150 taps truncate).
#   qcar sweep sweeps/id_grid.yaml
name: id-grid
description: "LMS identification, n_taps x mu_n x seed, 60 s"
stage: id
plant: {preset: thesis, method: tustin}
fs: 1000
id:
  excitation: {filters: [{order: 4, cutoff_hz: 60}], rms: 0.05}
  n_taps: 500
  mu_normalized: 0.5
  duration_s: 60
parameters:
  id.n_taps: {values: [150, 300, 500, 800, 1200]}
  id.mu_normalized: {min: 0.05, max: 1.2, num: 7, scale: log}
  seed: {values: [0, 1]}
baseline:
  label: "thesis §5.2: 150 taps, thesis-equivalent mu_n 0.01"
  settings: {id.n_taps: 150, id.mu_normalized: 0.01}
metric: {name: rms_error_pct_max, goal: minimize, aggregate: max_over_seeds}
output: {dir: runs/id-grid}
