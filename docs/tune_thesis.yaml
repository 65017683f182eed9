# qcar tune docs/tune_thesis.yaml  (after: qcar sweep docs/tune_thesis_sweep.yaml)
# Gradient tuning (docs/tuning.md) of the grid's best step sizes, on the sweep's own data.
sweep: tune_thesis_sweep.yaml           # relative to this file
tune:
  start: sweep                          # = output.dir/best.yaml, the grid's best
  params: [control.mu_normalized]
  starts: 3
  iterations: 15
  learning_rate: 0.1
