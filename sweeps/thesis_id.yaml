# The thesis' identification study (§5.2) at its own sizes: 150 taps on both paths, shaped
# noise through a 4th-order 60 Hz Butterworth, around the thesis-equivalent step size.
# The thesis' raw mu = 0.0002 is not transferable (it depends on signal amplitudes the thesis
# does not record); mu_n = 0.01 is the normalised step whose convergence times come closest to
# the thesis' (~30 s sprung, ~50 s unsprung) on this plant — the baseline row.
#   qcar sweep sweeps/thesis_id.yaml
name: thesis-id
description: "§5.2 identification, 150 taps, mu_n swept around the thesis-equivalent 0.01"
stage: id
plant: {preset: thesis, method: tustin}
fs: 1000
id:
  excitation: {filters: [{order: 4, cutoff_hz: 60}], rms: 0.05}
  n_taps: 150
  mu_normalized: 0.01
  duration_s: 120
parameters:
  id.mu_normalized: {min: 0.003, max: 0.5, num: 8, scale: log}
  seed: {values: [0, 1]}
baseline:
  label: "thesis §5.2: 150 taps, thesis-equivalent mu_n 0.01"
  settings: {id.mu_normalized: 0.01}
metric: {name: validation_rms_error_pct_max, goal: minimize, aggregate: max_over_seeds}  # the frozen models on fresh data
output: {dir: runs/thesis-id}
