# qcar compare sweeps/compare_four_post.yaml [--out DIR] [--quick]
#
# The four-post full car (issue #19 item 5): multi-channel TWR against multi-channel FxLMS on the
# same simulated rig, the same desired responses and the same identification record, as RMS error
# per channel (8: sprung_fl … sprung_rr, unsprung_fl … unsprung_rr) against RIG TIME USED, with the
# quarter car's accounting (sweeps/compare_thesis.yaml): TWR = identification + n × playback;
# FxLMS = identification + validation + adaptation (the record looped `passes` times).
#
# `plant: {preset: full_car}` (here, or per case) makes a case a full-car case; its keys
# (qcar_jax/spec/compare.py, the FullCar* settings; docs/compare.md):
#   identification: {excitation: {filters, rms}, duration_s, validation_s, seed, noise_rms (G, every
#       channel), mode: simultaneous | sequential, gap_s (sequential only)}   one record, both methods:
#       TWR's H1 of the 8 × 4 FRF matrix (needs the pans mutually uncorrelated: simultaneous) and the
#       LMS identification of FxLMS' 32 FIR paths.
#   fxlms.id: {n_taps, mu_normalized, normalized, leakage}   multi-input LMS, mu = mu_n / (L · P_pan).
#   fxlms.variants[]: {label, variant: fxlms | modified | prewhitened, n_taps, delay, reference (a channel
#       group unsprung | sprung | all, or a list of names), error_channels (same), mu_normalized (a number,
#       or {channel: mu_n}), mu_weighting: equal | relative (mu_n,o ∝ P_f,o / P̄_o, the largest = mu_normalized:
#       raw steps ∝ 1 / P̄_o, every channel's relative error alike), leakage, drive_limit, dac_delay,
#       init: zeros | wiener}
#   twr.common / twr.variants[]: the quarter car's TWR keys that apply (alpha, regularization, rcond,
#       initial_gain, drive_limit, band_hz, taper_hz, min_coherence, nperseg, noverlap, window, n_iter,
#       overhead_s_per_iteration) and weights: relative | equal | {channel: w} (the inverse's output weights).
#   desired: {road: {iso8608_class | roughness_m3, speed_m_s, duration_s, seed, left_right_coherence}, fade_s: 1.0}
#       the zoh model's response to the ISO 8608 road (docs/four_post.md), its pan velocities faded in and
#       out over fade_s (raised cosine): the looped record starts and ends near rest (no jump at the wrap).
# Not on the full car (errors): plant.drift, plant.effects / twin, new_recording.
#
# The rig here is the zoh model itself (method: zoh; the desired responses are the zoh model's too):
# with tustin the rig has a zero at fs/2 and the wheels' desired content above 300 Hz (≈ 1 % of their
# energy) is out of any drive's reach (docs/four_post.md, "Multi-channel TWR").
schema: qcar-compare/1
name: four_post
description: >-
  Four-post full car (full_car preset, zoh at 1 kHz); desired = its response to an ISO 8608 class-C
  road at 20 m/s (60 s, faded over 1 s at both ends, looped); identification 120 s of simultaneous white noise (0.05 m/s per pan);
  TWR: H1 (Welch 4096), the relative-weighted pseudo-inverse in 0.2–490 Hz (λ = 1e-4 σ_peak²), 8 playbacks;
  FxLMS: 2500-tap LMS models, controllers 4 × 4 × 400 taps, Δ = 100, unsprung references, all 8 error
  channels, relative steps (largest μ_n 0.001), from zeros and warm-started (init: wiener), 10 passes.
fs: 1000.0
plant: {preset: full_car, method: zoh}

identification:
  excitation: {filters: [], rms: 0.05}   # white noise on every pan, mutually uncorrelated
  duration_s: 120.0
  validation_s: 10.0
  mode: simultaneous
  seed: 0
  noise_rms: 0.0

window_s: 10.0

fxlms:
  id: {n_taps: 2500, mu_normalized: 0.25}   # simultaneous, 4 pans: joint step 4 × 0.25 (docs/four_post.md)
  passes: 10
  variants:
    - {label: "FxLMS (zeros)", variant: fxlms, n_taps: 400, delay: 100, mu_normalized: 0.001, mu_weighting: relative}
    - {label: "FxLMS warm (wiener)", variant: fxlms, n_taps: 400, delay: 100, mu_normalized: 0.001, mu_weighting: relative, init: wiener}

twr:
  common: {nperseg: 4096, band_hz: [0.2, 490.0], taper_hz: 0.1, regularization: 1.0e-4, weights: relative, n_iter: 8}
  variants:
    - {label: "TWR α=1", alpha: 1.0}
    - {label: "TWR α=0.5", alpha: 0.5}

cases:
  - name: road_c_20
    title: "ISO 8608 class-C road at 20 m/s, 60 s record, looped"
    desired: {road: {iso8608_class: C, speed_m_s: 20.0, duration_s: 60.0, seed: 1}, fade_s: 1.0}

quick: {desired_duration_s: 4.0, id_duration_s: 8.0, passes: 3, n_iter: 3, nperseg: 512, window_s: 1.0}
