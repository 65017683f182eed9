"""Independent references shared by the tests: the thesis plant discretised by scipy, and
impulse responses by scipy (no JAX compiles)."""

import numpy as np
import scipy.signal

from qcar_jax import plant


def thesis_plants(fs=1000.0):
    """Tustin and ZOH models of the thesis plant, discretised by scipy (no JAX compiles)."""
    c = plant.continuous_ss(plant.QuarterCarParams.thesis())
    mats = tuple(np.asarray(m, float) for m in c[:4])
    tus = scipy.signal.cont2discrete(mats, 1 / fs, method="bilinear")[:4]
    zoh = scipy.signal.cont2discrete(mats, 1 / fs, method="zoh")[:4]
    return plant.StateSpace(*tus, 1 / fs), plant.StateSpace(*zoh, 1 / fs)


def impulse(ss, n):
    """``(n, 2)`` impulse response of a discrete StateSpace via scipy."""
    num, den = scipy.signal.ss2tf(*(np.asarray(m, float) for m in ss[:4]))
    return np.stack(
        [scipy.signal.lfilter(num[i], den, np.r_[1.0, np.zeros(n - 1)]) for i in range(2)], axis=1
    )
