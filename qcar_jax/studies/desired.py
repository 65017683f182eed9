"""The studies' generated desired responses: shaped noise through a plant (JAX's random keys).

``qcar reproduce`` (§5.3.2: 4-pole 50 Hz noise through the *continuous* plant, exact ZOH
sampling, as MATLAB ``lsim``) and ``qcar compare`` (``desired.generate``: the same, or through
the rig model itself) build their desired responses with :func:`noise_through_plant`. The
sweep, tune and the rig runner make theirs from numpy noise streams
(:func:`qcar_jax.sweep.signals_np.desired_response`,
:func:`qcar_jax.common.plant_numpy.simulated_desired`) from the same plant model and noise
shaping (:mod:`qcar_jax.common.plant_numpy`).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

__all__ = ["fade_ends", "noise_through_plant"]


def noise_through_plant(key, n: int, filters: Sequence[Mapping], rms: float, fs: float, dss, *, fade_s: float = 0.0,
                        dtype=None):
    """The response ``(n, 2)`` [sprung, unsprung] G of the discrete plant ``dss`` to Gaussian
    noise (``key``) shaped by the Butterworth cascade ``filters``, RMS ``rms`` (road velocity,
    m/s), with raised-cosine fades of ``fade_s`` at both ends so the record starts and ends at
    rest. ``dss``: e.g. ``plant.discretize(continuous, fs, "zoh")`` (exact for a sample-and-hold
    input). ``dtype`` of the noise: the default float type when None. Returns a JAX array."""
    import jax.numpy as jnp
    import numpy as np

    from qcar_jax import plant, signals

    s = fade_ends(np.array(signals.band_limited_noise(key, n, filters, rms, fs, dtype=dtype), float), round(fade_s * fs))
    return plant.simulate(dss, jnp.asarray(s))


def fade_ends(s, n_fade: int):
    """``s`` (numpy, along axis 0, every column) with raised-cosine fades of ``n_fade`` samples at
    both ends, ``0.5 − 0.5 cos(π k / n_fade)``, in place; returns it."""
    import numpy as np

    if n_fade > 0:
        n = s.shape[0]
        ramp = 0.5 - 0.5 * np.cos(np.pi * np.arange(n_fade) / n_fade)
        ramp = ramp.reshape((-1,) + (1,) * (s.ndim - 1))
        s[:n_fade] *= ramp
        s[n - n_fade :] *= ramp[::-1]
    return s
