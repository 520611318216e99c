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
  epochs: 1             # a first look (about two minutes on 2 cores); the plugin trains like any model
  threads: 0            # all cores; the count changes no number
