# A CPU-friendly reduced protocol for every registered model: meant to finish within 30
# minutes on a 2-core machine (measured: results/quick/README.md). What it reduces:
# - training: the linear models see every 4th train window, at most 10 epochs and 4 minutes
#   each; the image models see every 32nd train window for at most 2 minutes each (one or two
#   epochs: far from converged, and the tables say nothing about what they reach when trained
#   as in the study — configs/all.yaml does that); SVG, about 8× costlier per window than
#   ACTVP, sees every 160th train window; CDNA runs on 16×16 images instead of the study's
#   64×64 (at 64×64 one window costs about 70 ACTVP windows; table 1 shows the input size)
#   with scheduled sampling k = 5 instead of 900 (so that its ~20 training steps reach the
#   closed loop), on every 250th train window;
# - scoring: test trials are scored on one window in 8 (evaluation.test_stride; the
#   study scores all 10,969), the same windows for every model, and train trials (table 2's train
#   columns, the slip forests' samples) on one window in 32. Every metric is computed, as in
#   the full study.
# The honest scaler fit (train only) is used.
#
#   cargo run --release -- run configs/quick.yaml
name: quick
description: >-
  Reduced training (linear models: stride-4 train windows, <= 10 epochs, 4 min; image models:
  stride-32 train windows, 2 min; SVG stride 160; CDNA 16x16, stride 250), test trials scored
  on one window in 8.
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
  - name: actvp
    training: { stride: 32, time_budget_s: 120 }
  - name: pmn
    training: { stride: 32, time_budget_s: 120 }
  - name: pmn_ac
    training: { stride: 32, time_budget_s: 120 }
  - name: pmn_ac_na
    training: { stride: 32, time_budget_s: 120 }
  - name: svg
    training: { stride: 160, time_budget_s: 120 }
  - name: cdna          # reduced: 16x16 images (the study: 64x64), a short sampling schedule
    options: { image_size: 16, schedsamp_k: 5 }
    training: { stride: 250, epochs: 1, time_budget_s: 120 }
training:
  epochs: 10
  time_budget_s: 240
  threads: 1
evaluation:
  ssim: true
  train_stride: 32
  test_stride: 8
seeds: [42]
