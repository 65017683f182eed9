"""Benchmarks of the exact block kernels against per-sample baselines (``python -m benchmarks.run``)."""
