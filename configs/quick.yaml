# A CPU-friendly reduced protocol of the whole study: runs on a 2-core laptop in under 30
# minutes. What it reduces: training sees every 4th train window (stride 4), at most 10
# epochs per model and a 4-minute training budget per model; evaluation is not reduced
# (every test window, every metric). The honest scaler fit (train only) is used.
#
#   cargo run --release -- run configs/quick.yaml
name: quick
description: >-
  Reduced training (stride-4 train windows, <= 10 epochs, 4 min per model), full evaluation.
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
seeds: [42]
