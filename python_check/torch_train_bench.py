"""PyTorch (CPU) twin of lightspeed's training-step benchmark, for the side-by-side table in the
README ("Training speed").

The same 1-level UNet as src/model/mod.rs (12 input channels, 64x64, conv 3x3 without bias ->
batch norm -> ReLU, 2x2 max-pool, ConvTranspose 2x2 stride 2 with bias, skip concat, 1x1 head
with bias), the same L1 loss and Adam (lr 1e-3), the same batch. Times the median of `--steps`
steps after one warm-up step, per width, and prints one line per width in the format of
`cargo run --release --example step_time`.

PyTorch is an OPTIONAL benchmark dependency: the PyPI wheel is several GB with its CUDA
libraries, so it is not in python_check/requirements.txt and CI never installs it:

    python3 -m venv /tmp/torchvenv && /tmp/torchvenv/bin/pip install torch numpy
    /tmp/torchvenv/bin/python python_check/torch_train_bench.py --widths 16,32,64

python_check/train_side_by_side.sh runs it interleaved with lightspeed's examples/step_time.
"""

import argparse
import statistics
import time

import torch
from torch import nn


def block(cin, cout):
    return [nn.Conv2d(cin, cout, 3, padding=1, bias=False), nn.BatchNorm2d(cout), nn.ReLU()]


class UNet1(nn.Module):
    def __init__(self, cin, w):
        super().__init__()
        self.enc = nn.Sequential(*block(cin, w), *block(w, w))
        self.mid = nn.Sequential(*block(w, 2 * w), *block(2 * w, 2 * w))
        self.up = nn.ConvTranspose2d(2 * w, w, 2, stride=2)
        self.dec = nn.Sequential(*block(2 * w, w))
        self.head = nn.Conv2d(w, 3, 1)

    def forward(self, x):
        s = self.enc(x)
        h = self.mid(nn.functional.max_pool2d(s, 2))
        h = self.dec(torch.cat([self.up(h), s], 1))
        return self.head(h)


def flops_per_pixel(cin, w):
    """Forward FLOPs per output pixel; the same formula as model::flops_per_pixel (depth 1)."""
    total = 9.0 * (cin * w + w * w) + 9.0 * 2.0 * w * w + 2 * w * w
    mw = 2 * w
    total += 0.25 * 9.0 * (w * mw + mw * mw)
    total += w * 3.0
    return 2.0 * total


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--widths", default="16,32,64", help="comma-separated base widths")
    ap.add_argument("--batch", type=int, default=32, help="images per step")
    ap.add_argument("--steps", type=int, default=5, help="timed steps per width (median)")
    ap.add_argument("--threads", type=int, default=2, help="torch.set_num_threads")
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    torch.manual_seed(0)
    cin = 12
    x = torch.rand(a.batch, cin, 64, 64)
    t = torch.rand(a.batch, 3, 64, 64)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads")
    for w in [int(v) for v in a.widths.split(",")]:
        net = UNet1(cin, w).train()
        opt = torch.optim.Adam(net.parameters(), lr=1e-3)
        times = []
        for _ in range(a.steps + 1):
            t0 = time.perf_counter()
            opt.zero_grad(set_to_none=True)
            loss = (net(x) - t).abs().mean()
            loss.backward()
            opt.step()
            times.append(time.perf_counter() - t0)
        med = statistics.median(times[1:])
        flops = 3.0 * flops_per_pixel(cin, w) * 64 * 64 * a.batch
        print(
            f"PyTorch: width {w} batch {a.batch}: median step {med:.3f} s, "
            f"{a.batch / med:.1f} img/s, {flops / med / 1e9:.1f} GFLOP/s (3x forward FLOPs)"
        )


if __name__ == "__main__":
    main()
