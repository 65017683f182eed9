"""The defaults of the TWR / RPC drive-correction settings (no JAX import).

One table for :func:`qcar_jax.twr.twr_config` (``qcar_jax.twr.DEFAULTS``), the sweep's ``twr:``
section (:mod:`qcar_jax.sweep.config`; there ``seed: null`` means the configuration's seed)
and ``qcar compare``'s shared identification section (:mod:`qcar_jax.studies.compare`), which
sets the TWR identification keys (``id_duration_s``, ``excitation``, ``seed``, ``noise_rms``).
"""

from __future__ import annotations

__all__ = ["DEFAULTS"]

DEFAULTS: dict = {
    "alpha": 1.0,  # learning factor of the correction
    "regularization": 1e-3,  # Tikhonov λ relative to the in-band peak of Σ w|H|²
    "rcond": 0.0,  # relative |H| threshold below which bins are not inverted
    "initial_gain": 1.0,  # scale of the first drive u_1
    "drive_limit": None,  # |u| clip [m/s]; None = no limit
    "reference": "unsprung",  # unsprung | sprung | both | [w_sprung, w_unsprung]
    "band_hz": [0.5, 100.0],  # band of interest of the inverse (cover the desired's content)
    "taper_hz": 5.0,  # raised-cosine roll-off outside the band edges
    "min_coherence": 0.0,  # bins with weighted coherence below this are not inverted
    "nperseg": 4096,  # FRF resolution fs / nperseg; also the inverse kernel length
    "noverlap": None,  # default nperseg // 2
    "window": "hann",
    "id_duration_s": 60.0,  # identification excitation length
    "excitation": {"filters": [{"order": 4, "cutoff_hz": 60.0}], "rms": 0.05},  # §5.2.2, m/s
    "noise_rms": 0.0,  # measurement noise on the identification record [G]
    "n_iter": 8,  # playbacks
    "seed": 0,  # identification noise seed
    "overhead_s_per_iteration": 0.0,  # off-line compute / file transfer per iteration (rig time)
}
