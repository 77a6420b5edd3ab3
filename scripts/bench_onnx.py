"""Times exported LMSC graphs in onnxruntime (Python), the way the runtime runs them on CPU.

For each graph: session with N intra-op threads and ORT_ENABLE_ALL, one warm-up run on a random ~1%
occupancy grid, then the median (and min) wall time of R runs fetching `labels` only and fetching both
outputs, plus the process CPU time per run (with spinning off, CPU time / threads estimates the time on
otherwise idle cores, useful when the machine is shared). `--profile` adds the kernel time per ONNX op type.
`--interleave` instead loads every graph first and runs them in turn, round after round, reporting the
minimum and median per graph: on a shared machine the minimum is the least disturbed run of each.

Usage: $LMSC_PYTHON scripts/bench_onnx.py MODELS_DIR_OR_ONNX... [--threads 2] [--runs 5] [--profile]
       [--interleave]
"""

import argparse
import collections
import glob
import json
import os
import tempfile
import time

import numpy as np
import onnx
import onnxruntime as ort


def session(path, threads, profile_dir=None):
    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    if profile_dir:
        so.enable_profiling = True
        so.profile_file_prefix = os.path.join(profile_dir, "prof")
    return ort.InferenceSession(path, so, providers=["CPUExecutionProvider"])


def timed(sess, feed, outputs, runs):
    walls, cpus = [], []
    for _ in range(runs):
        w, c = time.perf_counter(), time.process_time()
        sess.run(outputs, feed)
        walls.append(time.perf_counter() - w)
        cpus.append(time.process_time() - c)
    return np.median(walls) * 1e3, np.min(walls) * 1e3, np.median(cpus) * 1e3


def op_profile(path, threads, feed, runs):
    with tempfile.TemporaryDirectory() as d:
        sess = session(path, threads, d)
        for _ in range(runs + 1):
            sess.run(None, feed)
        events = json.load(open(sess.end_profiling()))
    per_op = collections.defaultdict(float)
    for e in events:
        if e.get("cat") == "Node" and e["name"].endswith("_kernel_time"):
            per_op[e["args"]["op_name"]] += e["dur"] / (runs + 1) / 1e3
    return sorted(per_op.items(), key=lambda kv: -kv[1])


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("paths", nargs="+")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--batch", type=int, default=1)
    ap.add_argument("--profile", action="store_true")
    ap.add_argument("--interleave", action="store_true")
    args = ap.parse_args()
    files = []
    for p in args.paths:
        files += sorted(glob.glob(os.path.join(p, "lmsc_*.onnx"))) if os.path.isdir(p) else [p]
    rng = np.random.default_rng(0)
    print(f"onnxruntime {ort.__version__}, {args.threads} threads, median of {args.runs}, batch {args.batch}")
    if args.interleave:
        return interleaved(files, args, rng)
    print(f"{'graph':<48} {'labels ms':>10} {'(min)':>8} {'both ms':>9} {'cpu/thr':>8}")
    for f in files:
        meta = {p.key: p.value for p in onnx.load(f, load_external_data=False).metadata_props}
        grid = [int(v) for v in meta["lmsc.grid_dims"].split("x")]
        feed = {"occupancy": (rng.random((args.batch, *grid)) < 0.01).astype(np.uint8)}
        sess = session(f, args.threads)
        sess.run(None, feed)
        lab, lab_min, _ = timed(sess, feed, ["labels"], args.runs)
        both, _, cpu = timed(sess, feed, None, args.runs)
        print(f"{f:<48} {lab:>10.1f} {lab_min:>8.1f} {both:>9.1f} {cpu / args.threads:>8.1f}", flush=True)
        if args.profile:
            for op, ms in op_profile(f, args.threads, feed, min(args.runs, 3))[:10]:
                print(f"    {op:<24} {ms:8.1f} ms")


def interleaved(files, args, rng):
    runs = []
    for f in files:
        meta = {p.key: p.value for p in onnx.load(f, load_external_data=False).metadata_props}
        grid = [int(v) for v in meta["lmsc.grid_dims"].split("x")]
        feed = {"occupancy": (rng.random((args.batch, *grid)) < 0.01).astype(np.uint8)}
        sess = session(f, args.threads)
        sess.run(None, feed)
        runs.append((f, sess, feed, [], []))
    for _ in range(args.runs):
        for f, sess, feed, walls, cpus in runs:
            w, c = time.perf_counter(), time.process_time()
            sess.run(None, feed)
            walls.append((time.perf_counter() - w) * 1e3)
            cpus.append((time.process_time() - c) * 1e3 / args.threads)
    print(f"{'graph (both outputs)':<48} {'min ms':>8} {'median':>8} {'min cpu/thr':>12} {'median':>8}")
    for f, _, _, walls, cpus in runs:
        print(f"{f:<48} {min(walls):>8.1f} {np.median(walls):>8.1f} {min(cpus):>12.1f} {np.median(cpus):>8.1f}")


if __name__ == "__main__":
    main()
