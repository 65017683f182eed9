# Identification grid on the thesis plant: excitation band x filter length x step size x seed,
# 60 s of data. Every configuration is judged as a lab would judge it: the final models held
# fixed on 10 s of fresh excitation shaped as in the thesis (4th-order 60 Hz Butterworth) —
# the validation error — not by the running a-priori error, which a large step drives down by
# tracking the signal. With the thesis' 60 Hz excitation plain LMS stalls near 1.5-3 % on the
# unsprung path (its response above 60 Hz is barely excited, so barely learned); a wider band
# identifies both paths well below 0.3 %.
#   qcar sweep sweeps/id_grid.yaml
name: id-grid
description: "LMS identification, excitation band x n_taps x mu_n x seed, 60 s; validated on thesis-shaped noise"
stage: id
plant: {preset: thesis, method: tustin}
fs: 1000
id:
  excitation: {filters: [{order: 4, cutoff_hz: 60}], rms: 0.05}
  validation_excitation: {filters: [{order: 4, cutoff_hz: 60}], rms: 0.05}   # the thesis' shaping
  validation_s: 10
  n_taps: 500
  mu_normalized: 0.5
  duration_s: 60
parameters:
  id.excitation.filters.0.cutoff_hz: {values: [60, 200, 400]}
  id.n_taps: {values: [300, 500, 800, 1200]}
  id.mu_normalized: {min: 0.1, max: 1.0, num: 5, scale: log}
  seed: {values: [0, 1]}
baseline:
  label: "thesis §5.2: 150 taps, 60 Hz excitation, thesis-equivalent mu_n 0.01"
  settings: {id.n_taps: 150, id.mu_normalized: 0.01, id.excitation.filters.0.cutoff_hz: 60}
metric: {name: validation_rms_error_pct_max, goal: minimize, aggregate: max_over_seeds}
output: {dir: runs/id-grid}
