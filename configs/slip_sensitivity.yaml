# How robust is the slip ranking to the slip labels? The linear models (persistence, MLP,
# MLP-AC) at the study's protocol (configs/all.yaml's data, preprocessing, training and
# evaluation settings), scored under 11 CUSUM label settings around the defaults (drift k
# 0.3 mm/frame, threshold h 1 mm, reset level 0.5 mm): the 3 × 3 grid of k and h, and the
# reset level at 0.25 and 0.75 mm. The cells train
# once (their weights go to the weight store, results/weights); every setting re-scores them.
#
#   cargo run --release -- run configs/slip_sensitivity.yaml --jobs 2
name: slip_sensitivity
description: >-
  Slip-label sensitivity of the slip ranking: the linear models at the study's protocol,
  scored under 11 CUSUM settings around the defaults.
data:
  source: flat          # path: from $TACTILE_DATA, else data/tactile_prediction_flat_dataset
  sensor: 1
preprocess:             # configs/all.yaml's
  offset: true
  angles: wrapped
  smoothing: true
  smoothing_window: 6
  scaler_fit: all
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
  - name: mlp
  - name: mlp_ac
training:               # configs/all.yaml's
  validation: tail
  validation_fraction: 0.1
  patience: 4
  threads: 0            # all cores; the thread count changes no number (tests/threads.rs)
evaluation:
  ssim: true
  table_steps: [1, 5, 10]
slip:                   # the defaults, and the grid around them (metres, metres per frame)
  drift_k: 0.0003
  threshold_h: 0.001
  reset_level: 0.0005
  sweep:                # 11 settings: k × h at the default reset level, then the reset level
    - { drift_k: [0.0002, 0.0003, 0.0004], threshold_h: [0.0008, 0.001, 0.0012] }
    - { reset_level: [0.00025, 0.0005, 0.00075] }
seeds: [42]
output:
  dir: results
  formats: [terminal, markdown, csv, latex, json]
