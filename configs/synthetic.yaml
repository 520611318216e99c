# Everything on the built-in synthetic dataset: no download needed. A first try.
#
#   cargo run --release -- run configs/synthetic.yaml
name: synthetic
description: Persistence, MLP, MLP-AC and ACTP on the built-in synthetic dataset (a first try, no data needed).
data:
  source: synthetic
  synthetic: { train_trials: 8, test_trials: 4, frames: 240, seed: 7 }
preprocess:
  scaler_fit: train
splits:
  train: { folder: train }
  test_seen: { folder: test, seen: true }
  test_novel: { folder: test, seen: false }
models:
  - name: persistence
  - name: mlp
  - name: mlp_ac
  - name: actp
training:
  epochs: 5
  threads: 0            # all cores; the thread count changes no number (tests/threads.rs)
seeds: [42]
