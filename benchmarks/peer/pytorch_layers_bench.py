# Peer timing: every stride-1 "same" 3x3 / 5x5 convolution of the study's image models, layer by
# layer, as tactile-bench's benchmarks/winograd.rs times them (benchmarks/layer_shapes.rs, the same
# list): the forward and backward pass through STEPS uses of one binding of the weights, at the
# model's batch. A convolution is applied STEPS times to one input and the outputs summed; a
# ConvLSTM runs STEPS steps from the zero state (gates i, f, o, g; the first step's conv reads no
# hidden planes; constant planes, the tiled [state, action], come first), its output the last h
# and c. The backward pass is the gradient of sum(r * output) with respect to input, weight and
# bias. Prints a Markdown table of the median wall-clock time of ROUNDS runs after one untimed run.
# usage: pytorch_layers_bench.py THREADS [ROUNDS] [STEPS]
import sys, time, torch, torch.nn.functional as F

torch.manual_seed(0)
threads = int(sys.argv[1]) if len(sys.argv) > 1 else 1
rounds = int(sys.argv[2]) if len(sys.argv) > 2 else 3
steps = int(sys.argv[3]) if len(sys.argv) > 3 else 19
torch.set_num_threads(threads)


def conv(name, k, planes, cout, size, batch):
    return (name, k, 0, planes, cout, size, 0, batch)


def lstm(name, k, constants, planes, hidden, size, batch):
    return (name, k, constants, planes, 4 * hidden, size, hidden, batch)


LAYERS = [
    lstm("actvp convlstm1", 3, 0, 3, 12, 32, 32),
    lstm("actvp convlstm2", 3, 12, 12, 24, 32, 32),
    conv("actvp conv1", 5, 27, 24, 32, 32),
    conv("actvp conv2", 5, 24, 3, 32, 32),
    conv("pmn conv1", 3, 3, 32, 32, 32),
    conv("pmn conv2", 3, 32, 64, 16, 32),
    lstm("pmn convlstm1", 3, 0, 64, 32, 8, 32),
    lstm("pmn convlstm2", 3, 0, 32, 32, 8, 32),
    lstm("pmn-ac convlstm2", 3, 12, 32, 32, 8, 32),
    conv("pmn upconv1", 3, 32, 32, 8, 32),
    conv("pmn upconv2", 3, 64, 32, 16, 32),
    conv("pmn outconv", 3, 32, 3, 32, 32),
    lstm("cdna state1", 5, 0, 32, 32, 32, 8),
    lstm("cdna state2", 5, 0, 32, 32, 32, 8),
    lstm("cdna state3", 5, 0, 32, 64, 16, 8),
    lstm("cdna state4", 5, 0, 64, 64, 16, 8),
    lstm("cdna state5", 5, 0, 64, 128, 8, 8),
    lstm("cdna state6", 5, 0, 128, 64, 16, 8),
    lstm("cdna state7", 5, 0, 96, 32, 32, 8),
]


def forward_backward(layer):
    name, k, consts, planes, cout, size, hidden, batch = layer
    cin = consts + planes + hidden
    x = torch.randn(batch, planes, size, size, requires_grad=True)
    w = (torch.randn(cout, cin, k, k) / (cin * k * k) ** 0.5).requires_grad_()
    b = torch.randn(cout, requires_grad=True)
    pad = k // 2
    if hidden == 0:
        # Stacked, then summed, as layer_shapes.rs does.
        y = torch.stack([F.conv2d(x, w, b, padding=pad) for _ in range(steps)]).sum(0)
    else:
        inp = x
        if consts:
            tiled = torch.randn(batch, consts, 1, 1).expand(batch, consts, size, size)
            inp = torch.cat([tiled, x], 1)
        h = c = None
        for _ in range(steps):
            if h is None:
                g = F.conv2d(inp, w[:, : consts + planes], b, padding=pad)
            else:
                g = F.conv2d(torch.cat([inp, h], 1), w, b, padding=pad)
            i, f, o, gg = torch.split(g, hidden, 1)
            c = torch.sigmoid(i) * torch.tanh(gg) if c is None else torch.sigmoid(f) * c + torch.sigmoid(i) * torch.tanh(gg)
            h = torch.sigmoid(o) * torch.tanh(c)
        y = torch.cat([h, c], 1)
    (y * torch.randn_like(y)).sum().backward()


print(f"torch {torch.__version__}, threads: {threads}, rounds: {rounds}, steps: {steps}\n")
print("| layer | k | in (const + planes + hidden) → out | image | batch | PyTorch ms |")
print("|---|---|---|---|---|---|")
for layer in LAYERS:
    forward_backward(layer)
    times = []
    for _ in range(rounds):
        start = time.perf_counter()
        forward_backward(layer)
        times.append((time.perf_counter() - start) * 1e3)
    times.sort()
    name, k, consts, planes, cout, size, hidden, batch = layer
    print(f"| {name} | {k} | {consts} + {planes} + {hidden} → {cout} | {size}² | {batch} | {times[len(times) // 2]:.2f} |", flush=True)
