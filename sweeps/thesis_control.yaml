# The thesis' control study (§5.3) and the grid around it: FxLMS (eq 23), desired = 4-pole
# 50 Hz noise through the continuous plant (exact ZOH), controller plant = Tustin model, ID
# models from the thesis' 150-tap identification, 600 s. The baseline row is the thesis:
# 350 taps, delay 115, raw mu_sprung = 2 mu_unsprung (a normalised ratio of about 0.05 here:
# the sprung filtered reference carries ~1/40 of the unsprung power).
# At these sizes the Wiener floor itself is above 2 % on the sprung path; see fxlms_grid.yaml
# for the settings that get both paths below 2 %.
#   qcar sweep sweeps/thesis_control.yaml
name: thesis-control
description: "§5.3 FxLMS grid over mu_n, n_taps, delay around the thesis' 350 taps / delay 115"
stage: control
plant: {preset: thesis, method: tustin}
fs: 1000
duration_s: 600
id:
  excitation: {filters: [{order: 4, cutoff_hz: 60}], rms: 0.05}
  n_taps: 150
  mu_normalized: 0.01
  duration_s: 120
control:
  desired: {filters: [{order: 4, cutoff_hz: 50}], rms: 0.05, plant_method: zoh}
  reference: unsprung
  variant: fxlms
  n_taps: 350
  delay: 115
  mu_normalized: 0.1
  mu_ratio_sprung_raw: 2.0          # the thesis' mu_z = 2 mu_u, in raw units
parameters:
  control.mu_normalized: {min: 0.01, max: 0.3, num: 6, scale: log}
  control.n_taps: {values: [350, 700, 1500]}
  control.delay: {values: [115, 250, 550]}
  seed: {values: [0, 1]}
grid: {skip_invalid: true}          # delay 550 needs more than 350 taps
baseline:
  label: "thesis §5.3: 350 taps, delay 115, raw mu_s = 2 mu_u"
  settings: {control.n_taps: 350, control.delay: 115, control.mu_normalized: 0.1}
metric: {name: rms_error_pct_max, goal: minimize, aggregate: max_over_seeds}
output: {dir: runs/thesis-control}
