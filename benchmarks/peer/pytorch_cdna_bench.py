# Peer timing: a PyTorch CPU CDNA (Finn, Goodfellow & Levine 2016) as tactile-bench's
# src/models/cdna.rs builds it for the study (STUDY.md section 4): 64x64x3 images, seven 5x5
# ConvLSTMs (32, 32, 64, 64, 128, 64, 32; forget bias +1 as an initial bias offset) each followed
# by TensorFlow's layer norm (over C, H, W per image, gamma and beta per channel, eps 1e-12),
# TensorFlow "SAME" padding for the strided convolutions and cropped 3x3 stride-2 transposed
# ones, [action, state] smeared at the 8x8 bottleneck (1x1 conv), 10 normalised 3x3 CDNA kernels
# applied depthwise to the previous image (Finn's compositing: the 10th is predicted but unused),
# 11 softmax masks over [previous, generated, 9 transformed], a state predictor Linear(12 -> 6):
# 7,001,334 parameters. One Adam training step (lr 1e-3) at batch 8, 10 + 10 frames, loss MSE
# over the 10 predicted frames + 1e-4 * MSE of the predicted states, scheduled sampling at
# training step 0 (k = 900: round(8 * 900/901) = 8 windows, i.e. all, see ground truth at every
# horizon input step, mixed in as own * (1 - m) + truth * m as the Rust rollout does). The timed
# step is what `cargo bench --bench cdna` times as "cdna/train step b8".
# usage: pytorch_cdna_bench.py THREADS [STEPS]
import math, time, sys, torch, torch.nn as nn, torch.nn.functional as F
torch.manual_seed(0)
threads = int(sys.argv[1]) if len(sys.argv) > 1 else 1
torch.set_num_threads(threads)
LSTM = [32, 32, 64, 64, 128, 64, 32]
P, B, S, C, H, NK, K = 6, 8, 64, 10, 10, 10, 3

class ConvLSTMCell(nn.Module):
    # conv over concat(input, h) to 4*hidden, gates i, f, o, g; c' = f*c + i*g, h' = o*tanh(c').
    def __init__(s, i, h, k=5, forget_bias=1.0):
        super().__init__(); s.i = i; s.h = h; s.conv = nn.Conv2d(i + h, 4*h, k, padding=k//2)
        with torch.no_grad(): s.conv.bias[h:2*h] += forget_bias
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

def ln(c): return nn.GroupNorm(1, c, eps=1e-12)  # one group = TF layer_norm on NHWC, per-channel gamma/beta

def pad_same(x, k, stride):  # TensorFlow "SAME": the smaller half before
    out = []
    for n in (x.shape[3], x.shape[2]):
        total = max((math.ceil(n / stride) - 1) * stride + k - n, 0); out += [total // 2, total - total // 2]
    return F.pad(x, out)

def transposed_same(layer, x):  # "SAME" 3x3 stride-2 transposed conv: the unpadded one, cropped
    h, w = x.shape[2:]; return layer(x)[:, :, :2*h, :2*w]

class CDNA(nn.Module):
    def __init__(s):
        super().__init__()
        l = LSTM; sa = 2 * P
        s.scale1_conv1 = nn.Conv2d(3, 32, 5, 2); s.layer_norm1 = ln(32)
        s.state1 = ConvLSTMCell(32, l[0]); s.layer_norm2 = ln(l[0])
        s.state2 = ConvLSTMCell(l[0], l[1]); s.layer_norm3 = ln(l[1])
        s.conv2 = nn.Conv2d(l[1], l[1], 3, 2)
        s.state3 = ConvLSTMCell(l[1], l[2]); s.layer_norm4 = ln(l[2])
        s.state4 = ConvLSTMCell(l[2], l[3]); s.layer_norm5 = ln(l[3])
        s.conv3 = nn.Conv2d(l[3], l[3], 3, 2)
        s.conv4 = nn.Conv2d(sa + l[3], l[3], 1)
        s.state5 = ConvLSTMCell(l[3], l[4]); s.layer_norm6 = ln(l[4])
        s.convt1 = nn.ConvTranspose2d(l[4], l[4], 3, 2)
        s.state6 = ConvLSTMCell(l[4], l[5]); s.layer_norm7 = ln(l[5])
        s.convt2 = nn.ConvTranspose2d(l[5] + l[1], l[5] + l[1], 3, 2)
        s.state7 = ConvLSTMCell(l[5] + l[1], l[6]); s.layer_norm8 = ln(l[6])
        s.convt3 = nn.ConvTranspose2d(l[6] + 32, l[6] + 32, 3, 2); s.layer_norm9 = ln(l[6] + 32)
        s.convt4 = nn.Conv2d(l[6] + 32, 3, 1)
        s.cdna_params = nn.Linear((S // 8) ** 2 * l[4], NK * K * K)
        s.convt7 = nn.Conv2d(l[6] + 32, NK + 1, 1)
        s.state_pred = nn.Linear(sa, P)
    def lstm(s, i, x, st):
        st = getattr(s, f"state{i}")(x, st); return getattr(s, f"layer_norm{i + 1}")(st[0]), st
    def step(s, x, state_action, st):
        enc0 = F.relu(s.layer_norm1(s.scale1_conv1(pad_same(x, 5, 2))))
        h1, st[0] = s.lstm(1, enc0, st[0])
        h2, st[1] = s.lstm(2, h1, st[1])
        enc1 = F.relu(s.conv2(pad_same(h2, 3, 2)))
        h3, st[2] = s.lstm(3, enc1, st[2])
        h4, st[3] = s.lstm(4, h3, st[3])
        enc2 = F.relu(s.conv3(pad_same(h4, 3, 2)))
        b, _, hh, ww = enc2.shape
        enc3 = F.relu(s.conv4(torch.cat([state_action[:, :, None, None].expand(b, -1, hh, ww), enc2], 1)))
        h5, st[4] = s.lstm(5, enc3, st[4])
        enc4 = F.relu(transposed_same(s.convt1, h5))
        h6, st[5] = s.lstm(6, enc4, st[5])
        enc5 = F.relu(transposed_same(s.convt2, torch.cat([h6, enc1], 1)))
        h7, st[6] = s.lstm(7, enc5, st[6])
        enc6 = F.relu(s.layer_norm9(transposed_same(s.convt3, torch.cat([h7, enc0], 1))))
        generated = torch.sigmoid(F.relu(s.convt4(enc6)))
        raw = s.cdna_params(h5.flatten(1)).view(b, NK, K * K)
        kern = F.relu(raw - 1e-12) + 1e-12
        kern = (kern / kern.sum(2, keepdim=True)).view(b, NK, K, K)[:, :NK - 1]  # Finn's zip drops the 10th
        # each window's kernels on all its colour channels (tf depthwise with the batch as channels)
        n = kern.shape[1]
        tr = F.conv2d(x.transpose(0, 1), kern.reshape(b * n, 1, K, K), padding=K // 2, groups=b)  # [3, b*n, S, S]
        tr = tr.view(3, b, n, S, S).permute(1, 2, 0, 3, 4)  # [b, n, 3, S, S]
        masks = torch.softmax(F.relu(s.convt7(enc6)), 1)  # [b, n + 2, S, S]
        cand = torch.cat([x.unsqueeze(1), generated.unsqueeze(1), tr], 1)
        return (cand * masks.unsqueeze(2)).sum(1)
    def forward(s, frames, poses, truth):
        # frames [T, B, 3, S, S], poses [T, B, P] time-major; truth: h - 1 masks [B] (1 = ground truth)
        states = [poses[0]]
        for i in range(C + H - 1):
            states.append(s.state_pred(torch.cat([poses[i + 1], states[i]], 1)))
        st = [None] * 7; outs = []; prev = None
        for i in range(C + H - 1):
            if i < C: x = frames[i]
            else:
                m = truth[i - C][:, None, None, None]; x = prev * (1 - m) + frames[i] * m
            y = s.step(x, torch.cat([poses[i + 1], states[i]], 1), st)
            if i >= C - 1: outs.append(y)
            prev = y
        return torch.stack(outs), torch.stack(states[C:C + H])

def count(m): return sum(p.numel() for p in m.parameters())

def truth_masks(step=0, k=900.0):
    n_truth = round(B * k / (k + math.exp(step / k)))
    ms = []
    for _ in range(H - 1):
        m = torch.zeros(B); m[torch.randperm(B)[:n_truth]] = 1.0; ms.append(m)
    return ms

m = CDNA()
print(f"torch {torch.__version__} threads={threads} CDNA params={count(m)} (tactile-bench: 7001334)", flush=True)
frames = torch.rand(C + H, B, 3, S, S); poses = torch.rand(C + H, B, P)
opt = torch.optim.Adam(m.parameters(), 1e-3, betas=(0.9, 0.999), eps=1e-8)
n = int(sys.argv[2]) if len(sys.argv) > 2 else 3
ts = []
for k in range(n + 1):
    t0 = time.perf_counter()
    opt.zero_grad()
    pred, states = m(frames, poses, truth_masks(0))
    loss = ((pred - frames[C:]) ** 2).mean() + 1e-4 * ((states - poses[C:]) ** 2).mean()
    loss.backward(); opt.step()
    ts.append(time.perf_counter() - t0)
    print(f"  step {k}{' (warm-up)' if k == 0 else ''}: {ts[-1] * 1000:.0f} ms", flush=True)
ts = sorted(ts[1:])
print(f"CDNA train step b=8: {ts[len(ts)//2] * 1000:.1f} ms  (median of {n}, after 1 warm-up)")
