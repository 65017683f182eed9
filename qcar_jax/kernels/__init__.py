"""Matmul-speed exact LMS / FxLMS sweep kernels.

Many configurations (step sizes, leakages, delays, filter lengths) sharing one input signal
run at once, block by block: the block's drives and errors come from matmuls against the
shared tap matrices plus an exact lower-triangular correction (the "fast exact LMS" idea),
so the results equal the sample-by-sample definitions of :mod:`qcar_jax.lms` and
:mod:`qcar_jax.fxlms` — not the block-LMS approximation. Pure JAX: runs unchanged on any
device, jit/vmap/grad-able.

  lms_sweep     identification, (C,) step sizes          -> (weights (C, L), acc)
  fxlms_sweep   adaptive inverse control, (C, 2) steps   -> (weights (C, N), acc)
  lms_multi_sweep    multi-input identification (the full car's 8 × 4 paths), (C, n_out, n_in)
                     steps -> (weights (C, n_out, n_in, L), acc)
  fxlms_multi_sweep  multi-channel control (n_act × n_ref controller, errors of any output
                     subset through every cross path), (C, n_e) steps -> (weights (C, n_act, n_ref, N), acc)
  KernelInfo    divergence flags returned with ``return_info=True``

Configurations are split over all local devices by default (``devices=``; one contiguous part
per device, dispatched together, results exactly the one-device answer): several GPUs, or on a
CPU one device per core after :func:`qcar_jax.use_cpu_cores` (XLA runs one CPU device's
program mostly on one thread, so this is what uses a second core).

Speed notes (measured in ``benchmarks/``): the fast path is no leakage, full-length filters and
one delay for all configurations (per-configuration delays cost nothing extra). Leakage uses a
per-configuration correction (~1.5× slower); concrete ``n_active`` values run as one group per
distinct length inside the same scan (~1.5–2× slower with a few lengths; for many lengths call
the kernel once per length); traced ``n_active`` uses per-configuration masked Gram matrices
(~3×). Throughput grows with the number of configurations (the per-block small operations are
shared), so pass a few hundred or more. In an ``accumulate`` use ``jnp.square(e)``, not
``e * e``: XLA on CPU rewrites Σ e·e into a slow batched dot.
"""

from qcar_jax.kernels._block import KernelInfo
from qcar_jax.kernels.fxlms_block import fxlms_sweep
from qcar_jax.kernels.fxlms_multi_block import fxlms_multi_sweep
from qcar_jax.kernels.lms_block import lms_sweep
from qcar_jax.kernels.lms_multi_block import lms_multi_sweep

__all__ = ["KernelInfo", "fxlms_multi_sweep", "fxlms_sweep", "lms_multi_sweep", "lms_sweep"]
