# qcar compare sweeps/compare_thesis.yaml [--out DIR] [--quick]
#
# FxLMS (the thesis' on-line method) against the industry batch method (TWR / RPC:
# FRF-inverse iterative drive correction, thesis §2.2.1), on the same simulated rig, the
# same desired response and the same identification record, as replication error vs
# RIG TIME USED (identification + playbacks | identification + adaptation).
#
# Schema qcar-compare/1. Top-level sections are defaults; each case may override
# `identification`, `fxlms` and `twr` (mappings merge key by key, lists replace).
#
# Scenario and warm-start keys (none used in this file; see sweeps/compare_online.yaml):
#   fxlms.variants[].init: zeros | wiener | file   (default zeros) the controller FxLMS adapts
#       from: zeros; wiener = the least-squares FIR of the variant's n_taps / delay on the
#       IDENTIFIED models and the desired record, path weights the raw steps (computed
#       off-line: no rig time; qcar_jax.common.warmstart); file = init_file's weights.
#   fxlms.variants[].init_file: PATH   (init: file only) an .npz holding `weights` (n_taps,)
#       — best_controller.npz of `qcar sweep`, controller.npz of `qcar rig`; relative to this file.
#   fxlms.variants[].tracking: null | {model_mu_normalized: 0.1, refresh_s: 10.0, resolve_s: 60.0,
#       resolve_latency_s: 30.0}   (default null = off; variant fxlms or modified) follow a drifting
#       rig at no extra rig time (qcar_jax.studies.scenarios.fxlms_track): the LMS models are
#       re-identified on line by NLMS (step model_mu_normalized, 0 = fixed) from the drive the rig
#       receives and its measured response — no auxiliary noise, so they improve in the drive's band
#       only — and FxLMS' filtered reference uses them, refreshed every refresh_s [s]; every
#       resolve_s [s] (null = never) the Wiener controller (as init: wiener) is re-computed from
#       the current models while the rig keeps running, and replaces the weights resolve_latency_s
#       [s] after the models were taken (the compute time, charged as staleness; compare.md shows
#       the wall time each solve took here); FxLMS continues from it.
#   twr.variants[].frf_update: false | true   (default false; a TWR setting, spec/twr.py TwrSettings,
#       also the sweep's twr.frf_update) re-estimate the FRF from each
#       playback's drive and response (commercial RPC practice) and rebuild the inverse;
#   twr.variants[].update_min_coherence: 0.9   (default 0.9, in [0, 1]) only bins whose
#       playback coherence is at least this (both paths) are replaced.
#   cases[].new_recording: {desired: <as desired>, prepare_playbacks: 2}   each method is
#       prepared on the case's recording A (identification, then prepare_playbacks playbacks /
#       passes of A, not counted), then must replicate B; rig time and error are on B.
#   plant.drift / cases[].plant.drift: {m_s|m_u|k_s|k_u|c_s: relative change (> -1),
#       duration_s: S, segment_s: 1.0}   linear drift of the named parameters over duration_s
#       of rig time from the start of identification (then constant; held per segment_s):
#       every stage — identification, TWR's playbacks, FxLMS — sees the plant of its time.
schema: qcar-compare/1
name: thesis
description: >-
  Thesis simulation study (§5.3: desired = 4-pole 50 Hz noise through the continuous
  plant) and the two rig data sets of §6.4.2 simulated on the model (1-pole 4 Hz ∗ 4-pole
  50 Hz noise through the rig, 60 s, responses low-passed at 15 / 30 Hz).
fs: 1000.0
plant: {preset: thesis, method: tustin}     # the simulated rig (§5.1.3: Tustin, 1 kHz)

identification:                 # ONE excitation record, used by both methods
  excitation:                   # §5.2.2: white noise, 4th-order Butterworth 60 Hz
    filters: [{order: 4, cutoff_hz: 60.0}]
    rms: 0.05                   # m/s of road velocity
  duration_s: 60.0              # rig time of the identification (same for both)
  validation_s: 10.0            # FxLMS then holds its models on 10 s of fresh excitation (rig time, charged)
  seed: 0
  noise_rms: 0.0                # G, sensor noise on the identification record ([s, u] allowed)

window_s: 10.0                  # FxLMS running error window (§6.3.3: last 10 000 samples)
thresholds_pct: [20, 10, 5, 2, 1]

fxlms:
  id: {n_taps: 150, mu_normalized: 0.2}   # §5.2.3: 150 taps; mu = mu_n / (n_taps * P_x)
  passes: 10                    # adaptation time = passes × record length (record looped)
  variants:
    # sizes of the thesis' simulation (§5.3.3); steps tuned on this case (best of
    # mu_n ∈ {0.02, 0.05} for fxlms, {0.1, 0.3} for modified, over 5 passes)
    - label: "FxLMS N=350 Δ=115"
      variant: fxlms
      n_taps: 350
      delay: 115
      mu_normalized: {sprung: 0.05, unsprung: 0.05}   # mu_i = mu_n,i / (n_taps * P_f,i)
    - label: "modified FxLMS N=350 Δ=115"
      variant: modified
      n_taps: 350
      delay: 115
      mu_normalized: {sprung: 0.3, unsprung: 0.3}

twr:
  common:
    nperseg: 4096               # FRF resolution 0.24 Hz (14 × 2 averages in 60 s); also the
                                # inverse kernel length. 1024 biases H1 by 10-25 % below 5 Hz
                                # (segment-edge leakage) and the LS-both inverse then stalls.
    band_hz: [0.5, 200.0]       # band of interest (covers the desired's content)
    taper_hz: 5.0
    regularization: 1.0e-3      # Tikhonov, relative to the in-band peak of Σw|H|²
    n_iter: 8                   # playbacks
    overhead_s_per_iteration: 0.0   # off-line compute / file handling per iteration
  variants:
    - {label: "TWR α=1 (unsprung ref)", alpha: 1.0, reference: unsprung}
    - {label: "TWR α=0.5 (unsprung ref)", alpha: 0.5, reference: unsprung}
    - {label: "TWR α=1 (LS both outputs)", alpha: 1.0, reference: both}

cases:
  - name: thesis_simulation
    title: "Thesis simulation study (§5.3), 60 s record, looped"
    desired:
      generate:
        filters: [{order: 4, cutoff_hz: 50.0}]
        rms: 0.05
        duration_s: 60.0
        source: continuous_zoh  # MATLAB lsim on the continuous model: mismatch by construction
        seed: 1
        fade_s: 1.0             # raised-cosine fade in/out: the record starts and ends at rest

  - name: rig_15hz
    title: "§6.4.2 data set 1 (15 Hz low-passed), simulated"
    desired:
      generate:
        filters: [{order: 1, cutoff_hz: 4.0}, {order: 4, cutoff_hz: 50.0}]
        rms: 0.05
        duration_s: 60.0
        source: rig
        lowpass: [{order: 4, cutoff_hz: 15.0}]
        seed: 2
        fade_s: 1.0
    fxlms:                      # the thesis' rig sizes (§6.4.3); steps tuned on this case
      variants:
        - {label: "FxLMS N=1700 Δ=550", variant: fxlms, n_taps: 1700, delay: 550, mu_normalized: 0.05}
        - {label: "modified FxLMS N=1700 Δ=550", variant: modified, n_taps: 1700, delay: 550, mu_normalized: 0.1}

  - name: rig_30hz
    title: "§6.4.2 data set 2 (30 Hz low-passed), simulated"
    desired:
      generate:
        filters: [{order: 1, cutoff_hz: 4.0}, {order: 4, cutoff_hz: 50.0}]
        rms: 0.05
        duration_s: 60.0
        source: rig
        lowpass: [{order: 4, cutoff_hz: 30.0}]
        seed: 2
        fade_s: 1.0
    fxlms:                      # the thesis' rig sizes (§6.4.3); steps tuned on this case
      variants:
        - {label: "FxLMS N=1700 Δ=550", variant: fxlms, n_taps: 1700, delay: 550, mu_normalized: 0.05}
        - {label: "modified FxLMS N=1700 Δ=550", variant: modified, n_taps: 1700, delay: 550, mu_normalized: 0.1}

  - name: thesis_simulation_600s
    title: "Thesis simulation study (§5.3), 600 s record as in Fig 5-17"
    desired:
      generate:
        filters: [{order: 4, cutoff_hz: 50.0}]
        rms: 0.05
        duration_s: 600.0
        source: continuous_zoh
        seed: 1
        fade_s: 1.0
    fxlms: {passes: 2}          # 1200 s of adaptation
    twr: {common: {n_iter: 3}}  # 60 + 3 × 600 s

quick: {desired_duration_s: 4.0, id_duration_s: 8.0, passes: 3, n_iter: 3, nperseg: 512, window_s: 1.0}
