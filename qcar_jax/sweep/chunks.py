"""Memory-bounded chunks of a batch's configurations (no JAX).

A chunk of ``c`` configurations of a batch needs about ``c · config_bytes + g · group_bytes``
bytes, ``g`` the number of distinct signal groups among them. :func:`plan_chunks` finds the
largest ``c`` within a budget on one device; :func:`qcar_jax.sweep.sharding.plan` the same
over several devices (each device holds ``c`` configurations and every group of the chunk).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

__all__ = ["format_bytes", "groups_needed", "largest_fitting", "plan_chunks", "split_batch", "split_jobs"]


def split_jobs(jobs: np.ndarray, size: int) -> list[np.ndarray]:
    """``jobs`` in the fewest chunks of at most ``size``, their sizes as equal as they can be."""
    n_chunks = max(1, math.ceil(len(jobs) / size))
    size = math.ceil(len(jobs) / n_chunks)
    return [jobs[i : i + size] for i in range(0, len(jobs), size)]


def split_batch(batch, size: int) -> list[np.ndarray]:
    """Chunks of ``batch.jobs`` of at most ``size`` (single-group chunks when ``group_pure``)."""
    if not batch.group_pure:
        return split_jobs(batch.jobs, size)
    out = []
    for g in dict.fromkeys(batch.groups.tolist()):
        out += split_jobs(batch.jobs[batch.groups == g], size)
    return out


def format_bytes(b: float) -> str:
    """``b`` bytes as ``1.5GB`` / ``20MB`` / ``3kB`` / ``12B``."""
    for unit, f in (("GB", 1e9), ("MB", 1e6), ("kB", 1e3)):
        if b >= f:
            return f"{b / f:.3g}{unit}"
    return f"{b:.0f}B"


def groups_needed(batch, total: int) -> int:
    """The most signal groups any chunk of ``total`` configurations of ``batch`` holds."""
    if batch.group_pure:
        return 1
    order = batch.groups
    return max(len(set(order[ch].tolist())) for ch in split_jobs(np.arange(len(order)), total))


def largest_fitting(fits: Callable[[int], bool], hi: int) -> int:
    """The largest ``c`` in ``[1, hi]`` with ``fits(c)`` (``fits`` monotone, ``fits(1)`` true)."""
    lo = 1
    while lo < hi:
        mid = (lo + hi + 1) // 2
        if fits(mid):
            lo = mid
        else:
            hi = mid - 1
    return lo


def plan_chunks(batch, budget: float, max_chunk: int) -> tuple[int, int]:
    """Largest chunk size C (and the padded group count) whose estimate fits ``budget`` bytes.

    Raises ValueError when even one configuration does not fit.
    """
    max_chunk = min(max_chunk, batch.max_chunk)

    def fits(c):
        return c * batch.config_bytes + groups_needed(batch, c) * batch.group_bytes <= budget

    if not fits(1):
        need = batch.config_bytes + batch.group_bytes
        raise ValueError(f"--max-memory {format_bytes(budget)} is too small for {batch.label}: one configuration "
                         f"needs about {format_bytes(need)} (signals {format_bytes(batch.group_bytes)} + state)")
    size = largest_fitting(fits, max(1, min(max_chunk, len(batch.groups))))
    return size, groups_needed(batch, size)
