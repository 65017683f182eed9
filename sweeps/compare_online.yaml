# qcar compare sweeps/compare_online.yaml [--out DIR] [--quick]
#
# Where the on-line method earns its rig time (issue 18): the same recording, a NEW recording
# (prepared on A, replicating B) and a DRIFTING rig, each for TWR (plain and with the RPC-style
# FRF update from every playback) and FxLMS (from zeros and warm-started from the Wiener
# controller on the identified models: control.init: wiener — computed off-line, no rig time).
# Schema and keys: sweeps/compare_thesis.yaml (new keys: plant.drift, cases[].plant.drift,
# cases[].new_recording, twr variants' frf_update / update_min_coherence, fxlms variants'
# init / init_file / tracking; plant.effects / plant.twin below).
#
# The rig-like plant (issue 18, docs/compare.md): `plant: {effects: ...}` — at the top level (every
# case) or in a case (each key a case writes replaces the top-level one) — runs the case on
# qcar_jax.sim.effects' rig-like plant instead of the linear one: `effects` is the sweep's
# plant.effects (a preset name, ideal | rig-like, or a mapping {preset, <RigEffects field>: value};
# docs/rig_effects.md), `twin: FILE` a digital twin from `qcar fit-rig` (its quarter car, input
# delay and effects; `effects` fields beside it merge onto the twin's), both checked by the sweep's
# plant: definition (qcar_jax/spec/plant.py). The identification record, every TWR playback (and
# its FRF update) and FxLMS' adaptation (variants fxlms | modified, warm start and tracking
# included) run through it with its sensor chain and noise (a function of rig time, from
# identification.seed). With plant.drift its quarter car drifts too (docs/compare.md).
schema: qcar-compare/1
name: online
description: >-
  Thesis plant (Tustin, 1 kHz); desired = 4-pole 50 Hz noise through the continuous plant
  (60 s records, faded); identification that identifies well (4-pole 300 Hz excitation,
  1200-tap LMS models); controllers 3000 taps / delay 1000 (Wiener floor ≈ 0.26 / 0.14 %).
fs: 1000.0
plant: {preset: thesis, method: tustin}

identification:
  excitation: {filters: [{order: 4, cutoff_hz: 300.0}], rms: 0.05}
  duration_s: 60.0
  validation_s: 10.0
  seed: 0
  noise_rms: 0.0

window_s: 10.0
thresholds_pct: [5, 2, 1]

fxlms:
  id: {n_taps: 1200, mu_normalized: 0.5}
  passes: 10
  variants:
    - {label: "FxLMS (zeros)", variant: modified, n_taps: 3000, delay: 1000, mu_normalized: 0.2}
    - {label: "FxLMS warm (wiener)", variant: modified, n_taps: 3000, delay: 1000, mu_normalized: 0.2, init: wiener}

twr:
  common:
    nperseg: 4096
    band_hz: [0.5, 200.0]
    taper_hz: 5.0
    regularization: 1.0e-3
    n_iter: 8
    alpha: 1.0
    reference: both
  variants:
    - {label: "TWR"}
    - {label: "TWR + FRF update", frf_update: true, update_min_coherence: 0.9}

cases:
  - name: same_recording
    title: "Same recording (thesis §5.3 desired, 60 s, looped)"
    desired: {generate: {filters: [{order: 4, cutoff_hz: 50.0}], rms: 0.05, duration_s: 60.0, source: continuous_zoh, seed: 1, fade_s: 1.0}}
  - name: new_recording
    title: "New recording: prepared on A (2 playbacks / passes), replicating B"
    desired: {generate: {filters: [{order: 4, cutoff_hz: 50.0}], rms: 0.05, duration_s: 60.0, source: continuous_zoh, seed: 1, fade_s: 1.0}}
    new_recording:
      desired: {generate: {filters: [{order: 4, cutoff_hz: 50.0}], rms: 0.05, duration_s: 60.0, source: continuous_zoh, seed: 11, fade_s: 1.0}}
      prepare_playbacks: 2
  - name: drifting_rig
    title: "Drifting rig: c_s −30 %, k_u −10 % over 600 s from the start of identification"
    desired: {generate: {filters: [{order: 4, cutoff_hz: 50.0}], rms: 0.05, duration_s: 60.0, source: continuous_zoh, seed: 1, fade_s: 1.0}}
    plant: {drift: {c_s: -0.3, k_u: -0.1, duration_s: 600.0}}
    # TWR keeps iterating over the same rig-time span as FxLMS (10 playbacks)
    twr: {common: {n_iter: 10}, variants: [{label: "TWR"}, {label: "TWR + FRF update", frf_update: true, update_min_coherence: 0.9}]}
    # the drifting cases add the warm start with drift tracking (models re-identified on line from the
    # drive and the response, Wiener controller re-computed every resolve_s, applied resolve_latency_s later;
    # the solve (3000 taps, 60 s) took 1-35 s on the shared 2-core VM at load ~6, up to 91 s at load ~9:
    # 30 s is charged — with 120 s the drifting tyre is not held at 1 % (worst window 2.6 / 2.9 %))
    fxlms:
      variants: &drift_variants
        - {label: "FxLMS (zeros)", variant: modified, n_taps: 3000, delay: 1000, mu_normalized: 0.2}
        - {label: "FxLMS warm (wiener)", variant: modified, n_taps: 3000, delay: 1000, mu_normalized: 0.2, init: wiener}
        - {label: "FxLMS warm + tracking", variant: modified, n_taps: 3000, delay: 1000, mu_normalized: 0.2, init: wiener,
           tracking: {model_mu_normalized: 0.1, refresh_s: 10.0, resolve_s: 60.0, resolve_latency_s: 30.0}}
  - name: drifting_tyre
    title: "Drifting tyre: k_u −20 % over 600 s (the sprung / unsprung ratio, and so the floor, unchanged)"
    desired: {generate: {filters: [{order: 4, cutoff_hz: 50.0}], rms: 0.05, duration_s: 60.0, source: continuous_zoh, seed: 1, fade_s: 1.0}}
    plant: {drift: {k_u: -0.2, duration_s: 600.0}}
    twr: {common: {n_iter: 10}}
    fxlms: {variants: *drift_variants}
  - name: rig_like_plant
    title: "Rig-like plant: the calibrated effects of qcar calibrate-rig (servo, delay, friction, damper 2:1, sensors 0.005 G)"
    desired: {generate: {filters: [{order: 4, cutoff_hz: 50.0}], rms: 0.05, duration_s: 60.0, source: continuous_zoh, seed: 1, fade_s: 1.0}}
    # RigEffects.rig_like() (docs/rig_effects.md): every effect on with the rig-like numbers
    plant: {effects: rig-like}
    fxlms: {variants: *drift_variants}

quick: {desired_duration_s: 4.0, id_duration_s: 8.0, passes: 3, n_iter: 3, nperseg: 512, window_s: 1.0}
