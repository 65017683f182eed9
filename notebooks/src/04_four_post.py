# %% [markdown]
# # 04 · The four-post full car: FRF matrix, modes, 32-path identification, FxLMS and TWR per channel
#
# The quarter car's methods on a full vehicle (issue 19; `docs/four_post.md`): a 7-DOF car on four
# wheel pans — inputs the four pan velocities [m/s] (corners FL, FR, RL, RR), outputs eight
# accelerations [G] (`sprung_fl … sprung_rr` at the suspension mounts, then `unsprung_fl …
# unsprung_rr`).
#
# 1. **The model** — the `full_car` preset, its 7 modes and its 8 × 4 FRF matrix.
# 2. **Identification of the 32 paths** — one pan at a time (sequential excitation), a
#    multi-input LMS per output, each path validated on its own contribution.
# 3. **Control per channel** — multi-channel FxLMS (4 × 4 FIR controller, the four unsprung
#    references, all 8 errors) warm-started from the Wiener controller on the identified models,
#    against the multi-channel Wiener floor, on an ISO 8608 class-C road at 20 m/s.
# 4. **TWR per channel** — H1 of the FRF matrix, its weighted regularised pseudo-inverse, and the
#    playbacks.
#
# Both methods side by side with the rig-time accounting: `qcar compare sweeps/compare_four_post.yaml`
# (`docs/compare_four_post.md`). `QCAR_FAST=1` (read in the parameters cell) runs everything at
# 200 Hz on short records in seconds; the numbers are then only illustrative.

# %% tags=["parameters"]
# Parameters (edit here, or set QCAR_FAST=1 for the short CI run).
import os

FAST = os.environ.get("QCAR_FAST", "0").strip().lower() not in ("", "0", "false", "no")

FS = 200.0 if FAST else 1000.0  # sample rate [Hz]
SEED = 0
# identification: one pan at a time, white noise
ID_DURATION_S = 40.0 if FAST else 120.0  # the whole record, gaps included [s]
ID_GAP_S = 2.0 if FAST else 2.5  # silence between pans (>= the model length) [s]
ID_FILTERS = []  # white: the models must hold the whole band the road excites (the warm start inverts them there)
ID_RMS = 0.05  # m/s per pan
ID_TAPS = 300 if FAST else 2500  # FIR length of each of the 32 models
ID_MU_N = 0.8
# the road and the controller
ROAD = {"iso8608_class": "C", "speed_m_s": 20.0, "duration_s": 10.0 if FAST else 60.0, "seed": 1}
N_TAPS, DELAY = (40, 10) if FAST else (400, 100)
PASSES = 3 if FAST else 5
MU_N_MAX = 0.0005 if FAST else 0.001  # the largest channel's unit-free step (relative steps)
# TWR
NPERSEG = 512 if FAST else 4096
N_PLAYBACKS = 4 if FAST else 8

# %%
import jax
import jax.numpy as jnp
import matplotlib.pyplot as plt
import numpy as np

from qcar_jax import fxlms_multi, lms_multi, plant, twr_multi
from qcar_jax.common import excitation, plant_numpy, validation, wiener_multi
from qcar_jax.spec import stepsize
from qcar_jax.spec.signals import Iso8608Road
from qcar_jax.studies.desired import fade_ends
from qcar_jax.studies.four_post import path_contributions, relative_weights
from qcar_jax.studies.four_post_control import relative_error_steps
from qcar_jax.sweep import signals_np

jax.config.update("jax_enable_x64", True)
plt.rcParams.update({"figure.figsize": (11, 4), "axes.grid": True, "grid.alpha": 0.3})
NAMES, CORNERS = plant.FULL_CAR_OUTPUTS, plant.CORNERS
print(f"jax {jax.__version__} on {jax.devices()[0].platform}; fast mode: {FAST}; fs = {FS:g} Hz")

# %% [markdown]
# ## 1 · The model: 7 modes and the 8 × 4 FRF matrix
#
# A rigid body (heave z, pitch θ, roll φ) on four suspensions, four unsprung masses on their
# tyres. The preset is a generic mid-size sedan (`docs/four_post.md`: 1200 kg, 1800 / 450 kg·m²,
# CG 1.2 m / 1.5 m from the axles, track 1.55 m). Its modes: the body's three near 1.3–1.7 Hz, and
# the wheel hops (in phase / anti-phase per axle) near 11 Hz.

# %%
params = plant.FullCarParams.full_car()
# the numpy twin of plant.continuous_ss / discretize (the same equations, no JAX dispatch per matrix op)
css_np = plant_numpy.full_car_ss(params.as_dict())
mats = plant_numpy.discretize(css_np, FS, "zoh")  # the rig in this notebook (the desired responses are zoh too)
css = plant.StateSpace(*(jnp.asarray(m) for m in css_np), None)
dss = plant.StateSpace(*(jnp.asarray(m) for m in mats), 1.0 / FS)
for m in plant.full_car_modes(params):
    print(f"{m['label']:<28s} {m['natural_hz']:6.3f} Hz  ζ = {m['zeta']:.3f}  ({100 * m['share']:.0f} % of its kinetic energy)")

freqs = np.logspace(-1, np.log10(0.45 * FS), 400)
H = np.asarray(jax.jit(plant.frequency_response_matrix)(css, jnp.asarray(freqs)))  # (n_f, 8, 4), continuous model (one compiled program)
fig, axes = plt.subplots(2, 4, figsize=(14, 6), sharex=True, sharey="row")
for j, corner in enumerate(CORNERS):
    for row, (group, sl) in enumerate((("sprung", slice(0, 4)), ("unsprung", slice(4, 8)))):
        ax = axes[row, j]
        for o in range(sl.start, sl.stop):
            ax.loglog(freqs, np.abs(H[:, o, j]), label=NAMES[o])
        ax.set_title(f"{group} outputs ← pan {corner}", fontsize=9)
        if j == 0:
            ax.set_ylabel("|H| [G per m/s]")
        if row == 1:
            ax.set_xlabel("frequency [Hz]")
    axes[0, j].legend(fontsize=7)
fig.suptitle("full car FRF matrix: each pan's velocity → the 8 accelerations")
fig.tight_layout()

# %% [markdown]
# ## 2 · Identification of the 32 paths
#
# One pan at a time (`common.excitation`, sequential: four equal segments with silence between
# them, so a weak cross path is not swamped by the direct path's residual), a multi-input LMS per
# output (`lms_multi.identify`, μ_oi = μ_n / (L · P_i)). Each path ĥ_oi is judged on its own
# **contribution** c_oi = h_oi ∗ u_i of a fresh validation record (`validation.path_validation_rms_error_pct`):
# a weak cross path is held to the same relative error as a direct one.

# %%
n_id = round(ID_DURATION_S * FS)
u_id = excitation.excitation("sequential", n_id, 4, ID_FILTERS, ID_RMS, FS, seed=SEED, stream=0,
                             gap_samples=round(ID_GAP_S * FS))
y_id = plant_numpy.simulate(mats, u_id)  # (n, 8) [G], the numpy twin of plant.simulate
mu_id = lms_multi.raw_steps(jnp.full((8,), ID_MU_N), ID_TAPS, jnp.full((4,), ID_RMS**2))
ident = lms_multi.identify(jnp.asarray(u_id), jnp.asarray(y_id), mu_id, ID_TAPS)
models = np.asarray(ident.weights)  # (8, 4, L)
u_val = excitation.simultaneous_noise(round(5.0 * FS), 4, ID_FILTERS, ID_RMS, FS, seed=SEED, stream=4)
contrib = path_contributions(dss, u_val)  # (n, 8, 4): each pan's contribution alone, from rest
path_pct = validation.path_validation_rms_error_pct(models, u_val, contrib)  # (8, 4)
out_pct = validation.mimo_validation_rms_error_pct(models, u_val, contrib.sum(axis=2))
print(f"{ID_DURATION_S:g} s of identification: every path <= {path_pct.max():.3f} %, "
      f"{int(np.sum(path_pct <= 1.0))}/32 paths <= 1 %; every output <= {out_pct.max():.3f} %")

fig, ax = plt.subplots(figsize=(6, 6))
im = ax.imshow(np.log10(path_pct), cmap="viridis")
for o in range(8):
    for i in range(4):
        ax.text(i, o, f"{path_pct[o, i]:.2f}", ha="center", va="center", color="w", fontsize=8)
ax.set_xticks(range(4), [f"from {c}" for c in CORNERS])
ax.set_yticks(range(8), NAMES)
ax.grid(False)
ax.set_title("validation error per path [%] (log colour)")
fig.colorbar(im, ax=ax, label="log10 %")
fig.tight_layout()

# %% [markdown]
# ## 3 · Control per channel: multi-channel FxLMS against the Wiener floor
#
# Desired: the car's response to an ISO 8608 class-C road at 20 m/s (`signals_np.road_velocity`, faded).
# The controller W (4 actuators × 4 unsprung references × N taps) starts from the Wiener controller
# on the identified models (`wiener_multi.warm_start`, computed off-line), then adapts by all 8
# errors through the 32 identified paths; the steps are per channel, raw μ_o ∝ 1/P̄_o (every
# channel's *relative* error alike, the floor's weighting). The floor: the best fixed controller
# of the same N, Δ on the true plant (`wiener_multi.floor`).

# %%
road = Iso8608Road(**ROAD)
# the pan velocities faded in and out over 1 s, so the looped record starts and ends near rest (no jump at the wrap)
u_road = fade_ends(np.array(signals_np.road_velocity(road, FS, params)), round(1.0 * FS))
desired = plant_numpy.simulate(mats, u_road)  # (n, 8) [G]
n = desired.shape[0]
w0 = wiener_multi.warm_start(models, desired, N_TAPS, DELAY)
loop = np.tile(desired, (PASSES, 1))
s = fxlms_multi.setup(loop, dss, models, N_TAPS, DELAY, mu_normalized=1.0, variant="fxlms", w0=w0)
p_f = np.asarray(s.filtered_reference_power)  # P_f,o: the power of output o's filtered references
mu_n = relative_error_steps(MU_N_MAX, p_f, np.mean(desired**2, axis=0))  # μ_n,o ∝ P_f,o / P̄_o, the largest MU_N_MAX
s = s._replace(params=s.params._replace(mu=jnp.asarray(stepsize.raw_step(mu_n, N_TAPS, p_f))))
ctl = fxlms_multi.MultiResult.from_run(s, *jax.jit(fxlms_multi.run, static_argnames="variant")(s.state, s.inputs, s.params,
                                                                                              variant="fxlms"))
last = ctl.metrics(fs=FS, window=n)  # the last pass, per channel
fl = wiener_multi.floor(desired, N_TAPS, DELAY, plant=mats)
fx_pct = np.array([last[f"rms_error_pct_{c}"] for c in NAMES])
e, dd = np.asarray(ctl.error), np.asarray(ctl.desired_delayed)
pass_pct = np.stack([100 * np.sqrt(np.mean(e[k * n:(k + 1) * n] ** 2, axis=0) / np.mean(dd[k * n:(k + 1) * n] ** 2, axis=0))
                     for k in range(PASSES)])
for c, p, f in zip(NAMES, fx_pct, fl.rms_error_pct, strict=True):
    print(f"{c:<12s} FxLMS {p:6.2f} %   Wiener floor {f:6.2f} %   ratio {p / f:5.2f}")

fig, ax = plt.subplots()
x = np.arange(8)
ax.bar(x - 0.2, pass_pct[0], 0.4, label="FxLMS, first pass (warm start)")
ax.bar(x + 0.2, fx_pct, 0.4, label=f"FxLMS, pass {PASSES}")
ax.plot(x, fl.rms_error_pct, "k_", ms=25, mew=2, label="Wiener floor (true plant)")
ax.set_xticks(x, NAMES, rotation=30)
ax.set_ylabel("RMS error [%]")
ax.set_title(f"multi-channel FxLMS per channel (N = {N_TAPS}, Δ = {DELAY}, unsprung references, 8 errors)")
ax.legend(fontsize=8)
fig.tight_layout()

# %% [markdown]
# ## 4 · TWR per channel
#
# The batch method: H1 of the 8 × 4 FRF matrix, H = S_yu S_uu⁻¹ per bin, from the same identification
# record (the pans played one at a time are uncorrelated too: S_uu is diagonal; simultaneous noise,
# `twr_multi.identify_frf`, works as well), the weighted regularised pseudo-inverse per bin by SVD
# (`twr_multi.inverse_gain`, weights 1 / mean square of each desired channel), then playbacks
# u_{k+1} = u_k + α H⁺ (y_d − y_k), each from rest (`twr_multi.iterate`).

# %%
est = twr_multi.h1_estimate(u_id, y_id, FS, NPERSEG)  # the identification record of section 2 (one pan at a time)
gain = twr_multi.inverse_gain(est.frf, est.freqs_hz, weights=relative_weights(desired), band_hz=(0.2, 0.49 * FS),
                              regularization=1e-4, taper_hz=0.1)
tw = twr_multi.iterate(dss, desired, twr_multi.inverse_kernel(gain, NPERSEG), alpha=1.0, n_iter=N_PLAYBACKS)
twr_pct = np.asarray(tw.rms_error_pct)  # (n_playbacks, 8)
for c, p in zip(NAMES, twr_pct[-1], strict=True):
    print(f"{c:<12s} TWR after {N_PLAYBACKS} playbacks {p:6.2f} %")

fig, ax = plt.subplots()
for j, c in enumerate(NAMES):
    ax.semilogy(np.arange(1, N_PLAYBACKS + 1), twr_pct[:, j], "o-" if j < 4 else "s--", label=c)
ax.set_xlabel("playback")
ax.set_ylabel("RMS error [%]")
ax.set_title("multi-channel TWR per channel")
ax.legend(fontsize=7, ncol=2)
fig.tight_layout()
