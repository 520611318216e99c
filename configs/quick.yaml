# A CPU-friendly reduced protocol for every registered model: meant to finish within 30
# minutes on a 2-core machine (measured: results/quick/README.md). What it reduces:
# - training: fixed epochs, no wall-clock budget, so that a rerun (or a killed and restarted
#   run) gives the same numbers on any machine. The linear models see every 4th train window
#   (MLP, MLP-AC 10 epochs, ACTP 9); the image models every 32nd (ACTVP 1 epoch, PMN 2, PMN-AC
#   and PMN-AC-NA 3): far from converged, and the tables say nothing about what they reach
#   when trained as in the study — configs/all.yaml does that. The epoch counts are what the
#   earlier 4- and 2-minute budgets reached on the 2-core development machine
#   (results/quick/README.md). SVG, about 8× costlier per window than ACTVP, sees every 160th
#   train window for 4 epochs; CDNA runs on 16×16 images instead of the study's
#   64×64 (at 64×64 one window costs about 70 ACTVP windows; table 1 shows the input size)
#   with scheduled sampling k = 5 instead of 900 (so that its ~20 training steps reach the
#   closed loop), on every 250th train window for 1 epoch;
# - scoring: test trials are scored on one window in 8 (evaluation.test_stride; the
#   study scores all 10,969), the same windows for every model, and train trials (table 2's train
#   columns, the slip forests' samples) on one window in 32. Every metric is computed, as in
#   the full study.
# The honest scaler fit (train only) is used.
#
#   cargo run --release -- run configs/quick.yaml
name: quick
description: >-
  Reduced training, fixed epochs (linear models: stride-4 train windows, 9-10 epochs; image
  models: stride-32 train windows, 1-3 epochs; SVG stride 160, 4 epochs; CDNA 16x16, stride
  250, 1 epoch), test trials scored on one window in 8.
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
    training: { epochs: 9 }
  - name: actvp
    training: { stride: 32, epochs: 1 }
  - name: pmn
    training: { stride: 32, epochs: 2 }
  - name: pmn_ac
    training: { stride: 32, epochs: 3 }
  - name: pmn_ac_na
    training: { stride: 32, epochs: 3 }
  - name: svg
    training: { stride: 160, epochs: 4 }
  - name: cdna          # reduced: 16x16 images (the study: 64x64), a short sampling schedule
    options: { image_size: 16, schedsamp_k: 5 }
    training: { stride: 250, epochs: 1 }
training:
  epochs: 10
  threads: 0            # all cores; the thread count changes no number (tests/threads.rs)
evaluation:
  ssim: true
  train_stride: 32
  test_stride: 8
seeds: [42]
