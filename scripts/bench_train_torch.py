#!/usr/bin/env python3
"""PyTorch-eager baseline for one LMSCNet training step, to compare with `trainer bench-train`.

The network, loss and optimizer are written from the project's spec
(/work/shared/reference/lmscnet.md sections 2-4): the 2D UNet over (x, y) with the z slices as
channels, the ConvTranspose upsamplers, four SegmentationHeads (Conv3d/BN3d, dilations 1,2,3),
class-weighted CrossEntropyLoss(ignore_index=255) averaged over the 4 scales, Adam lr 1e-3.
The step mirrors trainer/src/bench.rs `bench_train`: random ~0.6% occupancy input [B,X,Y,Z],
random int64 targets in 0..19 at every scale, forward over all heads, loss, backward, Adam step.

Usage (run with the project venv, /work/main/.lmsc/venv/bin/python):
  # PyTorch only: one line per batch size
  python scripts/bench_train_torch.py --batch 1,4 --iters 3 --threads 8 --grid 256x256x32
  # Alternate Rust / PyTorch runs as separate processes and print a table
  python scripts/bench_train_torch.py --compare --rounds 3 --batch 1,4 --iters 3 --threads 8 \
      --grid 256x256x32   # --trainer PATH (default: trainer in cargo's release folder, CARGO_TARGET_DIR included)

--grid is XxYxZ; Z is the input height f (the 2D channel count; 32 for SemanticKITTI). Every
axis must be divisible by 8. The parameter count is asserted to be 393,128 only for f = 32.
"""

import argparse
import math
import os
import re
import statistics
import subprocess
import sys
import time

import torch
import torch.nn as nn
import torch.nn.functional as F

from target_dir import release_binary

NUM_CLASSES = 20
SCALES = (1, 2, 4, 8)  # loss order does not matter: equal-weight mean
EXPECTED_PARAMS_F32 = 393_128

# Spec section 3: hard-coded raw voxel counts per training class id.
CLASS_COUNTS = [
    5.41773033e09, 1.57835390e07, 1.25136000e05, 1.18809000e05, 6.46799000e05,
    8.21951000e05, 2.62978000e05, 2.83696000e05, 2.04750000e05, 6.16887030e07,
    4.50296100e06, 4.48836500e07, 2.26992300e06, 5.68402180e07, 1.57196520e07,
    1.58442623e08, 2.06162300e06, 3.69705220e07, 1.15198800e06, 3.34146000e05,
]


def class_weights():
    """w_c = 1 / ln(count_c + 0.001), computed in float64 then cast to float32."""
    counts = torch.tensor(CLASS_COUNTS, dtype=torch.float64)
    return (1.0 / torch.log(counts + 0.001)).to(torch.float32)


def conv2d(cin, cout):
    return nn.Conv2d(cin, cout, kernel_size=3, stride=1, padding=1, bias=True)


class SegmentationHead(nn.Module):
    """Spec 2.3: [B,C,X,Y] -> [B,1,Z=C,X,Y] -> 3D ASPP-like residual block -> [B,20,Z,X,Y]."""

    def __init__(self, inplanes=1, planes=8, nbr_classes=NUM_CLASSES, dilations=(1, 2, 3)):
        super().__init__()
        self.conv0 = nn.Conv3d(inplanes, planes, kernel_size=3, padding=1, bias=True)
        self.conv1 = nn.ModuleList(
            nn.Conv3d(planes, planes, kernel_size=3, padding=d, dilation=d, bias=False)
            for d in dilations
        )
        self.bn1 = nn.ModuleList(nn.BatchNorm3d(planes) for _ in dilations)
        self.conv2 = nn.ModuleList(
            nn.Conv3d(planes, planes, kernel_size=3, padding=d, dilation=d, bias=False)
            for d in dilations
        )
        self.bn2 = nn.ModuleList(nn.BatchNorm3d(planes) for _ in dilations)
        self.conv_classes = nn.Conv3d(planes, nbr_classes, kernel_size=3, padding=1, bias=True)

    def forward(self, x2d):
        x0 = F.relu(self.conv0(x2d[:, None]))
        y = None
        for c1, b1, c2, b2 in zip(self.conv1, self.bn1, self.conv2, self.bn2):
            branch = b2(c2(F.relu(b1(c1(x0)))))
            y = branch if y is None else y + branch
        return self.conv_classes(F.relu(y + x0))


class LMSCNet(nn.Module):
    """Spec 2.2, f = input height (2D channels). Input [B,X,Y,Z]; outputs {s: [B,20,X/s,Y/s,Z/s]}."""

    def __init__(self, f=32, nbr_classes=NUM_CLASSES):
        super().__init__()
        assert f % 8 == 0, "the input height f must be divisible by 8"
        c2, c4, c8 = int(f * 1.5), 2 * f, int(f * 2.5)
        f2, f4, f8 = f // 2, f // 4, f // 8
        # Encoder (state_dict indices follow the spec: ReLU / MaxPool occupy indices too).
        self.Encoder_block1 = nn.Sequential(conv2d(f, f), nn.ReLU(), conv2d(f, f), nn.ReLU())
        self.Encoder_block2 = nn.Sequential(
            nn.MaxPool2d(2), conv2d(f, c2), nn.ReLU(), conv2d(c2, c2), nn.ReLU())
        self.Encoder_block3 = nn.Sequential(
            nn.MaxPool2d(2), conv2d(c2, c4), nn.ReLU(), conv2d(c4, c4), nn.ReLU())
        self.Encoder_block4 = nn.Sequential(
            nn.MaxPool2d(2), conv2d(c4, c8), nn.ReLU(), conv2d(c8, c8), nn.ReLU())
        # Scale 1:8
        self.conv_out_scale_1_8 = conv2d(c8, f8)
        self.seg_head_1_8 = SegmentationHead(1, 8, nbr_classes, (1, 2, 3))
        self.deconv1_8 = nn.ConvTranspose2d(f8, f8, kernel_size=6, stride=2, padding=2)
        # Scale 1:4
        self.conv1_4 = conv2d(f8 + c4, c4)
        self.conv_out_scale_1_4 = conv2d(c4, f4)
        self.seg_head_1_4 = SegmentationHead(1, 8, nbr_classes, (1, 2, 3))
        self.deconv1_4 = nn.ConvTranspose2d(f4, f4, kernel_size=6, stride=2, padding=2)
        self.deconv_1_8__1_2 = nn.ConvTranspose2d(f8, f8, kernel_size=4, stride=4, padding=0)
        # Scale 1:2
        self.conv1_2 = conv2d(f4 + c2 + f8, c2)
        self.conv_out_scale_1_2 = conv2d(c2, f2)
        self.seg_head_1_2 = SegmentationHead(1, 8, nbr_classes, (1, 2, 3))
        self.deconv1_2 = nn.ConvTranspose2d(f2, f2, kernel_size=6, stride=2, padding=2)
        self.deconv_1_4__1_1 = nn.ConvTranspose2d(f4, f4, kernel_size=4, stride=4, padding=0)
        self.deconv_1_8__1_1 = nn.ConvTranspose2d(f8, f8, kernel_size=8, stride=8, padding=0)
        # Scale 1:1
        self.conv1_1 = conv2d(f2 + f + f4 + f8, f)
        self.seg_head_1_1 = SegmentationHead(1, 8, nbr_classes, (1, 2, 3))
        self.apply(weights_init)

    @staticmethod
    def _to_xyz(logits):
        # Head output [B,20,Z,X,Y] -> [B,20,X,Y,Z] (the Rust trainer's [B,X,Y,Z] target layout;
        # the reference permutes to [B,20,X,Z,Y] instead, at the same cost).
        return logits.permute(0, 1, 3, 4, 2)

    def forward(self, occ):
        x = occ.permute(0, 3, 1, 2)  # [B,X,Y,Z] -> [B,Z,X,Y]: z slices as 2D channels
        skip_1_1 = self.Encoder_block1(x)
        skip_1_2 = self.Encoder_block2(skip_1_1)
        skip_1_4 = self.Encoder_block3(skip_1_2)
        skip_1_8 = self.Encoder_block4(skip_1_4)

        out8 = self.conv_out_scale_1_8(skip_1_8)  # linear: feeds the head and the deconvs
        pred_1_8 = self.seg_head_1_8(out8)

        x = torch.cat((self.deconv1_8(out8), skip_1_4), dim=1)
        x = F.relu(self.conv1_4(x))
        out4 = self.conv_out_scale_1_4(x)
        pred_1_4 = self.seg_head_1_4(out4)

        x = torch.cat((self.deconv1_4(out4), skip_1_2, self.deconv_1_8__1_2(out8)), dim=1)
        x = F.relu(self.conv1_2(x))
        out2 = self.conv_out_scale_1_2(x)
        pred_1_2 = self.seg_head_1_2(out2)

        x = torch.cat(
            (self.deconv1_2(out2), skip_1_1, self.deconv_1_4__1_1(out4),
             self.deconv_1_8__1_1(out8)),
            dim=1,
        )
        out1 = F.relu(self.conv1_1(x))
        pred_1_1 = self.seg_head_1_1(out1)
        return {s: self._to_xyz(p) for s, p in
                ((1, pred_1_1), (2, pred_1_2), (4, pred_1_4), (8, pred_1_8))}


def weights_init(m):
    """Spec 2.5: only nn.Conv2d gets kaiming_uniform_ (defaults) and zero bias; the rest keeps
    PyTorch's defaults (ConvTranspose2d is not a Conv2d subclass)."""
    if isinstance(m, nn.Conv2d):
        nn.init.kaiming_uniform_(m.weight)
        nn.init.zeros_(m.bias)


def parse_grid(s):
    try:
        x, y, z = (int(v) for v in s.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"grid must be XxYxZ, got {s!r}")
    if min(x, y, z) <= 0 or x % 8 or y % 8 or z % 8:
        raise argparse.ArgumentTypeError(f"every axis of {s!r} must be a positive multiple of 8")
    return x, y, z


def grid_str(g):
    return "x".join(str(v) for v in g)


def cpu_model():
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return "unknown CPU"


def peak_rss_mib():
    """VmHWM of this process, as the Rust bench reports it."""
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return float("nan")


def total_loss(outs, targets, criterion):
    return sum(criterion(outs[s], targets[s]) for s in SCALES) / len(SCALES)


def bench_train(batch, iters, warmup, grid):
    """Returns (list of step times in s, peak RSS MiB). Times `iters` steps after `warmup`."""
    gx, gy, gz = grid
    torch.manual_seed(0)
    net = LMSCNet(f=gz).train()
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    criterion = nn.CrossEntropyLoss(weight=class_weights(), ignore_index=255, reduction="mean")
    torch.manual_seed(2)
    occ = (torch.rand(batch, gx, gy, gz) < 0.006).to(torch.float32)
    targets = {s: torch.randint(0, NUM_CLASSES, (batch, gx // s, gy // s, gz // s),
                                dtype=torch.int64) for s in SCALES}

    def step():
        outs = net(occ)
        loss = total_loss(outs, targets, criterion)
        opt.zero_grad()
        loss.backward()
        opt.step()
        return outs, loss

    times = []
    for i in range(warmup + iters):
        t0 = time.perf_counter()
        outs, loss = step()
        dt = time.perf_counter() - t0
        if i == 0:
            for s in SCALES:
                want = (batch, NUM_CLASSES, gx // s, gy // s, gz // s)
                assert tuple(outs[s].shape) == want, (s, tuple(outs[s].shape), want)
            assert math.isfinite(loss.item()), loss
            shapes = ", ".join(f"1_{s}: {list(outs[s].shape)}" for s in SCALES)
            print(f"  batch {batch}: outputs {shapes}; first-step loss {loss.item():.4f}",
                  flush=True)
        del outs, loss
        if i >= warmup:
            times.append(dt)
    return times, peak_rss_mib()


def run_pytorch(args):
    if args.threads:
        torch.set_num_threads(args.threads)
    print(f"CPU: {cpu_model()} ({os.cpu_count()} logical cores)")
    print(f"torch {torch.__version__}, intra-op threads {torch.get_num_threads()}")
    f = args.grid[2]
    nparams = sum(p.numel() for p in LMSCNet(f=f).parameters() if p.requires_grad)
    print(f"LMSCNet f={f}, {NUM_CLASSES} classes: {nparams:,} trainable parameters")
    if f == 32:
        assert nparams == EXPECTED_PARAMS_F32, f"expected {EXPECTED_PARAMS_F32:,}, got {nparams:,}"
    g = grid_str(args.grid)
    for b in args.batch:
        times, rss = bench_train(b, args.iters, args.warmup, args.grid)
        print(f"pytorch training step, batch {b}, grid {g}: median {statistics.median(times):.4f} s,"
              f" min {min(times):.4f} s, peak RSS {rss:.0f} MiB", flush=True)


RUST_RE = re.compile(r"^training step, batch (\d+), grid \S+: median ([\d.]+) s, "
                     r"peak RSS so far ([\d.]+|n/a)", re.M)
TORCH_RE = re.compile(r"^pytorch training step, batch (\d+), grid \S+: median ([\d.]+) s, "
                      r"min [\d.]+ s, peak RSS ([\d.]+|nan)", re.M)


def run_child(cmd, pattern, batch):
    print("  $ " + " ".join(cmd), flush=True)
    p = subprocess.run(cmd, capture_output=True, text=True)
    if p.returncode != 0:
        sys.exit(f"command failed (rc {p.returncode}):\n{p.stdout}\n{p.stderr}")
    for m in pattern.finditer(p.stdout):
        if int(m.group(1)) == batch:
            rss = float(m.group(3)) if m.group(3) not in ("n/a", "nan") else float("nan")
            print(f"    median {float(m.group(2)):.4f} s, peak RSS {rss:.0f} MiB", flush=True)
            return float(m.group(2)), rss
    sys.exit(f"no timing line for batch {batch} in the output of {cmd[0]}:\n{p.stdout}")


def run_compare(args):
    trainer = args.trainer or release_binary("trainer", "--trainer")
    if not (os.path.isfile(trainer) and os.access(trainer, os.X_OK)):
        sys.exit(f"{trainer} not found or not executable: build it first "
                 "(cargo build --release -p trainer) or pass --trainer PATH")
    g = grid_str(args.grid)
    common = ["--iters", str(args.iters), "--grid", g]
    if args.threads:
        common += ["--threads", str(args.threads)]
    cpu = cpu_model()
    print(f"CPU: {cpu} ({os.cpu_count()} logical cores); torch {torch.__version__}")
    res = {b: {"rust": [], "torch": [], "rust_rss": [], "torch_rss": []} for b in args.batch}
    for r in range(args.rounds):
        for b in args.batch:
            print(f"round {r + 1}/{args.rounds}, batch {b}", flush=True)
            t, rss = run_child([trainer, "bench-train", "--batch", str(b)] + common, RUST_RE, b)
            res[b]["rust"].append(t)
            res[b]["rust_rss"].append(rss)
            t, rss = run_child([sys.executable, os.path.abspath(__file__), "--batch", str(b),
                                "--warmup", str(args.warmup)] + common, TORCH_RE, b)
            res[b]["torch"].append(t)
            res[b]["torch_rss"].append(rss)

    def ratio(a, b):
        return f"{a / b:.2f}" if b > 0 else "n/a"

    print()
    print(f"Training step (forward 4 heads + loss + backward + Adam), grid {g}, "
          f"threads {args.threads or 'default'}, iters {args.iters}, rounds {args.rounds}")
    print(f"CPU: {cpu}; torch {torch.__version__}")
    print("Both sides time their steps after one untimed warm-up step (PyTorch: "
          f"{args.warmup}); each process is one side of one round.")
    hdr = (f"{'batch':>5} | {'rust best':>9} {'rust med':>9} | {'torch best':>10} {'torch med':>10}"
           f" | {'best r/t':>8} {'med r/t':>8} | {'rust RSS':>9} {'torch RSS':>9}")
    print(hdr)
    print("-" * len(hdr))
    for b in args.batch:
        d = res[b]
        rb, rm = min(d["rust"]), statistics.median(d["rust"])
        tb, tm = min(d["torch"]), statistics.median(d["torch"])
        print(f"{b:>5} | {rb:>8.3f}s {rm:>8.3f}s | {tb:>9.3f}s {tm:>9.3f}s"
              f" | {ratio(rb, tb):>8} {ratio(rm, tm):>8}"
              f" | {max(d['rust_rss']):>5.0f} MiB {max(d['torch_rss']):>5.0f} MiB")
    print("r/t = rust / pytorch time (> 1: Rust slower). RSS = max peak over rounds.")


def main():
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--batch", type=lambda s: [int(v) for v in s.split(",")], default=[1, 4],
                    help="comma-separated batch sizes (default 1,4)")
    ap.add_argument("--iters", type=int, default=2, help="timed steps per batch size (default 2)")
    ap.add_argument("--warmup", type=int, default=1, help="untimed steps first (default 1)")
    ap.add_argument("--threads", type=int, default=None,
                    help="torch.set_num_threads / trainer --threads (default: library default)")
    ap.add_argument("--grid", type=parse_grid, default=(256, 256, 32),
                    help="XxYxZ input grid, Z = input height f (default 256x256x32)")
    ap.add_argument("--compare", action="store_true",
                    help="alternate Rust and PyTorch runs as subprocesses and print a table")
    ap.add_argument("--trainer", default=None,
                    help="Rust trainer binary for --compare (default: cargo's release folder)")
    ap.add_argument("--rounds", type=int, default=3, help="--compare rounds (default 3)")
    args = ap.parse_args()
    if args.iters < 1 or args.warmup < 0 or args.rounds < 1:
        ap.error("need --iters >= 1, --warmup >= 0, --rounds >= 1")
    if args.compare:
        run_compare(args)
    else:
        run_pytorch(args)


if __name__ == "__main__":
    main()
