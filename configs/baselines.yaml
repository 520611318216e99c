# The floor every model must clear (issue #17): persistence, drift and ridge beside MLP and
# ACTP, each with and without `residual` (predicting the change from the last context frame),
# at the study's protocol: the preprocessing, splits, validation, early stopping and per-model
# training settings of configs/all.yaml (its scaler fit on train and test included, as the
# study did). Table 3 says for every model whether it beats persistence on the test trials.
#
#   cargo run --release -- run configs/baselines.yaml
name: baselines
description: >-
  Classic baselines (persistence, drift, ridge) and MLP / ACTP with and without a residual
  head, at the study's protocol (configs/all.yaml's settings).
data:
  source: flat
  sensor: 1
preprocess:
  offset: true
  angles: wrapped
  smoothing: true
  smoothing_window: 6
  scaler_fit: all       # as configs/all.yaml: the study's fit on train and test
  context: 10
  horizon: 10
  stride: 1
  window_starts: all
splits:
  train: { folder: train }
  test_seen: { folder: test, seen: true }
  test_novel: { folder: test, seen: false }
models:
  - name: persistence
  - name: drift         # slope over the whole context (options: { k: 10 })
  - name: ridge         # closed form; lambda from 1e-8 .. 1 on the validation windows
  - name: mlp
  - name: mlp
    options: { residual: true }
  - name: actp
  - name: actp
    options: { residual: true }
training:
  validation: tail
  validation_fraction: 0.1
  patience: 4
  threads: 0            # all cores; the thread count changes no number (tests/threads.rs)
evaluation:
  ssim: true
  table_steps: [1, 5, 10]
seeds: [42]
output:
  dir: results
  formats: [terminal, markdown, csv, latex, json]
