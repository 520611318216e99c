# The CI study: every registered model on the real data, reduced so that it runs in a few
# minutes on a 2-core machine, checked against results/ci-baseline.json by .ci/run.
# Reduced: the linear models train on every 8th train window for at most 2 epochs; the image
# models on every 512th train window (a few batches; SVG every 2048th, CDNA every 4096th on
# 16×16 images) for 1 epoch; test trials are scored on one window in 16 and train trials on
# one in 128; the slip forests have 20 trees. What CI
# guards is that the numbers do not move, not that they are good.
name: ci
description: CI protocol (minimal training; test trials scored on one window in 16).
data:
  source: flat
preprocess:
  scaler_fit: train
  stride: 8
models:
  - name: persistence
  - name: drift
  - name: ridge
  - name: mlp
  - name: mlp_ac
  - name: actp
  - name: actvp
    training: { stride: 512, epochs: 1 }
  - name: pmn
    training: { stride: 512, epochs: 1 }
  - name: pmn_ac
    training: { stride: 512, epochs: 1 }
  - name: pmn_ac_na
    training: { stride: 512, epochs: 1 }
  - name: svg
    training: { stride: 2048, epochs: 1 }
  - name: cdna
    options: { image_size: 16, schedsamp_k: 5 }
    training: { stride: 4096, epochs: 1 }
training:
  epochs: 2
  threads: 0            # all cores; the thread count changes no number (tests/threads.rs)
evaluation:
  ssim: true
  train_stride: 128
  test_stride: 16
slip:
  forest: { trees: 20 }
seeds: [42]
