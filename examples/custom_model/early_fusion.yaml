# The image plugin's study: the early-fusion encoder–decoder beside PMN-AC, whose layers it
# shares, and persistence, on the built-in synthetic data.
name: early-fusion-example
data:
  source: synthetic
models:
  - name: persistence
  - name: pmn_ac
  - name: early_fusion
training:
  epochs: 2
  threads: 1
