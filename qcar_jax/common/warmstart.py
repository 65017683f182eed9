"""Warm start of the adaptive controller: ``control.init: zeros | wiener | file``.

FxLMS (any variant) adapts from an initial controller W₀ ``(n_taps,)`` [m/s per G]:

* ``zeros`` — W₀ = 0 (the thesis' start);
* ``wiener`` — the least-squares FIR controller of the configured length N and delay Δ
  computed **before adaptation** from the **identified** models P̂_i and the desired record
  d: with the fixed controller the loop error is ``e_i = d_i,k−Δ − (P̂_i ∗ W ∗ r)_k``, so

      W₀ = argmin_W Σ_i c_i Σ_k (d_i,k−Δ − Wᵀ G_i,k)²,   g_i = P̂_i ∗ r,

  over the whole record (zeros before its start), ``G_i,k = [g_i,k … g_i,k−N+1]``. This is the
  quantity of the Wiener floor (:func:`qcar_jax.metrics.wiener_control`) with the models in
  place of the true plant: computed off-line from data already recorded (identification),
  it costs no rig time — the on-line analogue of TWR's first drive u₁ = H⁻¹ y_d. The path
  weights ``c`` default to ``1 / P̄_i`` (relative errors, P̄ the desired's mean square); with
  the raw steps μ_i of eq 23 they make W₀ its fixed point under exact models;
* ``file`` — W₀ from an ``.npz`` holding ``weights (n_taps,)`` (``controller.npz`` of
  ``qcar rig``, ``best_controller.npz`` of ``qcar sweep``; :func:`qcar_jax.common.model_files.load_controller`).

numpy/scipy only (no JAX): the sweep, ``qcar compare`` and the numpy rig runner share it.
"""

from __future__ import annotations

import numpy as np

from qcar_jax.common.model_files import load_controller
from qcar_jax.common.io import did_you_mean, join_key, short_repr
from qcar_jax.common.wiener import Floors, JointSolution
from qcar_jax.common.validation import fir_output

__all__ = ["INITS", "check_init", "init_problem", "reference_of", "step_path_weights", "wiener_controller", "wiener_solution", "initial_controller"]

INITS = ("zeros", "wiener", "file")
_PATHS = {"sprung": 0, "unsprung": 1}


def init_problem(init, init_file) -> tuple[str, str] | None:
    """What is wrong with a warm start ``init`` / ``init_file`` pair, as ``(key, message)`` (key
    ``"init"`` or ``"init_file"``), or None: ``init`` ∈ :data:`INITS`; ``init_file`` a path
    exactly when ``init == 'file'``."""
    if not isinstance(init, str) or init not in INITS:
        return "init", f"must be one of {' | '.join(INITS)}, got {short_repr(init)}{did_you_mean(init, INITS)}"
    if init == "file" and not (isinstance(init_file, str) and init_file):
        return "init_file", f"init: file needs a path to an .npz holding 'weights', got {short_repr(init_file)}"
    if init != "file" and init_file is not None:
        return "init_file", f"only with init: file (init is {init!r})"
    return None


def check_init(init, init_file, where: str) -> None:
    """:func:`init_problem` as a ValueError naming ``<where>.init`` / ``<where>.init_file``."""
    problem = init_problem(init, init_file)
    if problem is not None:
        raise ValueError(f"{join_key(where, problem[0])}: {problem[1]}")


def reference_of(desired, reference="unsprung") -> np.ndarray:
    """The controller input r ``(n,)``: a path name, or ``[w_sprung, w_unsprung]`` mixing weights."""
    d = np.asarray(desired, float)
    if isinstance(reference, str):
        if reference not in _PATHS:
            raise ValueError(f"reference must be 'unsprung', 'sprung' or [w_sprung, w_unsprung], got {reference!r}")
        return d[:, _PATHS[reference]]
    w = np.asarray(reference, float)
    if w.shape != (2,):
        raise ValueError(f"reference weights must have shape (2,), got {w.shape}")
    return d @ w


def step_path_weights(mu, desired, power_normalized: bool) -> np.ndarray | None:
    """Path weights c ``(2,)`` that make W₀ the fixed point of eq 23 under exact models: the raw
    steps ``mu`` [sprung, unsprung], divided by the desired's mean square P̄ with power
    normalisation (the step is then μ / P̄ per unit envelope). ``None`` (the default 1 / P̄)
    when the steps are not finite numbers >= 0 with one > 0."""
    c = np.asarray(mu, float)
    if power_normalized:
        c = c / np.maximum(np.mean(np.asarray(desired, float) ** 2, axis=0), np.finfo(float).tiny)
    if c.shape != (2,) or not np.all(np.isfinite(c)) or np.any(c < 0) or not np.any(c > 0):
        return None
    return c


def wiener_controller(models, desired, n_taps: int, delay: int, *, reference="unsprung", path_weights=None) -> np.ndarray:
    """W₀ ``(n_taps,)``: the least-squares controller on the identified ``models (2, L_id)``
    (:func:`wiener_solution`'s weights).

    Args:
      models: identified FIR models P̂ [sprung, unsprung] (G per m/s), newest tap first.
      desired: ``(n, 2)`` the desired record [G] the controller will replay.
      n_taps, delay: the controller's N and Δ (samples, Δ < n).
      reference: as ``control.reference``.
      path_weights: ``(2,)`` c_i ≥ 0 (default ``1 / P̄_i``).
    """
    return wiener_solution(models, desired, n_taps, delay, reference=reference, path_weights=path_weights).weights


def wiener_solution(models, desired, n_taps: int, delay: int, *, reference="unsprung", path_weights=None,
                    previous: JointSolution | None = None) -> JointSolution:
    """:func:`wiener_controller` as a :class:`~qcar_jax.common.wiener.JointSolution`; with
    ``previous`` (the solution for earlier models of the same rig, same sizes) the re-solve builds no
    Gram matrix or factor: conjugate gradients from the previous weights, preconditioned by its
    factor (:meth:`~qcar_jax.common.wiener.Floors.joint_solution`) — drift tracking's re-computed
    controller in a fraction of a direct solve's time."""
    m = np.asarray(models, float)
    d = np.asarray(desired, float)
    if m.ndim != 2 or m.shape[0] != 2 or not np.all(np.isfinite(m)):
        raise ValueError(f"models must be a finite (2, L_id) array, got shape {m.shape}")
    if d.ndim != 2 or d.shape[1] != 2 or d.shape[0] < 2 or not np.all(np.isfinite(d)):
        raise ValueError(f"desired must be a finite (n >= 2, 2) array, got shape {d.shape}")
    n_taps, delay = int(n_taps), int(delay)
    if n_taps < 1 or not 0 <= delay < d.shape[0]:
        raise ValueError(f"need n_taps >= 1 and 0 <= delay < {d.shape[0]}, got {n_taps}, {delay}")
    if path_weights is None:
        path_weights = 1.0 / np.maximum(np.mean(d**2, axis=0), np.finfo(float).tiny)
    r = reference_of(d, reference)
    g = fir_output(m, r).T  # (n, 2): g_i = P̂_i ∗ r
    return Floors(g, d, final=d.shape[0]).joint_solution(n_taps, delay, path_weights, previous=previous)


def initial_controller(init: str, n_taps: int, *, init_file=None, models=None, desired=None, delay=0,
                       reference="unsprung", path_weights=None):
    """W₀ for ``init`` (see the module docstring); ``None`` for ``zeros`` (the callers' default)."""
    if init == "zeros":
        return None
    if init == "wiener":
        return wiener_controller(models, desired, n_taps, delay, reference=reference, path_weights=path_weights)
    if init == "file":
        return load_controller(init_file, n_taps)
    raise ValueError(f"init must be one of {' | '.join(INITS)}, got {init!r}")
