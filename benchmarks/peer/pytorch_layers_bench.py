# Peer timing: every stride-1 "same" 3x3 / 5x5 convolution of the study's image models, layer by
# layer, as tactile-bench's benchmarks/winograd.rs times them (the layers of benchmarks/layer_shapes.rs,
# read from that file): the forward and backward pass through STEPS uses of one binding of the weights, at the
# model's batch. A convolution is applied STEPS times to one input and the outputs summed; a
# ConvLSTM runs STEPS steps from the zero state (gates i, f, o, g; the first step's conv reads no
# hidden planes; constant planes, the tiled [state, action], come first), its output the last h
# and c. The backward pass is the gradient of sum(r * output) with respect to input, weight and
# bias. Prints a Markdown table of the median wall-clock time of ROUNDS runs after one untimed run.
# usage: pytorch_layers_bench.py THREADS [ROUNDS] [STEPS]
import os, re, sys, time, torch, torch.nn.functional as F

torch.manual_seed(0)
threads = int(sys.argv[1]) if len(sys.argv) > 1 else 1
rounds = int(sys.argv[2]) if len(sys.argv) > 2 else 3
steps = int(sys.argv[3]) if len(sys.argv) > 3 else 19
torch.set_num_threads(threads)


def read_layers():
    """The layers of benchmarks/layer_shapes.rs (its `LAYERS` list, so that the two never
    differ): (name, k, constants, planes, cout, size, hidden, batch)."""
    path = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "layer_shapes.rs")
    text = open(path).read()
    body = text[text.index("pub const LAYERS"):]
    layers = []
    for kind, name, args in re.findall(r'(conv|lstm)\("([^"]+)", ([\d, ]+)\)', body[: body.index("];")]):
        a = [int(v) for v in args.split(",")]
        if kind == "conv":  # conv(name, k, planes, cout, size, batch)
            k, planes, cout, size, batch = a
            layers.append((name, k, 0, planes, cout, size, 0, batch))
        else:  # lstm(name, k, constants, planes, hidden, size, batch)
            k, consts, planes, hidden, size, batch = a
            layers.append((name, k, consts, planes, 4 * hidden, size, hidden, batch))
    return layers


LAYERS = read_layers()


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
