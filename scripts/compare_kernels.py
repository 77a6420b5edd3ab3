"""Compares two `lmsc-runtime --kernels` paths voxel by voxel on the same frames (e.g. native-int8 vs native).

Runs `lmsc-runtime --models MODELS --scale S --input INPUT --out TMP/K_S --kernels K [--eval]` for both
kernels at every scale asked, then reads the written `.label` files and prints the share of voxels with the
same label (all voxels, and those either path calls occupied), plus the IoU / mIoU lines of `--eval` when
ground truth is present.

Usage: $LMSC_PYTHON scripts/compare_kernels.py --models models --input data/synth/sequences/03 \
       [--scales 1_8,1_4,1_2,1_1] [--kernels native,native-int8] [--runtime PATH]

--runtime defaults to lmsc-runtime in cargo's release folder (scripts/target_dir.sh: CARGO_TARGET_DIR
included); build it first with `cargo build --release -p lmsc-cli` (the package that holds the binary).
"""

import argparse
import glob
import os
import subprocess
import sys
import tempfile

import numpy as np

from target_dir import release_binary


def run(runtime, models, scale, inp, out, kernels):
    cmd = [runtime, "--models", models, "--scale", scale, "--input", inp, "--out", out,
           "--kernels", kernels, "--eval", "--quiet"]
    p = subprocess.run(cmd, capture_output=True, text=True)
    if p.returncode != 0:
        sys.exit(f"{' '.join(cmd)} failed:\n{p.stderr}")
    lines = [l.split() for l in p.stdout.splitlines() if l.split()[:1] in (["IoU"], ["mIoU"])]
    return {l[0]: l[1] for l in lines}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--models", required=True)
    ap.add_argument("--input", required=True)
    ap.add_argument("--scales", default="1_8,1_4,1_2,1_1")
    ap.add_argument("--kernels", default="native,native-int8")
    ap.add_argument("--runtime", help="lmsc-runtime binary (default: cargo's release folder)")
    a = ap.parse_args()
    a.runtime = a.runtime or release_binary("lmsc-runtime", "--runtime")
    if not (os.path.isfile(a.runtime) and os.access(a.runtime, os.X_OK)):
        sys.exit(f"{a.runtime} not found or not executable: build it first "
                 "(cargo build --release -p lmsc-cli) or pass --runtime PATH")
    ka, kb = a.kernels.split(",")
    with tempfile.TemporaryDirectory() as tmp:
        print(f"{'scale':<6}{'agree %':>10}{'agree occ %':>13}  {ka} IoU/mIoU   {kb} IoU/mIoU   frames")
        for s in a.scales.split(","):
            da, db = os.path.join(tmp, f"{ka}_{s}"), os.path.join(tmp, f"{kb}_{s}")
            ma = run(a.runtime, a.models, s, a.input, da, ka)
            mb = run(a.runtime, a.models, s, a.input, db, kb)
            files = sorted(glob.glob(os.path.join(da, "**", "*.label"), recursive=True))
            if not files:
                sys.exit(f"no .label files written under {da}")
            same = total = occ = occ_same = 0
            for f in files:
                x = np.fromfile(f, dtype=np.uint16)
                y = np.fromfile(os.path.join(db, os.path.relpath(f, da)), dtype=np.uint16)
                eq = x == y
                either = (x != 0) | (y != 0)
                same += eq.sum()
                total += x.size
                occ += either.sum()
                occ_same += (eq & either).sum()
            fmt = lambda m: f"{m.get('IoU', '-')}/{m.get('mIoU', '-')}"
            print(f"{s:<6}{100 * same / total:>10.3f}{100 * occ_same / max(occ, 1):>13.2f}  "
                  f"{fmt(ma):<18}{fmt(mb):<18}{len(files)}")


if __name__ == "__main__":
    main()
