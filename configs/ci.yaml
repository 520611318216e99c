# The CI study: every registered model on the real data, reduced so that it runs in a few
# minutes on a 2-core machine, checked against results/ci-baseline.json by .ci/run.
# Reduced: training sees every 8th train window (stride 8; image models every 64th) for at
# most 2 epochs (image models 1), train trials are scored on every 8th window, and the slip
# forests have 20 trees. Test trials are scored on every window, as in the full study.
name: ci
description: CI protocol (reduced training; full evaluation of the test split).
data:
  source: flat
preprocess:
  scaler_fit: train
  stride: 8
models:
  - name: persistence
  - name: mlp
  - name: mlp_ac
  - name: actp
training:
  epochs: 2
  threads: 1
evaluation:
  ssim: true
  train_stride: 8
slip:
  forest: { trees: 20 }
seeds: [42]
