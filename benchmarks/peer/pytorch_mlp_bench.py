# Peer timing: PyTorch CPU versions of the study's MLP and MLP-AC (STUDY.md section 4; as
# tactile-bench's src/models/mlp.rs and mlp_ac.rs): MLP = the 10 context frames flattened
# time-major (480) -> Linear 480->480 -> tanh, the 10 predicted frames at once; MLP-AC = concat(all
# 20 poses flattened (120), the 480 context values) = 600 -> Linear 600->480 -> tanh. One Adam
# training step (lr 1e-3) on a batch of 32 windows of 20 frames of 48 taxels and 6 pose values, L1
# loss over the 10 predictions: what `cargo bench --bench train_step` times as
# "linear_threads_T/mlp_train_step_b32" and "mlp_ac_train_step_b32". A step takes about 2 ms, so each
# figure is the median of 5 rounds of 500 steps (after 200 warm-up steps), per step.
# usage: pytorch_mlp_bench.py THREADS
import time, sys, torch, torch.nn as nn
torch.manual_seed(0)
threads = int(sys.argv[1]) if len(sys.argv) > 1 else 1
torch.set_num_threads(threads)

class Mlp(nn.Module):
    def __init__(s, ac=False, c=10, h=10, taxels=48, pose=6):
        super().__init__()
        s.ac, s.c, s.h = ac, c, h
        s.fc1 = nn.Linear(c * taxels + (c + h) * pose * ac, h * taxels)
    def forward(s, frames, poses):
        # frames [B, 20, 48], poses [B, 20, 6]; returns the h predictions [B, h, 48].
        x = frames[:, :s.c].flatten(1)
        if s.ac: x = torch.cat([poses.flatten(1), x], 1)
        return torch.tanh(s.fc1(x)).view(x.shape[0], s.h, -1)

def count(m): return sum(p.numel() for p in m.parameters())

def bench_train(m, frames, poses, rounds=5, steps=500, warm=200):
    opt = torch.optim.Adam(m.parameters(), 1e-3, betas=(0.9, 0.999), eps=1e-8)
    def step():
        opt.zero_grad(); loss = (m(frames, poses) - frames[:, 10:]).abs().mean(); loss.backward(); opt.step()
    for _ in range(warm): step()
    ts = []
    for _ in range(rounds):
        t0 = time.perf_counter()
        for _ in range(steps): step()
        ts.append((time.perf_counter() - t0) / steps)
    ts = sorted(ts); return ts[len(ts)//2] * 1000, ts

mlp, mlp_ac = Mlp(), Mlp(ac=True)
print(f"torch {torch.__version__} threads={threads} MLP params={count(mlp)} MLP-AC params={count(mlp_ac)} "
      f"(tactile-bench: 230880 and 288480)")
frames = torch.rand(32, 20, 48); poses = torch.rand(32, 20, 6)
for name, m in (("MLP", mlp), ("MLP-AC", mlp_ac)):
    med, ts = bench_train(m, frames, poses)
    print(f"{name} train step b=32: {med:.3f} ms  (median of 5 rounds of 500; all: {' '.join(f'{t*1000:.3f}' for t in ts)})", flush=True)
