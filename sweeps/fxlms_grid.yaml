# Control grid on the thesis plant that gets both paths below 2 % RMS error over 600 s
# (thesis: 8.4 % / 7.5 %). The levers, all swept or set here:
#  * a longer controller and delay (1500 taps, 400-550 samples): the Wiener floor of the
#    thesis' 350 taps / delay 115 is already > 5 % on the sprung path;
#  * a better ID model (800 taps: 0.04 % / 0.4 %, from id_grid.yaml);
#  * the prewhitened FxLMS variant (modified FxLMS through a fixed whitening filter of the
#    filtered reference: no secondary-path delay in the update, no eigenvalue spread);
#  * the reference: the unsprung response has almost no power below 3 Hz, where ~95 % of the
#    remaining sprung error lives; mixing in the sprung response excites that band;
#  * path weighting: the sprung path at the same normalised step as the unsprung one.
# The baseline row is the thesis' FxLMS at its sizes (350 taps, delay 115, raw mu_s = 2 mu_u).
#   qcar sweep sweeps/fxlms_grid.yaml
name: fxlms-grid
description: "prewhitened FxLMS, reference x mu_n x sprung ratio x delay x seed, 1500 taps, 600 s"
stage: control
plant: {preset: thesis, method: tustin}
fs: 1000
duration_s: 600
id:
  excitation: {filters: [{order: 4, cutoff_hz: 60}], rms: 0.05}
  n_taps: 800
  mu_normalized: 1.0
  duration_s: 60
control:
  desired: {filters: [{order: 4, cutoff_hz: 50}], rms: 0.05, plant_method: zoh}
  variant: prewhitened
  reference: [1.0, 0.2]
  n_taps: 1500
  delay: 550
  mu_normalized: 0.3
  mu_ratio_sprung: 1.0
parameters:
  control.reference: {values: [sprung, [1.0, 0.2], [0.5, 0.5]]}
  control.mu_normalized: {values: [0.2, 0.3, 0.4]}
  control.mu_ratio_sprung: {values: [1.0, 2.0]}
  control.delay: {values: [400, 550]}
  seed: {values: [0, 1]}
baseline:
  label: "thesis §5.3 FxLMS: 350 taps, delay 115, reference unsprung, raw mu_s = 2 mu_u"
  settings:
    control.variant: fxlms
    control.reference: unsprung
    control.n_taps: 350
    control.delay: 115
    control.mu_normalized: 0.1
    control.mu_ratio_sprung: null
    control.mu_ratio_sprung_raw: 2.0
metric: {name: rms_error_pct_max, goal: minimize, aggregate: max_over_seeds}
output: {dir: runs/fxlms-grid}
