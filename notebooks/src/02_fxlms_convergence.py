# %% [markdown]
# # 02 · FxLMS adaptive inverse control: how it converges
#
# The controller is one FIR filter W (N taps) that turns the desired *unsprung* acceleration
# into the rig's drive (road velocity). It adapts by Filtered-X LMS (eqs 22–23): both measured
# accelerations pull on the same W, each through its identified plant model P̂_i, and the error
# is the measured response minus the desired response **delayed by Δ samples** (the delay lets
# a causal FIR approximate the non-causal inverse of the plant).
#
# This notebook varies, one at a time around a thesis-like base (N = 350, Δ = 115, §5.3.3):
#
# * the unit-free step size μ_n, the delay Δ and the filter length N — **all in one vmapped
#   scan** (`jax.vmap` over μ, Δ, the number of active taps and the reference mixing weight);
# * the reference signal: the desired unsprung response (the thesis), the sprung one (its
#   ch. 7 recommendation), or a mix.
#
# and shows the error power in dB, the distance to the Wiener bound (the best *fixed* FIR of
# that length and delay), the controller ∗ plant frequency response (ideally 0 dB and zero
# phase after removing the delay, Fig 5-23), and desired vs actual.
#
# `QCAR_FAST=1` shortens every run (20 s of control instead of 300 s, as long as the identification
# record, so both share their compiled shapes) and the filters (base N = 250, Δ up to 200) so the
# notebook runs in seconds; converged numbers need the full length.

# %% tags=["parameters"]
import os

FAST = os.environ.get("QCAR_FAST", "0").strip().lower() not in ("", "0", "false", "no")

FS = 1000.0  # Hz
SEED = 0
# identification (notebook 01): models of both paths
ID_EXCITATION = {"filters": [{"order": 4, "cutoff_hz": 60.0}], "rms": 0.05}  # road velocity, m/s
ID_DURATION_S = 20.0 if FAST else 120.0
ID_TAPS = 150
ID_MU_N = 0.6
# the desired response (§5.3.2): shaped noise through the *continuous* model (exact ZOH sampling)
DESIRED_FILTERS = [{"order": 4, "cutoff_hz": 50.0}]
DESIRED_UNSPRUNG_RMS_G = 0.003  # ~1e-2 G peaks, as Fig 5-16
CONTROL_DURATION_S = 20.0 if FAST else 300.0  # fast: = ID_DURATION_S (the same signal shapes)
# the base configuration, and what is varied around it
N_TAPS = 250 if FAST else 350  # controller length N
DELAY = 115  # samples
MU_N = 0.1  # unit-free step of the unsprung path: mu_u = MU_N / (N * P_f,unsprung)
MU_RATIO_SPRUNG_RAW = 2.0  # raw mu_sprung / mu_unsprung (the thesis used 2.6e-8 / 1.3e-8)
MU_N_GRID = [0.03, 0.1, 0.3] if FAST else [0.01, 0.03, 0.1, 0.2, 0.4]
DELAY_GRID = [30, 115, 200] if FAST else [15, 60, 115, 200, 300]
TAPS_GRID = [150, 250] if FAST else [150, 250, 350, 500]
REFERENCES = {
    "unsprung": [0.0, 1.0],
    "sprung": [1.0, 0.0],
    "mix 0.5:1": [0.5, 1.0],
}  # [w_sprung, w_unsprung]
VARIANT = "fxlms"  # fxlms (the thesis) | modified | prewhitened
WINDOW = 5000 if FAST else 10000  # converged section [samples]

# %%
import jax
import jax.numpy as jnp
import matplotlib.pyplot as plt
import numpy as np

from qcar_jax import fxlms, lms, metrics, plant, signals
from qcar_jax.common import plant_numpy
from qcar_jax.spec import stepsize

jax.config.update("jax_enable_x64", True)
plt.rcParams.update({"figure.figsize": (10, 4), "axes.grid": True, "grid.alpha": 0.3})
PATHS = ("sprung", "unsprung")
print(f"jax {jax.__version__} on {jax.devices()[0].platform}; fast mode: {FAST}")

# %% [markdown]
# ## Plant, models, desired response
#
# The controller's world is the Tustin model; the desired response comes from the exact
# (ZOH) sampling of the continuous model, so — as in the thesis — the controller meets a small
# model mismatch by construction. The models are identified by LMS as in notebook 01.

# %%
css = plant.continuous_ss(plant.QuarterCarParams.thesis())
dss = plant.discretize(css, FS, "tustin")
zss = plant.discretize(css, FS, "zoh")
k_id, k_des = jax.random.split(jax.random.PRNGKey(SEED))

n_id = round(ID_DURATION_S * FS)
x = signals.band_limited_noise(
    k_id, n_id, ID_EXCITATION["filters"], ID_EXCITATION["rms"], FS, dtype=jnp.float64
)
y = plant_numpy.simulate(dss.matrices, x)  # the numpy twin of plant.simulate (the same equations)
ident = lms.identify_plant(x, y, stepsize.raw_step(ID_MU_N, ID_TAPS, jnp.mean(x**2)), ID_TAPS)
models = np.asarray(ident.weights)  # (2, ID_TAPS) [sprung, unsprung], G per (m/s)
id_rms = np.asarray(metrics.rms_error_pct(ident.error, y, WINDOW))
print(
    "identification RMS error: " + ", ".join(f"{p} {id_rms[j]:.2f} %" for j, p in enumerate(PATHS))
)

n = round(CONTROL_DURATION_S * FS)
u_des = signals.band_limited_noise(k_des, n, DESIRED_FILTERS, 1.0, FS, dtype=jnp.float64)
desired = plant_numpy.simulate(zss.matrices, u_des)  # (n, 2) [G], numpy
desired *= DESIRED_UNSPRUNG_RMS_G / np.sqrt(np.mean(desired[:, 1] ** 2))  # (n, 2) [G]
print(
    "desired rms: "
    + ", ".join(
        f"{p} {1e3 * np.sqrt(np.mean(desired[:, j] ** 2)):.2f} mG" for j, p in enumerate(PATHS)
    )
)

# %% [markdown]
# ## The configurations
#
# Each row varies one setting from the base. Step sizes are given unit-free: for path i,
# μ_i = μ_n,i / (N · P_f,i), P_f,i the mean square of the filtered reference P̂_i ∗ r. The raw
# sprung step is tied to the unsprung one by the thesis' ratio (μ_z = 2 μ_u), so the sprung μ_n
# is much smaller — its filtered reference carries far less power.


# %%
def filtered_power(w):
    """P_f,i = mean((P̂_i ∗ r)^2) ``(2,)`` for the reference r = desired @ w."""
    r = desired @ np.asarray(w, float)
    return np.array([np.mean(np.convolve(r, models[i])[:n] ** 2) for i in range(2)])


base = dict(mu_n=MU_N, delay=DELAY, n_taps=N_TAPS, ref="unsprung")
groups = {
    "step size μ_n": [dict(base, mu_n=m) for m in MU_N_GRID],
    "delay Δ": [dict(base, delay=d) for d in DELAY_GRID],
    "filter length N": [dict(base, n_taps=t) for t in TAPS_GRID],
    "reference": [dict(base, ref=r) for r in REFERENCES],
}
configs = []  # unique configurations, each run once
index = {}
for members in groups.values():
    for c in members:
        key = tuple(sorted(c.items()))
        if key not in index:
            index[key] = len(configs)
            configs.append(c)
for c in configs:
    pf = filtered_power(REFERENCES[c["ref"]])
    mu_u = c["mu_n"] / (c["n_taps"] * pf[1])
    c["mu"] = np.array([MU_RATIO_SPRUNG_RAW * mu_u, mu_u])  # raw [sprung, unsprung]
    c["mu_n_both"] = c["mu"] * c["n_taps"] * pf  # unit-free [sprung, unsprung]
    c["label"] = f"μ_n={c['mu_n']:g}, Δ={c['delay']}, N={c['n_taps']}, ref={c['ref']}"
    diff = [
        f"{name}={c[k]:g}" if not isinstance(c[k], str) else f"{name}={c[k]}"
        for k, name in (("mu_n", "μ_n"), ("delay", "Δ"), ("n_taps", "N"), ("ref", "ref"))
        if c[k] != base[k]
    ]
    c["short"] = ", ".join(diff) or "base"
N_MAX = max(c["n_taps"] for c in configs)
bad = [c["label"] for c in configs if c["delay"] >= c["n_taps"]]
assert not bad, f"the delay must be shorter than the filter: {bad}"
print(
    f"{len(configs)} configurations, one vmapped scan of {n} samples, {N_MAX} taps (shorter: masked)"
)
ratio_n = configs[0]["mu_n_both"][0] / configs[0]["mu_n_both"][1]
print(f"normalised sprung/unsprung step ratio (unsprung reference): {ratio_n:.3g}")

# %% [markdown]
# ## One vmapped run of every configuration
#
# `fxlms.control` runs one configuration as a `lax.scan`; `jax.vmap` runs all of them at once.
# Filter lengths differ, so every controller has `N_MAX` taps and `n_active` masks the taps
# beyond its own length (exactly an `n_active`-tap filter). Only what the plots need leaves the
# compiled function: block powers, the final weights, the metrics and the last 2 s.

# %%
# error power = mean square over blocks of >= 0.25 s (about 240 points per curve)
BLOCK = int(FS * max(0.25, CONTROL_DURATION_S / 240))
N_DETAIL = int(2 * FS)


def block_power(a):
    """``(n, 2)`` → ``(n // BLOCK, 2)`` mean squares over consecutive blocks (jnp)."""
    nb = a.shape[0] // BLOCK
    return jnp.mean(jnp.reshape(a[: nb * BLOCK] ** 2, (nb, BLOCK, a.shape[1])), axis=1)


@jax.jit
def run_all(desired, models, mu, delay, n_active, ref_w):
    def one(m, d, k, w):
        r = fxlms.control(
            desired, dss, models, N_MAX, d, m, reference=w, n_active=k, variant=VARIANT
        )
        d_del = r.error + r.response  # the delayed desired signal
        return dict(
            p_err=block_power(r.error),  # (n // BLOCK, 2) G^2
            p_des=block_power(d_del),
            weights=r.weights,
            detail_des=d_del[-N_DETAIL:],
            detail_resp=r.response[-N_DETAIL:],
            rms_pct=metrics.rms_error_pct(r.error, d_del, WINDOW),
            db=metrics.db_reduction(r.error, d_del, FS, WINDOW),
            t_conv=metrics.convergence_time_s(r.error, FS, final_window=WINDOW),
            diverged=metrics.diverged(r.error, d_del, WINDOW),
        )

    return jax.vmap(one)(mu, delay, n_active, ref_w)


out = run_all(
    jnp.asarray(desired),
    jnp.asarray(models),
    jnp.asarray(np.stack([c["mu"] for c in configs])),
    jnp.asarray([c["delay"] for c in configs]),
    jnp.asarray([c["n_taps"] for c in configs]),
    jnp.asarray(np.stack([REFERENCES[c["ref"]] for c in configs])),
)
out = jax.tree_util.tree_map(np.asarray, out)

# the Wiener bound of each configuration: the least-squares optimal fixed FIR of the same
# length and delay on the TRUE plant and the same data (per path, and the joint one eq 23 aims
# at, weighted by the raw steps). It depends on (N, delay, reference, mu ratio) only, not on mu_n.
floors = {}
for c in configs:
    key = (c["n_taps"], c["delay"], c["ref"], tuple(c["mu"] / c["mu"].max()))
    if key not in floors:
        floors[key] = metrics.wiener_control(
            desired,
            dss,
            c["n_taps"],
            c["delay"],
            window=WINDOW,
            reference=np.asarray(REFERENCES[c["ref"]]),
            path_weights=c["mu"],
        )
    wc = floors[key]
    c["wiener_pct"] = wc.per_path.rms_error_pct
    c["wiener_joint_pct"] = wc.joint.rms_error_pct
    c["wiener_weights"] = wc.joint.weights
print(
    f"{'configuration':44s} | {'RMS error % (sprung / unsprung)':31s} | {'Wiener floor %':15s} | {'dB':11s} | div"
)
for k, c in enumerate(configs):
    r, wf, db = out["rms_pct"][k], c["wiener_pct"], out["db"][k]
    got = f"{'— diverged —':^31s}" if out["diverged"][k].any() else f"{r[0]:14.3g} / {r[1]:<14.3g}"
    dbs = "" if out["diverged"][k].any() else f"{db[0]:4.1f} / {db[1]:<4.1f}"
    div = "yes" if out["diverged"][k].any() else "no"
    print(f"{c['label']:44s} | {got} | {wf[0]:6.3g} / {wf[1]:<6.3g} | {dbs:11s} | {div}")

# %% [markdown]
# ## Learning curves: error power in dB
#
# The error power (mean square over blocks of ≥ 0.25 s) in dB re 1 G², per path, for each group of
# configurations; the dashed black line is the delayed desired signal's power, so the gap
# between them is the error-power reduction (10 dB "acceptable", 20 dB "excellent", §5.2.3).
# What to look for: larger μ_n converges faster, and too large diverges; too short a delay
# leaves the inverse no room for the plant's phase lag; too few taps cannot hold the inverse.

# %%
t_env = (np.arange(out["p_err"].shape[1]) + 0.5) * BLOCK / FS
fig, axes = plt.subplots(len(groups), 2, figsize=(12, 3.2 * len(groups)), sharex=True)
for row, (gname, members) in enumerate(groups.items()):
    for j, p in enumerate(PATHS):
        ax = axes[row, j]
        colors = plt.cm.plasma(np.linspace(0, 0.85, len(members)))
        for c, col in zip(members, colors):
            k = index[tuple(sorted((kk, c[kk]) for kk in base))]
            val = {
                "step size μ_n": f"μ_n = {c['mu_n']:g}",
                "delay Δ": f"Δ = {c['delay']}",
                "filter length N": f"N = {c['n_taps']}",
                "reference": f"ref = {c['ref']}",
            }[gname]
            div = " (diverged)" if out["diverged"][k, j] else ""
            with np.errstate(divide="ignore", over="ignore", invalid="ignore"):
                ax.plot(t_env, 10 * np.log10(out["p_err"][k, :, j]), color=col, label=val + div)
        k0 = index[tuple(sorted(base.items()))]
        p_des_db = 10 * np.log10(out["p_des"][k0, :, j])
        ax.plot(t_env, p_des_db, "k--", lw=1, label="desired")
        ax.set_ylim(np.median(p_des_db) - 45, np.median(p_des_db) + 15)
        ax.set_ylabel("power [dB re 1 G²]")
        ax.set_title(f"{p} error — varying {gname}")
        ax.legend(fontsize=7, loc="lower right")
for ax in axes[-1]:
    ax.set_xlabel("time [s]")
fig.tight_layout()
plt.show()

# %% [markdown]
# ## Distance to the Wiener bound
#
# How far each run's final RMS error is above the floor of its own length and delay, in dB
# (20·log10 of the ratio; 0 dB = as good as the optimal fixed filter). The floor drops with
# more taps and a better-placed delay; the *distance* is what a better step size or a longer
# run can still win. (A running LMS error can dip just below the floor — it tracks — which
# shows as a small negative distance.)

# %%
ok = ~out["diverged"].any(axis=1)
wf = np.stack([c["wiener_pct"] for c in configs])  # (n_configs, 2) per-path floors [%]
with np.errstate(invalid="ignore", over="ignore"):
    dist_db = np.where(ok[:, None], 20 * np.log10(out["rms_pct"] / wf), np.nan)
xk = np.arange(len(configs))
fig, axes = plt.subplots(1, 2, figsize=(13, 4.5))
for j, p in enumerate(PATHS):
    axes[0].bar(xk + (j - 0.5) * 0.4, dist_db[:, j], 0.4, label=p)
    axes[1].semilogy(
        xk, np.where(ok, out["rms_pct"][:, j], np.nan), "os"[j], color=f"C{j}", label=f"{p}: FxLMS"
    )
    axes[1].semilogy(xk, wf[:, j], "x", color=f"C{j}", ms=9, label=f"{p}: Wiener floor")
for k in np.flatnonzero(~ok):
    for ax in axes:
        ax.text(
            k,
            0.5,
            "diverged",
            rotation=90,
            ha="center",
            va="center",
            transform=ax.get_xaxis_transform(),
            color="C3",
            fontsize=9,
        )
axes[0].axhline(0, color="k", lw=0.8)
axes[0].set_ylabel("RMS error above the Wiener floor [dB]")
axes[1].set_ylabel("final RMS error [%]")
for ax in axes:
    ax.set_xticks(xk, [c["short"] for c in configs], rotation=30, ha="right", fontsize=8)
    ax.legend(fontsize=8)
axes[0].set_title(
    f"distance to the Wiener bound (base: {configs[index[tuple(sorted(base.items()))]]['label']})",
    fontsize=9,
)
axes[1].set_title("achieved vs floor")
fig.tight_layout()
plt.show()

# %% [markdown]
# ## Controller ∗ plant
#
# If W inverts the plant, W(f)·P_unsprung(f) equals the pure delay e^{−j2πfΔ/fs}: after
# removing the delay, 0 dB and 0° over the band the desired signal occupies. The thesis shows
# this over 3–60 Hz in simulation (Fig 5-23). `metrics.inverse_quality` finds the widest band
# within ±1 dB. Shown: the best non-diverged unsprung-reference run, and the Wiener (joint)
# controller of the same length and delay.

# %%
cand = [k for k, c in enumerate(configs) if c["ref"] == "unsprung" and not out["diverged"][k].any()]
kb = (
    min(cand, key=lambda k: out["rms_pct"][k].max()) if cand else index[tuple(sorted(base.items()))]
)
cb = configs[kb]
iq = metrics.inverse_quality(
    out["weights"][kb][: cb["n_taps"]], dss, cb["delay"], FS, path="unsprung"
)
iq_w = metrics.inverse_quality(cb["wiener_weights"], dss, cb["delay"], FS, path="unsprung")
fig, axes = plt.subplots(2, 1, figsize=(10, 6), sharex=True)
for q, style, name in ((iq, "C0", f"FxLMS ({cb['label']})"), (iq_w, "k:", "Wiener controller")):
    axes[0].semilogx(
        q.freqs_hz,
        q.magnitude_db,
        style,
        label=f"{name}; ±1 dB band {q.band_hz[0]:.3g}–{q.band_hz[1]:.3g} Hz",
    )
    axes[1].semilogx(q.freqs_hz, q.phase_deg, style)
axes[0].axhspan(-1, 1, color="g", alpha=0.1)
axes[0].axvspan(DESIRED_FILTERS[0]["cutoff_hz"], q.freqs_hz[-1], color="grey", alpha=0.1)
axes[0].set_ylim(-30, 15)
axes[0].set_xlim(0.5, 200)
axes[0].set_ylabel("|W·P_unsprung| / delay [dB]")
axes[1].set_ylabel("phase after removing Δ [deg]")
axes[1].set_xlabel("frequency [Hz]")
axes[0].set_title("controller ∗ plant (unsprung path)")
axes[0].legend(fontsize=8)
fig.tight_layout()
plt.show()
print(
    f"FxLMS inverse band (±1 dB): {iq.band_hz[0]:.3g}–{iq.band_hz[1]:.3g} Hz, "
    f"max |phase| in band {iq.max_abs_phase_deg_in_band:.1f}°"
)

# %% [markdown]
# ## Unsprung vs sprung reference, and desired vs actual
#
# The thesis feeds the desired *unsprung* response to the controller and recommends trying the
# sprung one (ch. 7). With one controller for both paths the reference decides which path the
# inverse is shaped for: the sprung response carries little energy above the body mode, so a
# sprung reference gives the controller little to work with at the wheel-hop frequencies. The
# table and the last 2 s of each reference's run (desired, delayed, vs actual) show the trade.

# %%
refs = [index[tuple(sorted(dict(base, ref=r).items()))] for r in REFERENCES]
t_d = (n - N_DETAIL + np.arange(N_DETAIL)) / FS
fig, axes = plt.subplots(len(refs), 2, figsize=(12, 2.6 * len(refs)), sharex=True)
for row, k in enumerate(refs):
    for j, p in enumerate(PATHS):
        ax = axes[row, j]
        ax.plot(t_d, 1e3 * out["detail_des"][k, :, j], "k", lw=1, label="desired (delayed)")
        ax.plot(t_d, 1e3 * out["detail_resp"][k, :, j], "C1", lw=0.8, label="actual")
        ax.set_title(
            f"ref = {configs[k]['ref']}: {p}, RMS error {out['rms_pct'][k, j]:.3g} %", fontsize=9
        )
        ax.set_ylabel("acceleration [mG]")
axes[0, 0].legend(fontsize=8)
for ax in axes[-1]:
    ax.set_xlabel("time [s]")
fig.tight_layout()
plt.show()
for k in refs:
    c = configs[k]
    print(
        f"ref = {c['ref']:10s} RMS error "
        + ", ".join(
            f"{p} {out['rms_pct'][k, j]:.3g} % (floor {c['wiener_pct'][j]:.3g} %)"
            for j, p in enumerate(PATHS)
        )
        + (" — diverged" if out["diverged"][k].any() else "")
    )

# %% [markdown]
# ## What to take away
#
# * Tune μ_n first (it sets speed vs final error), then Δ and N against the Wiener floor: a run
#   far above its floor wants a different step or a longer run; a high floor wants more taps or
#   another delay.
# * Do this in bulk with `qcar sweep` (every combination, seeds, memory-bounded chunks) and look
#   at the results in `03_sweep_results.ipynb`, which also exports the chosen settings for
#   `qcar rig`.
