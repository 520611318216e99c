# A CPU-friendly reduced protocol: runs on a 2-core laptop in under 30 minutes. What it
# reduces: training sees every 4th train window (stride 4), at most 10 epochs and a 4-minute
# training budget per model; train trials (used for table 2's train columns and the slip
# forests' samples) are scored on every 4th window. Test trials are scored on every window,
# with every metric, as in the full study. The honest scaler fit (train only) is used.
# The image models are left out here: scoring them on the whole test split takes about
# 7 minutes each on this machine (see README, "Measured").
#
#   cargo run --release -- run configs/quick.yaml
name: quick
description: >-
  Reduced training (stride-4 train windows, <= 10 epochs, 4 min per model), full evaluation
  of the test split.
data:
  source: flat
preprocess:
  scaler_fit: train
  stride: 4
models:
  - name: persistence
  - name: mlp
  - name: mlp_ac
  - name: actp
training:
  epochs: 10
  time_budget_s: 240
  threads: 1
evaluation:
  ssim: true
  train_stride: 4
seeds: [42]
