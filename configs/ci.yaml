# The CI study: every registered model on the real data, reduced so it runs in a few minutes
# on a 2-core machine. Training sees every 8th train window (stride 8) for at most 2 epochs; evaluation
# scores every test window (stride 1), as in the full study.
name: ci
description: CI protocol (reduced training; full evaluation on the test split).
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
  threads: 2
evaluation:
  ssim: true
seeds: [42]
