# %% [markdown]
# # 01 · The quarter-car model and its LMS identification
#
# What this notebook shows, in the order a test engineer meets it on a rig day:
#
# 1. **The model** — the linear two-mass quarter car of the thesis (§5.1, Table 2 read
#    physically), its resonances and its frequency response (FRF): road *velocity* in m/s in,
#    sprung and unsprung *acceleration* in G out.
# 2. **Identification** — two LMS adaptive FIR filters learn excitation → sprung and
#    excitation → unsprung acceleration (eq 21). A whole sweep over the unit-free step size
#    μ_n runs as **one `jax.vmap`-ed scan**; the learning curves show how fast each step
#    converges and where it levels off.
# 3. **Identified vs true** — the learned FIR weights against the model's impulse response and
#    FRF.
#
# Run it top to bottom (Kernel → Restart & Run All). `QCAR_FAST=1` in the environment (read in
# the parameters cell) shortens every signal so the whole notebook runs in seconds. How the
# modules fit together: `docs/design.md`.

# %% tags=["parameters"]
# Parameters (edit here, or set QCAR_FAST=1 for the short CI run).
import os

FAST = os.environ.get("QCAR_FAST", "0").strip().lower() not in ("", "0", "false", "no")

FS = 1000.0  # sample rate [Hz] (§5.1.3: Tustin at 1 kHz)
SEED = 0
EXCITATION = {
    "filters": [{"order": 4, "cutoff_hz": 60.0}],
    "rms": 0.05,
}  # road velocity, m/s (§5.2.2)
ID_DURATION_S = 10.0 if FAST else 120.0  # identification run [s]
N_TAPS = 150  # FIR length of each model (thesis §5.2.3)
# unit-free step sizes mu_n = mu * n_taps * P_x (P_x = mean square of the excitation)
MU_N_GRID = (
    [0.01, 0.05, 0.2, 0.6, 1.5]
    if FAST
    else [0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.4, 0.6, 1.0, 1.5]
)
WINDOW = 5000 if FAST else 10000  # converged section for the RMS metrics [samples] (§6.3.3)

# %%
import jax
import jax.numpy as jnp
import matplotlib.pyplot as plt
import numpy as np

from qcar_jax import lms, metrics, plant, signals
from qcar_jax.common import plant_numpy

jax.config.update("jax_enable_x64", True)  # the thesis' MATLAB ran in double precision
plt.rcParams.update({"figure.figsize": (10, 4), "axes.grid": True, "grid.alpha": 0.3})
PATHS = ("sprung", "unsprung")
print(f"jax {jax.__version__} on {jax.devices()[0].platform}; fast mode: {FAST}")

# %% [markdown]
# ## 1 · The model
#
# Two masses: the sprung mass m_s (the car body corner, coordinate z) sits on the suspension
# spring k_s and damper c_s; the unsprung mass m_u (wheel and upright, coordinate y) sits on
# the tire spring k_u, whose lower end is the rig's tire pan x_in. The input is the pan's
# **velocity** ẋ_in [m/s]; the outputs are the two **accelerations** [G], always ordered
# `[sprung, unsprung]`.
#
# Table 2 of the thesis prints m_u = 540 lb and m_s = 90 lb; the labels are swapped (the corner
# weighs 630 lb, and only sprung = 540 lb gives the reported 5.3 Hz / 26 Hz resonances).
# `QuarterCarParams.thesis()` reads it physically.

# %%
params = plant.QuarterCarParams.thesis()
css = plant.continuous_ss(params)  # continuous time: the "true" car
dss = plant.discretize(css, FS, "tustin")  # what the controller's world runs on (§5.1.3)
units = {"m_s": "kg", "m_u": "kg", "k_s": "N/m", "k_u": "N/m", "c_s": "N·s/m"}
for name, value in params.as_dict().items():
    print(f"{name:4s} = {value:12.1f} {units[name]}")
for m in plant.modes(css):
    print(f"mode: natural {m['natural_hz']:6.2f} Hz, damping ratio {m['zeta']:.3f}")
res_hz = plant.resonances(css)
print(
    "|H| peaks:",
    ", ".join(f"{p} {f:.2f} Hz" for p, f in res_hz.items()),
    "(thesis Fig 5-2: 5.3 / 26 Hz)",
)

# %% [markdown]
# ### Frequency response
#
# Magnitude in dB re 1 G per (m/s) of road velocity. The bilinear (Tustin) model matches the
# continuous one except near Nyquist, where its frequency axis is warped; zero-order hold
# (ZOH) is the exact sampling of the continuous model for a piecewise-constant input — the
# desired responses of notebook 02 are made with it (like the thesis' `lsim`, §5.3.2).

# %%
f_hz = np.geomspace(0.5, 0.49 * FS, 800)
zss = plant.discretize(css, FS, "zoh")
H = {
    name: np.asarray(plant.frequency_response(ss, jnp.asarray(f_hz)))
    for name, ss in (("continuous", css), ("Tustin 1 kHz", dss), ("ZOH 1 kHz", zss))
}
fig, axes = plt.subplots(2, 2, figsize=(11, 6), sharex=True)
for j, p in enumerate(PATHS):
    for (name, h), ls in zip(H.items(), ("-", "--", ":")):
        axes[0, j].semilogx(f_hz, 20 * np.log10(np.abs(h[:, j])), ls, label=name)
        axes[1, j].semilogx(f_hz, np.degrees(np.unwrap(np.angle(h[:, j]))), ls, label=name)
    axes[0, j].axvline(res_hz[p], color="k", lw=0.8, alpha=0.5)
    axes[0, j].set_title(f"{p} acceleration / road velocity (peak {res_hz[p]:.2f} Hz)")
    axes[0, j].set_ylabel("|H| [dB re 1 G/(m/s)]")
    axes[1, j].set_ylabel("phase [deg]")
    axes[1, j].set_xlabel("frequency [Hz]")
axes[0, 0].legend()
fig.tight_layout()
plt.show()

# %% [markdown]
# ## 2 · Identification by LMS, a vmapped μ sweep
#
# The excitation is white noise through a 4th-order 60 Hz Butterworth (§5.2.2), as road
# velocity. Each path's FIR model adapts by eq 21, `W ← W + μ e X` with the tap vector
# X = [x_k … x_{k−L+1}]. The step is given **unit-free**, μ_n = μ · L · P_x: raw μ values
# depend on the signal amplitude (the thesis' simulation and rig μ differ by 1000×), μ_n does
# not. Mean-square stability for white input needs μ_n < 2/3; shaped noise lowers that bound.
#
# All grid points run in one compiled, vmapped scan (`jax.vmap` over μ_n of
# `lms.identify_plant`, which itself vmaps over the two paths). Two errors are reported per
# step: the **running** (a-priori) error e_k = d_k − W_kᵀX_k the filter makes while it adapts —
# what the thesis plots — and the **frozen** error of the final weights held fixed, which is
# what the model is worth to the controller later.

# %%
key = jax.random.PRNGKey(SEED)
n_id = round(ID_DURATION_S * FS)
x = signals.band_limited_noise(
    key, n_id, EXCITATION["filters"], EXCITATION["rms"], FS, dtype=jnp.float64
)
y = plant_numpy.simulate(dss.matrices, x)  # (n, 2) the "measured" accelerations [G] (numpy twin of plant.simulate)
p_x = float(jnp.mean(x**2))
print(
    f"{n_id} samples; excitation rms {np.sqrt(p_x):.4f} m/s; response rms "
    + ", ".join(
        f"{p} {float(jnp.sqrt(jnp.mean(y[:, j] ** 2))) * 1e3:.1f} mG" for j, p in enumerate(PATHS)
    )
)


@jax.jit
def id_sweep(x, y, mu_n):
    """LMS identification of both paths for every mu_n (vmapped): results stacked on axis 0."""

    def fir(h):  # the causal FIR h * x, (n,)
        return jnp.convolve(x, h, precision=jax.lax.Precision.HIGHEST)[: x.shape[0]]

    def one(m):
        r = lms.identify_plant(x, y, m / (N_TAPS * jnp.mean(x**2)), N_TAPS)
        return dict(
            weights=r.weights,  # (2, L)
            error=r.error,  # (n, 2) a-priori error [G]
            mu=r.mu,
            rms_pct=metrics.rms_error_pct(r.error, y, WINDOW),
            frozen_pct=metrics.rms_error_pct(y - jax.vmap(fir, out_axes=1)(r.weights), y, WINDOW),
            db=metrics.db_reduction(r.error, y, FS, WINDOW),
            t_conv=metrics.convergence_time_s(r.error, FS, final_window=WINDOW),
            diverged=metrics.diverged(r.error, y, WINDOW),
        )

    return jax.vmap(one)(mu_n)


sweep = jax.tree_util.tree_map(np.asarray, id_sweep(x, y, jnp.asarray(MU_N_GRID)))
floor = metrics.wiener_bound(
    np.asarray(x), np.asarray(y), N_TAPS, window=WINDOW
)  # best fixed 150-tap FIR
print(
    f"Wiener floor (least-squares {N_TAPS}-tap FIR on the final window): "
    + ", ".join(
        f"{p} {floor.rms_error_pct[j]:.3g} % ({floor.db_reduction[j]:.1f} dB)"
        for j, p in enumerate(PATHS)
    )
)
print(f"\n{'mu_n':>7s} {'raw mu':>9s} | " + " | ".join(f"{p:^40s}" for p in PATHS))
print(
    f"{'':7s} {'':9s} | "
    + " | ".join(
        f"{'running %':>9s} {'frozen %':>9s} {'dB':>6s} {'t_conv s':>8s} {'div':>4s}" for _ in PATHS
    )
)
for g, mu_n in enumerate(MU_N_GRID):
    cells = [
        f"{'— diverged —':^38s} yes"
        if sweep["diverged"][g, j]
        else f"{sweep['rms_pct'][g, j]:9.3g} {sweep['frozen_pct'][g, j]:9.3g} {sweep['db'][g, j]:6.1f} "
        f"{sweep['t_conv'][g, j]:8.1f}   no"
        for j in range(2)
    ]
    print(f"{mu_n:7.3g} {sweep['mu'][g, 0]:9.3g} | " + " | ".join(cells))

# %% [markdown]
# ### Learning curves
#
# Error power relative to the response power, in dB (mean squares over blocks of ≥ 0.25 s), so the
# curve is the error-power *reduction* upside down. −10 dB is "acceptable", −20 dB "excellent"
# in the thesis' words (§5.2.3). The dotted line is the Wiener floor, the best any *fixed*
# 150-tap FIR can do on the final window. Small μ_n converge slowly but settle low; large μ_n
# converge fast and level off higher (misadjustment) — or diverge (the curve ends in ✕ where
# the error power passes +10 dB).
#
# The sprung path levels off near its floor at a far higher error than the unsprung one: its
# lightly damped body mode (5 Hz) rings longer than 150 taps = 0.15 s (see the impulse
# responses below), so no 150-tap FIR can represent it — with `N_TAPS = 500` the sprung error
# drops below 1 % (the thesis' Table 3 figure) even in a 20 s run. The *running*
# LMS error can dip below the fixed floor there: with a too-short filter, fast adaptation
# tracks the part it cannot represent; the frozen error never can.


# %%
def block_power(a, block):
    """Mean square over consecutive blocks of ``block`` samples along the time axis (-2 for
    ``(..., n, 2)``): ``(..., n // block, 2)``."""
    a = np.asarray(a)
    nb = a.shape[-2] // block
    a = a[..., : nb * block, :]
    return np.mean(a.reshape(a.shape[:-2] + (nb, block, a.shape[-1])) ** 2, axis=-2)


BLOCK = int(FS * max(0.25, ID_DURATION_S / 240))  # >= 0.25 s blocks, ~240 points per curve
p_y = block_power(y, BLOCK)  # (n_blocks, 2) G^2
p_e = block_power(sweep["error"], BLOCK)  # (n_mu, n_blocks, 2)
t_blk = (np.arange(p_y.shape[0]) + 0.5) * BLOCK / FS
colors = plt.cm.viridis(np.linspace(0, 0.9, len(MU_N_GRID)))
fig, axes = plt.subplots(1, 2, figsize=(12, 4.5), sharey=True)
for j, (ax, p) in enumerate(zip(axes, PATHS)):
    for g, mu_n in enumerate(MU_N_GRID):
        with np.errstate(over="ignore", invalid="ignore"):
            rel_db = 10 * np.log10(p_e[g, :, j] / p_y[:, j])
        label = f"μ_n = {mu_n:g}" + (" (diverged)" if sweep["diverged"][g, j] else "")
        gone = np.flatnonzero(~(rel_db < 10))  # blown up (or non-finite): stop the curve there
        end = gone[0] if gone.size else len(rel_db)
        ax.plot(t_blk[:end], rel_db[:end], color=colors[g], label=label)
        if gone.size:
            ax.plot(t_blk[end], 10, "x", color=colors[g], ms=10, mew=2)
    for level, txt in ((-10, "acceptable"), (-20, "excellent")):
        ax.axhline(level, color="grey", lw=0.8, ls="--")
        ax.text(t_blk[-1], level + 1, txt, ha="right", fontsize=8, color="grey")
    ax.axhline(-floor.db_reduction[j], color="k", ls=":", label=f"Wiener floor ({N_TAPS} taps)")
    ax.set_title(f"{p}: identification error power")
    ax.set_xlabel("time [s]")
axes[0].set_ylabel("error power / response power [dB]")
axes[0].set_ylim(min(-60.0, -floor.db_reduction.max() - 15), 15)
axes[1].legend(fontsize=8, ncol=2)
fig.tight_layout()
plt.show()

# %% [markdown]
# ## 3 · Identified vs true
#
# The step to keep is the one whose *frozen* model comes closest to the Wiener floor on its
# worse path (the ratio frozen / floor), among those that did not diverge — the running error
# would favour large steps that merely track. Its FIR weights are the model's impulse
# response truncated to 150 taps (0.15 s): where the true response has not died out by then
# (the lightly damped sprung mode at 5 Hz rings for longer), the FIR cannot follow it, which
# is what limits the sprung model at low frequency.

# %%
ok = ~sweep["diverged"].any(axis=1) & np.isfinite(sweep["rms_pct"]).all(axis=1)
ratio_to_floor = sweep["frozen_pct"] / floor.rms_error_pct  # (n_mu, 2), >= 1 by construction
best = int(np.argmin(np.where(ok, ratio_to_floor.max(axis=1), np.inf)))
w_best = sweep["weights"][best]  # (2, L) identified FIRs [G per (m/s)]
n_show = 3 * N_TAPS
h_true = np.asarray(plant.impulse_response(dss, n_show))  # (n, 2) of the Tustin model
tail = np.sum(h_true[N_TAPS:] ** 2, axis=0) / np.sum(h_true**2, axis=0)
print(
    f"kept mu_n = {MU_N_GRID[best]:g} (frozen / floor: "
    + ", ".join(f"{p} {ratio_to_floor[best, j]:.2f}" for j, p in enumerate(PATHS))
    + ")"
)
print(
    f"impulse-response energy beyond {N_TAPS} taps: "
    + ", ".join(f"{p} {100 * tail[j]:.2g} %" for j, p in enumerate(PATHS))
)
fig, axes = plt.subplots(1, 2, figsize=(12, 4))
t_ms = np.arange(n_show) / FS * 1e3
for j, (ax, p) in enumerate(zip(axes, PATHS)):
    ax.plot(t_ms, h_true[:, j], "k", lw=1.2, label="true (Tustin model)")
    ax.plot(t_ms[:N_TAPS], w_best[j], "C1--", lw=1.2, label=f"LMS, μ_n = {MU_N_GRID[best]:g}")
    ax.axvline(N_TAPS / FS * 1e3, color="grey", lw=0.8)
    ax.set_title(f"{p} impulse response")
    ax.set_xlabel("time [ms]")
    ax.set_ylabel("response [G per (m/s) per sample]")
    ax.legend(fontsize=8)
fig.tight_layout()
plt.show()

# %%
f_lin = np.linspace(0.5, 0.45 * FS, len(f_hz) if FAST else 1500)  # fast: the FRF's compiled shapes of above
H_true = np.asarray(plant.frequency_response(dss, jnp.asarray(f_lin)))
H_fir = metrics.fir_frequency_response(w_best, f_lin, FS)  # (n_f, 2)
fig, axes = plt.subplots(2, 2, figsize=(12, 6), sharex=True)
for j, p in enumerate(PATHS):
    axes[0, j].semilogx(f_lin, 20 * np.log10(np.abs(H_true[:, j])), "k", label="true")
    axes[0, j].semilogx(f_lin, 20 * np.log10(np.abs(H_fir[:, j])), "C1--", label="identified FIR")
    axes[0, j].semilogx(
        f_lin, 20 * np.log10(np.abs(H_fir[:, j] - H_true[:, j])), "C3", lw=0.8, label="|difference|"
    )
    axes[0, j].set_ylabel("|H| [dB re 1 G/(m/s)]")
    axes[0, j].set_title(f"{p}: identified vs true FRF")
    axes[0, j].legend(fontsize=8)
    axes[1, j].semilogx(f_lin, np.degrees(np.angle(H_true[:, j])), "k")
    excited = f_lin <= 1.5 * EXCITATION["filters"][0]["cutoff_hz"]  # beyond, the FIR phase is noise
    axes[1, j].semilogx(f_lin[excited], np.degrees(np.angle(H_fir[excited, j])), "C1--")
    axes[1, j].set_ylabel("phase [deg]")
    axes[1, j].set_xlabel("frequency [Hz]")
    axes[0, j].axvspan(EXCITATION["filters"][0]["cutoff_hz"], f_lin[-1], color="grey", alpha=0.1)
fig.tight_layout()
plt.show()
band = (f_lin > 2) & (f_lin < 60)
err_db = 20 * np.log10(np.abs(H_fir[band] - H_true[band]) / np.abs(H_true[band]))
print(
    "relative FRF error over 2-60 Hz (the excited band): "
    + ", ".join(
        f"{p} median {np.median(err_db[:, j]):.1f} dB, worst {err_db[:, j].max():.1f} dB"
        for j, p in enumerate(PATHS)
    )
)

# %% [markdown]
# ## What to take away
#
# * μ_n, not μ, is the setting that transfers: the same μ_n means the same convergence on any
#   excitation amplitude. The sweep engine (`qcar sweep`, notebook 03) and the rig runner
#   (`qcar rig`) both take μ_n and derive μ from the powers they measure.
# * Above the excited band (grey, > 60 Hz) the models are poorly determined — harmless as long
#   as the desired response of notebook 02 has no energy there.
# * Next: `02_fxlms_convergence.ipynb` uses these models to invert the plant.
