"""Gradient tuning (``qcar tune``).

  gradients  gradients of error-power metrics through the LMS / FxLMS scans, multi-start Adam
  command    tune problems from sweep files, the search, and ``best.yaml`` export
"""
