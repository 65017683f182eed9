"""Differentiable tuning: scalar metrics of LMS / FxLMS runs, their gradients, and a
multi-start Adam optimiser that rejects diverging steps. (``qcar tune`` is in
:mod:`qcar_jax.tune.command`.)

Everything here is a pure JAX function of a *hyperparameter dict* and fixed signals, so
``jax.grad`` goes through the adaptation scans of :mod:`qcar_jax.lms` and
:mod:`qcar_jax.fxlms` (their ``init``/``run`` pieces, state in → state out):

* identification (LMS, both paths): ``{"log_mu_n": (2,), "leakage": ()}`` — raw step
  μ_i = exp(log_mu_n,i) / (n_taps · P_x) (the NLMS step itself when ``normalized``);
* control (FxLMS): ``{"log_mu_n": (2,), "leakage": (), "reference": (2,) [w_sprung,
  w_unsprung], "log_power_floor": ()}`` (the last only with power normalisation) —
  μ_i = exp(log_mu_n,i) / (n_taps · P_f,i), P_f,i = mean square of f_i = P̂_i ∗ r, so the
  gradient w.r.t. the reference weights includes their effect on P_f;
* plant parameters: :func:`chain_metric` takes the five log-parameters of
  :class:`~qcar_jax.plant.QuarterCarParams` and runs simulate → LMS identification → FxLMS
  control on that plant (gradient through ``plant.simulate`` and both scans).

Metrics (per path, unit-free, then averaged over paths with weights and over seeds):

* ``"final_window"``: mean e² over the last ``window`` samples / mean d² there;
* ``"time_weighted"``: Σ_k w_k e_k² / Σ_k w_k d_k² with the ramp w_k = (k+1)/n, which
  rewards fast convergence as well as a low final error.

``db=True`` returns 10·log10 of the (seed-mean, path-weighted) ratio.

Long runs: ``chunk=C`` runs the scan as an outer ``lax.scan`` over blocks of C samples
whose body is ``jax.checkpoint``-ed, so reverse mode keeps one state per block plus one
block of per-sample residuals (memory O(n/C + C) instead of O(n)); results are identical.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from qcar_jax import checks, fxlms, lms, plant
from qcar_jax.spec import stepsize

METRICS = ("final_window", "time_weighted")

__all__ = [
    "METRICS",
    "OptimResult",
    "chain_metric",
    "chunked_run",
    "combine",
    "control_metric",
    "control_run",
    "error_power_ratio",
    "exponential_decay_schedule",
    "id_metric",
    "id_run",
    "multistart_adam",
]


# --------------------------------------------------------------------------- checkpointed scans
def chunked_run(run_block: Callable, state, xs, chunk: int | None = None):
    """``run_block(state, xs) -> (state, ys)`` over the leading axis of ``xs``, in blocks.

    ``chunk=None`` (or ≥ n): one call. Otherwise an outer ``lax.scan`` over ``n // chunk``
    blocks with a ``jax.checkpoint``-ed body, then the remainder block; the result equals
    the one-call result (``run_block`` must carry all its state in ``state``).
    """
    n = jax.tree.leaves(xs)[0].shape[0]
    if chunk is None or int(chunk) >= n:
        return run_block(state, xs)
    chunk = int(chunk)
    if chunk < 1:
        raise ValueError(f"chunk must be an integer >= 1 or None, got {chunk!r}")
    n_full = n // chunk
    m = n_full * chunk
    body = jax.checkpoint(run_block)
    head = jax.tree.map(lambda a: a[:m].reshape((n_full, chunk) + a.shape[1:]), xs)
    state, ys = jax.lax.scan(body, state, head)
    ys = jax.tree.map(lambda a: a.reshape((m,) + a.shape[2:]), ys)
    if m < n:
        state, yt = body(state, jax.tree.map(lambda a: a[m:], xs))
        ys = jax.tree.map(lambda a, b: jnp.concatenate([a, b], axis=0), ys, yt)
    return state, ys


# --------------------------------------------------------------------------- metrics
def error_power_ratio(error, desired, metric: str = "final_window", window: int = 10000):
    """Unit-free error power per path: ``error``/``desired`` ``(n, 2)`` → ``(2,)``.

    ``"final_window"``: mean(e²)/mean(d²) over the last ``window`` samples (all when longer
    than n). ``"time_weighted"``: Σ w_k e_k² / Σ w_k d_k², w_k = (k+1)/n.
    """
    if metric not in METRICS:
        raise ValueError(f"metric must be one of {METRICS}, got {metric!r}")
    n = error.shape[0]
    if metric == "final_window":
        w = n if window is None else max(1, min(int(window), n))
        e, d = error[n - w :], desired[n - w :]
        return jnp.mean(e**2, axis=0) / jnp.mean(d**2, axis=0)
    ramp = (jnp.arange(n, dtype=error.dtype) + 1.0) / n
    return (ramp @ error**2) / (ramp @ desired**2)


def combine(ratios, path_weights=(0.5, 0.5), db: bool = True):
    """``ratios (n_seeds, 2)`` → scalar: mean over seeds, weighted sum over paths, dB if ``db``."""
    w = jnp.asarray(path_weights, ratios.dtype)
    value = jnp.mean(ratios, axis=0) @ w
    return 10.0 * jnp.log10(value) if db else value


def _seeds(a, ndim):
    """Add a leading seed axis when ``a`` has ``ndim`` dimensions (one seed)."""
    a = jnp.asarray(a)
    return a[None] if a.ndim == ndim else a


# --------------------------------------------------------------------------- identification
def id_run(hyper, x, y, n_taps: int, *, normalized: bool = False, eps: float = 1e-6, chunk: int | None = None,
           mu_schedule: Callable | None = None):
    """LMS identification of both paths as a differentiable function of ``hyper``.

    Args:
      hyper: ``{"log_mu_n": (2,), "leakage": ()}`` (leakage optional, default 0).
      x: ``(n,)`` excitation [m/s]. y: ``(n, 2)`` measured accelerations [G].
      n_taps: FIR length (static). normalized/eps: NLMS. chunk: checkpoint block (samples).
      mu_schedule: optional ``k -> multiplier`` of μ at sample k (static callable).

    Returns ``(weights (2, n_taps), error (n, 2))``.
    """
    n_taps = checks.check_n_taps(n_taps)
    dtype = checks.float_dtype(x, y, hyper["log_mu_n"])
    x = jnp.asarray(x, dtype)
    y = jnp.asarray(y, dtype)
    mu_n = jnp.exp(jnp.asarray(hyper["log_mu_n"], dtype))
    mu = stepsize.raw_step(mu_n, n_taps, jnp.mean(x**2), nlms=normalized)
    leak = jnp.asarray(hyper.get("leakage", 0.0), dtype)

    mult = None if mu_schedule is None else jnp.asarray(mu_schedule(jnp.arange(x.shape[0])), dtype) * jnp.ones_like(x)

    def one(d, m):
        params = lms.make_params(m, n_taps, normalized=normalized, eps=eps, leakage=leak, dtype=dtype)
        state = lms.init(n_taps, dtype)
        if mult is None:
            final, out = chunked_run(lambda s, xd: lms.run(s, xd[0], xd[1], params), state, (x, d), chunk)
        else:  # μ_k = μ · schedule(k), the same per-sample step as the sweep's scheduled identification

            def block(s, inp):
                return jax.lax.scan(lambda s_, z: lms.step(s_, (z[0], z[1]), params._replace(mu=params.mu * z[2])), s, inp)

            final, out = chunked_run(block, state, (x, d, mult), chunk)
        return final.weights, out.error

    w, e = jax.vmap(one, in_axes=(1, 0), out_axes=(0, 1))(y, mu)
    return w, e


def id_metric(hyper, x, y, n_taps: int, *, metric: str = "final_window", window: int = 10000,
              path_weights=(0.5, 0.5), db: bool = True, normalized: bool = False, eps: float = 1e-6,
              chunk: int | None = None, mu_schedule: Callable | None = None):
    """Seed-averaged identification metric. ``x`` ``(n,)`` or ``(n_seeds, n)``, ``y``
    ``(n, 2)`` or ``(n_seeds, n, 2)``; see the module docstring."""
    xs, ys = _seeds(x, 1), _seeds(y, 2)

    def one(xk, yk):
        _, e = id_run(hyper, xk, yk, n_taps, normalized=normalized, eps=eps, chunk=chunk, mu_schedule=mu_schedule)
        return error_power_ratio(e, yk.astype(e.dtype), metric, window)

    return combine(jax.vmap(one)(xs, ys), path_weights, db)


# --------------------------------------------------------------------------- control
def exponential_decay_schedule(fs: float, decay_rate: float, transition_s: float, transition_begin_s: float = 0.0,
                               staircase: bool = False, end_value_ratio: float | None = None):
    """``k -> multiplier`` of the rig schema's ``exponential_decay`` μ schedule (jnp; see
    :func:`qcar_jax.spec.rig_settings.mu_schedule_factor`, which is the numpy twin)."""

    def fn(k):
        t = k / fs
        x = jnp.maximum(t - transition_begin_s, 0.0) / transition_s
        if staircase:
            x = jnp.floor(x)
        f = decay_rate**x
        if end_value_ratio is not None:
            f = jnp.maximum(f, end_value_ratio) if decay_rate < 1 else jnp.minimum(f, end_value_ratio)
        return f

    return fn


def control_run(hyper, desired, dss: plant.StateSpace, models, *, n_taps: int, delay: int, fs: float,
                variant: str = "fxlms", power_cutoff_hz: float = 0.3, power_order: int = 2,
                drive_limit=None, dac_delay: int = 0, mu_schedule: Callable | None = None,
                chunk: int | None = None, w0=None):
    """FxLMS control as a differentiable function of ``hyper``.

    Args:
      hyper: ``{"log_mu_n": (2,), "leakage": (), "reference": (2,), "log_power_floor": ()}``;
        ``leakage`` defaults to 0, ``reference`` to [0, 1] (unsprung), and power
        normalisation is on exactly when ``log_power_floor`` is present (floor in G²).
      desired: ``(n, 2)`` [G]. dss: discrete plant (the rig). models: ``(2, L_id)``.
      n_taps, delay, fs, variant, dac_delay, mu_schedule: static, as :func:`qcar_jax.fxlms.control`.
      chunk: checkpoint block length in samples (None: no checkpointing).
      w0: the initial controller ``(n_taps,)`` FxLMS adapts from (``control.init``; None:
        zeros) — a constant of the run (no gradient flows into it).

    Returns ``(error (n, 2), desired_delayed (n, 2), drive (n,), filtered_reference_power (2,))``.
    """
    dtype = checks.float_dtype(desired, models, hyper["log_mu_n"])
    ref = jnp.asarray(hyper.get("reference", jnp.array([0.0, 1.0])), dtype)
    pn = None
    if "log_power_floor" in hyper:
        pn = {"floor": jnp.exp(jnp.asarray(hyper["log_power_floor"], dtype)), "cutoff_hz": power_cutoff_hz,
              "order": power_order}
    s = fxlms.setup(desired, dss, models, n_taps, delay, mu_normalized=jnp.exp(jnp.asarray(hyper["log_mu_n"], dtype)),
                    reference=ref, leakage=hyper.get("leakage", 0.0), power_normalization=pn, drive_limit=drive_limit,
                    dac_delay=dac_delay, variant=variant, fs=fs, dtype=dtype,
                    w0=None if w0 is None else jax.lax.stop_gradient(jnp.asarray(w0, dtype)))
    _, out = chunked_run(lambda st, inp: fxlms.run(st, inp, s.params, variant=variant, mu_schedule=mu_schedule),
                         s.state, s.inputs, chunk)
    return out.error, s.inputs.desired_delayed, out.drive, s.filtered_reference_power


def control_metric(hyper, desired, dss, models, *, n_taps: int, delay: int, fs: float, metric: str = "final_window",
                   window: int = 10000, path_weights=(0.5, 0.5), db: bool = True, w0=None, **kw):
    """Seed-averaged control metric. ``desired`` ``(n, 2)`` or ``(n_seeds, n, 2)``; ``models``
    ``(2, L)`` (shared) or ``(n_seeds, 2, L)``; ``w0`` None (zeros), ``(n_taps,)`` (shared) or
    ``(n_seeds, n_taps)`` initial controllers; ``kw`` as :func:`control_run`."""
    ds = _seeds(desired, 2)
    ms = jnp.asarray(models)
    in_m = None if ms.ndim == 2 else 0
    if w0 is None:
        def one(d, m):
            e, d_del, _, _ = control_run(hyper, d, dss, m, n_taps=n_taps, delay=delay, fs=fs, **kw)
            return error_power_ratio(e, d_del, metric, window)

        return combine(jax.vmap(one, in_axes=(0, in_m))(ds, ms), path_weights, db)
    ws = jnp.asarray(w0)

    def one_w(d, m, w):
        e, d_del, _, _ = control_run(hyper, d, dss, m, n_taps=n_taps, delay=delay, fs=fs, w0=w, **kw)
        return error_power_ratio(e, d_del, metric, window)

    return combine(jax.vmap(one_w, in_axes=(0, in_m, None if ws.ndim == 1 else 0))(ds, ms, ws), path_weights, db)


def chain_metric(log_params, id_hyper, control_hyper, x_id, desired, *, fs: float, method: str = "tustin",
                 id_taps: int, n_taps: int, delay: int, id_noise=None, id_normalized: bool = False,
                 metric: str = "final_window", window: int = 10000, path_weights=(0.5, 0.5), db: bool = True,
                 chunk: int | None = None, **kw):
    """Control metric as a function of the plant: ``log_params (5,)`` = log [m_s, m_u, k_s,
    k_u, c_s] (SI). The plant identified (``x_id`` ``(n_id,)`` or ``(n_seeds, n_id)`` through
    ``plant.simulate``, plus ``id_noise`` of the same shape as the outputs, by LMS with
    ``id_hyper``) and then controlled (FxLMS with ``control_hyper`` on ``desired``) is the
    plant with these parameters. Gradient flows through simulate and both scans."""
    p = jnp.exp(log_params)
    qc = plant.QuarterCarParams(p[0], p[1], p[2], p[3], p[4])
    dss = plant.discretize(plant.continuous_ss(qc), fs, method)
    xs, ds = _seeds(x_id, 1), _seeds(desired, 2)
    noise = jnp.zeros(xs.shape + (2,), xs.dtype) if id_noise is None else _seeds(id_noise, 2)

    def one(x, d, nz):
        y = plant.simulate(dss, x) + nz
        models, _ = id_run(id_hyper, x, y, id_taps, normalized=id_normalized, chunk=chunk)
        e, d_del, _, _ = control_run(control_hyper, d, dss, models, n_taps=n_taps, delay=delay, fs=fs,
                                     chunk=chunk, **kw)
        return error_power_ratio(e, d_del, metric, window)

    return combine(jax.vmap(one)(xs, ds, noise), path_weights, db)


# --------------------------------------------------------------------------- optimiser
class OptimResult(NamedTuple):
    """Outcome of :func:`multistart_adam` for ``K`` starts and ``P`` parameters.

    theta ``(K, P)`` best point per start (lowest loss among its accepted points); loss
    ``(K,)`` its loss; history ``(iterations + 1, K)`` loss of the current accepted point
    after each iteration (entry 0: the start); accepted ``(iterations, K)`` bool;
    learning_rate ``(K,)`` final step sizes; start_loss ``(K,)``.
    """

    theta: np.ndarray
    loss: np.ndarray
    history: np.ndarray
    accepted: np.ndarray
    learning_rate: np.ndarray
    start_loss: np.ndarray


def multistart_adam(loss_fn: Callable, theta0, *, args=(), iterations: int = 40, learning_rate: float = 0.1,
                    explode: float = 3.0, diverged_above: float | None = 0.0, lr_decay: float = 0.5,
                    min_learning_rate: float = 1e-4, callback: Callable | None = None) -> OptimResult:
    """Minimise ``loss_fn(theta (P,), *args) -> scalar`` from ``K`` starts ``theta0 (K, P)`` at once.

    ``args`` (e.g. the signals) are passed to the jitted function as arguments, shared by all
    starts — not closed over, which would bake them into the compiled code as constants.

    Adam (``optax.scale_by_adam``) per start, the value and gradient of all starts in one
    ``vmap``-ed, jitted call per iteration. A proposed step is **rejected** — the start keeps
    its point, its Adam moments and its gradient, and its learning rate is multiplied by
    ``lr_decay`` — when its loss or gradient is non-finite, when the loss rises by more than
    ``explode`` (same units as the loss: dB for a dB metric), or when it crosses
    ``diverged_above`` (0 dB: error power above the desired power) from below. A start whose
    learning rate falls below ``min_learning_rate`` stops. ``callback(it, loss (K,),
    accepted (K,))`` is called after every iteration.
    """
    import optax

    theta = jnp.asarray(theta0)
    if theta.ndim != 2:
        raise ValueError(f"theta0 must have shape (n_starts, n_params), got {theta.shape}")
    if int(iterations) < 0:
        raise ValueError(f"iterations must be >= 0, got {iterations!r}")
    if not (learning_rate > 0 and 0 < lr_decay < 1):
        raise ValueError(f"need learning_rate > 0 and 0 < lr_decay < 1, got {learning_rate!r}, {lr_decay!r}")
    adam = optax.scale_by_adam()
    args = tuple(args)
    vg_all = jax.jit(jax.vmap(jax.value_and_grad(loss_fn), in_axes=(0,) + (None,) * len(args)))

    def vg(th):
        return vg_all(th, *args)

    @jax.jit
    def propose(theta, state, grad, lr):
        upd, new_state = jax.vmap(adam.update)(grad, state)
        return theta - lr[:, None] * upd, new_state

    @jax.jit
    def select(ok, new, old):
        return jax.tree.map(lambda a, b: jnp.where(ok.reshape(ok.shape + (1,) * (a.ndim - 1)), a, b), new, old)

    state = jax.vmap(adam.init)(theta)
    loss, grad = vg(theta)
    start_loss = np.asarray(loss)
    lr = jnp.full((theta.shape[0],), learning_rate, theta.dtype)
    history = [np.asarray(loss)]
    accepted_all = []
    best_theta, best_loss = np.asarray(theta).copy(), np.asarray(loss).copy()
    hi = math.inf if diverged_above is None else diverged_above
    for it in range(int(iterations)):
        active = np.asarray(lr) >= min_learning_rate
        if not active.any():
            history.append(np.asarray(loss))
            accepted_all.append(np.zeros(theta.shape[0], bool))
            continue
        prop, new_state = propose(theta, state, grad, lr)
        lp, gp = vg(prop)
        lp_np, l_np = np.asarray(lp), np.asarray(loss)
        ok = (
            active
            & np.isfinite(lp_np)
            & np.all(np.isfinite(np.asarray(gp)), axis=1)
            & (lp_np <= l_np + explode)
            & ~((lp_np > hi) & (l_np <= hi))
        )
        okj = jnp.asarray(ok)
        theta, state, loss, grad = select(okj, (prop, new_state, lp, gp), (theta, state, loss, grad))
        lr = jnp.where(okj | ~jnp.asarray(active), lr, lr * lr_decay)
        history.append(np.asarray(loss))
        accepted_all.append(ok)
        better = ok & (lp_np < best_loss)
        best_theta[better] = np.asarray(prop)[better]
        best_loss[better] = lp_np[better]
        if callback is not None:
            callback(it + 1, np.asarray(loss), ok)
    return OptimResult(
        theta=best_theta,
        loss=best_loss,
        history=np.stack(history),
        accepted=np.stack(accepted_all) if accepted_all else np.zeros((0, theta.shape[0]), bool),
        learning_rate=np.asarray(lr),
        start_loss=start_loss,
    )

