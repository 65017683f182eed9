# The acceptance study of issue 20 (qcar study twin-study): the small settings
# grid tuned on (a) a rig's twin, (b) the true rig plant, (c) the ideal linear plant. The study
# replaces plant: with each of the three; written here on the ideal linear plant (c).
#   qcar sweep sweeps/twin_study.yaml            (the ideal-plant tuning alone)
name: twin-study
description: "FxLMS mu_n x controller length, 15 Hz desired, 20 s control runs, for the twin study"
stage: control
plant: {preset: thesis, method: tustin}
fs: 1000
duration_s: 20
id: {n_taps: 150, mu_normalized: 0.2, duration_s: 30}
control:
  desired: {filters: [{order: 4, cutoff_hz: 15}], rms: 0.05, plant_method: zoh}   # §6.4.2 15 Hz data
  n_taps: 200
  delay: 60
parameters:
  control.mu_normalized: {values: [0.003, 0.01, 0.03, 0.1, 0.3]}
  control.n_taps: {values: [200, 300]}
metric: {name: rms_error_pct_max, goal: minimize}
engine: {final_window: 5000}
output: {dir: runs/twin-study, keep_best: 1, plots: false}
