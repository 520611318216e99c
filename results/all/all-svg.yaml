# configs/all.yaml with only SVG-LP in models: the before/after check of 2026-12-23 in results/performance-log.md
#   cargo run --release -- throughput results/all/all-svg.yaml --steps 6 --warmup 1 --out /tmp/tp
# The study, reproduced: all nine models of STUDY.md §4 plus the persistence floor, with the
# study's preprocessing and per-model training settings (STUDY §5). On a CPU this is a long
# run (days for the image and video models); it shows progress, and an interrupted run
# resumes from its last finished cell.
#
#   cargo run --release -- run configs/all.yaml
name: all
description: >-
  Reproduction of the study: nine action-conditioned and unconditioned tactile predictors on
  the flat dataset (sensor 1), 10 context + 10 predicted frames, seen and novel test objects.
data:
  source: flat          # path: from $TACTILE_DATA, else data/tactile_prediction_flat_dataset
  sensor: 1
preprocess:
  offset: true
  angles: wrapped       # the study left the Euler-angle jumps in
  smoothing: true       # 6-tap moving average; matches the study's 39,765 train windows
  smoothing_window: 6
  scaler_fit: all       # the study fitted min-max on train and test together (test leakage);
                        # set `train` for the honest protocol
  context: 10
  horizon: 10
  stride: 1
  window_starts: all
splits:
  train: { folder: train }
  test_seen: { folder: test, seen: true }
  test_novel: { folder: test, seen: false }
models:
  - name: svg
    training: { epochs: 100, learning_rate: 0.0001, batch_size: 16, loss: l1 }
training:
  validation: tail      # the last 10 % of train windows in trial order, as the study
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
