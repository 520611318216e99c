# Peer timing: PyTorch CPU versions of the study's PMN and PMN-AC (STUDY.md section 4; layer for
# layer as tactile-bench's src/models/pmn.rs: conv 3->32 3x3 ReLU maxpool2 (out1, 16x16), conv
# 32->64 ReLU maxpool2 (8x8), ConvLSTM 64->32, ConvLSTM 32->32 (PMN-AC: the 12 [state, action]
# values tiled as 8x8 planes first, 44->32), conv 32->32 ReLU nearest x2, concat(out1) conv 64->32
# ReLU nearest x2, conv 32->3 tanh = motion map M, output M + x_i; all kernels 3x3 "same").
# One Adam training step (lr 1e-3) on a batch of 32 windows of 20 frames 32x32x3 (10 context + 10
# predicted), closed loop as the Rust training runs it (steps i >= 10 see the model's own previous
# prediction, gradients flowing through it), L1 loss over the 10 predictions; the timed step is
# what `cargo bench --bench conv` times as "pmn/train step b32" (and "pmn_ac/...", "pmn_ac_na/..."; PMN-AC-NA
# is PMN-AC without the added input, output M). usage: pytorch_pmn_bench.py THREADS [STEPS]
import time, sys, torch, torch.nn as nn, torch.nn.functional as F
torch.manual_seed(0)
threads = int(sys.argv[1]) if len(sys.argv) > 1 else 1
torch.set_num_threads(threads)

class ConvLSTMCell(nn.Module):
    # conv over concat(input, h) to 4*hidden, gates i, f, o, g; c' = f*c + i*g, h' = o*tanh(c').
    def __init__(s, i, h, k=3):
        super().__init__(); s.i = i; s.h = h; s.conv = nn.Conv2d(i + h, 4*h, k, padding=k//2)
    def forward(s, x, st):
        if st is None:  # zero state: the h columns and f*c vanish (tactile-bench skips them too)
            g = F.conv2d(x, s.conv.weight[:, :s.i], s.conv.bias, padding=s.conv.padding)
            i, f, o, gg = torch.split(g, s.h, 1)
            c = torch.sigmoid(i)*torch.tanh(gg)
        else:
            h, c = st
            g = s.conv(torch.cat([x, h], 1)); i, f, o, gg = torch.split(g, s.h, 1)
            c = torch.sigmoid(f)*c + torch.sigmoid(i)*torch.tanh(gg)
        return torch.sigmoid(o)*torch.tanh(c), c

class PMN(nn.Module):
    def __init__(s, ac=False, adds_input=True, pose=6):
        super().__init__()
        s.ac, s.adds = ac, adds_input
        tile = 2*pose if ac else 0
        s.conv1 = nn.Conv2d(3, 32, 3, padding=1); s.conv2 = nn.Conv2d(32, 64, 3, padding=1)
        s.convlstm1 = ConvLSTMCell(64, 32); s.convlstm2 = ConvLSTMCell(tile + 32, 32)
        s.upconv1 = nn.Conv2d(32, 32, 3, padding=1); s.upconv2 = nn.Conv2d(64, 32, 3, padding=1)
        s.outconv = nn.Conv2d(32, 3, 3, padding=1)
    def step(s, x, action, state, st1, st2):
        out1 = F.max_pool2d(F.relu(s.conv1(x)), 2)
        out2 = F.max_pool2d(F.relu(s.conv2(out1)), 2)
        st1 = s.convlstm1(out2, st1)
        inp = st1[0]
        if s.ac:
            B, _, H, W = inp.shape
            tile = torch.cat([state, action], 1)[:, :, None, None].expand(B, -1, H, W)
            inp = torch.cat([tile, inp], 1)
        st2 = s.convlstm2(inp, st2)
        out3 = F.interpolate(F.relu(s.upconv1(st2[0])), scale_factor=2, mode="nearest")
        out4 = F.interpolate(F.relu(s.upconv2(torch.cat([out1, out3], 1))), scale_factor=2, mode="nearest")
        m = torch.tanh(s.outconv(out4))
        return (m + x if s.adds else m), st1, st2
    def forward(s, frames, poses, c=10, h=10):
        # frames [T, B, 3, 32, 32], poses [T, B, 6], time-major; returns the h predictions.
        st1 = st2 = None; outs = []; prev = None; state = poses[0]
        for i in range(c + h - 1):
            x = frames[i] if i < c else prev
            y, st1, st2 = s.step(x, poses[i + 1], state, st1, st2)
            if i >= c - 1: outs.append(y)
            prev = y
        return torch.stack(outs)

def count(m): return sum(p.numel() for p in m.parameters())

def bench_train(m, frames, poses, n, warm=2):
    opt = torch.optim.Adam(m.parameters(), 1e-3, betas=(0.9, 0.999), eps=1e-8)
    ts = []
    for k in range(n + warm):
        t0 = time.perf_counter()
        opt.zero_grad(); loss = (m(frames, poses) - frames[10:]).abs().mean(); loss.backward(); opt.step()
        ts.append(time.perf_counter() - t0)
    ts = sorted(ts[warm:]); return ts[len(ts)//2] * 1000, ts

pmn, pmn_ac, pmn_ac_na = PMN(), PMN(ac=True), PMN(ac=True, adds_input=False)
print(f"torch {torch.__version__} threads={threads} PMN params={count(pmn)} PMN-AC params={count(pmn_ac)} "
      f"PMN-AC-NA params={count(pmn_ac_na)} (tactile-bench: 232547, 246371 and 246371)")
frames = torch.rand(20, 32, 3, 32, 32); poses = torch.rand(20, 32, 6) * 2 - 1
n = int(sys.argv[2]) if len(sys.argv) > 2 else 7
for name, m in (("PMN", pmn), ("PMN-AC", pmn_ac), ("PMN-AC-NA", pmn_ac_na)):
    med, ts = bench_train(m, frames, poses, n)
    print(f"{name} train step b=32: {med:.1f} ms  (median of {n}; all: {' '.join(f'{t*1000:.0f}' for t in ts)})", flush=True)
