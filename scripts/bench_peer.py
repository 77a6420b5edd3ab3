#!/usr/bin/env python3
"""The peer `lmsc-runtime bench --peer` measures beside its own paths: what a PyTorch user runs.

The project's weights go into a plain PyTorch LMSCNet written from the reference spec (the module of
scripts/bench_train_torch.py), each scale is exported with torch.onnx (its own graph, so ONNX's dead
code elimination leaves only that scale's path), and onnxruntime-python times it on the same input grid
with the same thread count. Labels are the arg-max over classes inside the graph, as the project's graphs
compute them.

  export: python scripts/bench_peer.py export --checkpoint models/checkpoint.safetensors \
              --grid 256x256x32 --scales 1_1,1_8 --out DIR        (writes DIR/peer_1_1.onnx ...)
  time:   python scripts/bench_peer.py time --graph DIR/peer_1_1.onnx --input grid.npy \
              --threads 2 --iters 10                              (prints one JSON bench record)
"""

import argparse
import json
import os
import resource
import statistics
import sys
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)


def export(args):
    import torch
    from safetensors import SafetensorError
    from safetensors.numpy import load_file
    from bench_train_torch import LMSCNet, parse_grid

    x, y, z = parse_grid(args.grid)
    try:
        tensors = load_file(args.checkpoint)
    except (OSError, SafetensorError) as e:
        sys.exit(f"{args.checkpoint}: cannot read it as a safetensors checkpoint: {e}")
    net = LMSCNet(f=z).eval()
    state = net.state_dict()
    # Checkpoints may carry extra state (optimizer moments); the module takes exactly its own keys.
    # num_batches_tracked only counts training steps; eval-mode BatchNorm never reads it.
    missing = [k for k in state if k not in tensors and not k.endswith("num_batches_tracked")]
    if missing:
        sys.exit(f"{args.checkpoint} lacks {len(missing)} of the network's tensors, e.g. {missing[:3]}")
    net.load_state_dict({k: torch.from_numpy(np.array(tensors[k])) if k in tensors else state[k]
                         for k in state})

    class OneScale(torch.nn.Module):
        def __init__(self, net, s):
            super().__init__()
            self.net, self.s = net, s

        def forward(self, occ):
            logits = self.net(occ)[self.s]
            return torch.argmax(logits, dim=1).to(torch.uint8), logits

    os.makedirs(args.out, exist_ok=True)
    occ = torch.zeros(1, x, y, z)
    for name in args.scales.split(","):
        s = int(name.split("_")[1])
        path = os.path.join(args.out, f"peer_{name}.onnx")
        kwargs = {"dynamo": False} if "dynamo" in torch.onnx.export.__code__.co_varnames else {}
        with torch.no_grad():
            torch.onnx.export(OneScale(net, s), (occ,), path, input_names=["occupancy"],
                              output_names=["labels", "logits"], opset_version=17, **kwargs)
        print(path)


def time_graph(args):
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = args.threads
    so.inter_op_num_threads = 1
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    t0 = time.perf_counter()
    sess = ort.InferenceSession(args.graph, so, providers=["CPUExecutionProvider"])
    start_ms = (time.perf_counter() - t0) * 1e3
    occ = np.load(args.input).astype(np.float32)  # the reference network takes float occupancy
    feed = {"occupancy": occ}

    def runs(outputs, n):
        sess.run(outputs, feed)  # warm-up
        out = []
        for _ in range(n):
            t = time.perf_counter()
            sess.run(outputs, feed)
            out.append((time.perf_counter() - t) * 1e3)
        return out

    labels = runs(["labels"], args.iters)
    both = runs(["labels", "logits"], min(args.iters, 3))
    name = os.path.basename(args.graph)
    p50 = statistics.median(labels)
    print(json.dumps({
        "kind": "scale", "scale": name[len("peer_"):-len(".onnx")], "graph": name,
        "kernels": "peer: torch.onnx + ORT python", "params": None, "threads": args.threads,
        "iters": args.iters, "occupied": int((occ != 0).sum()), "session_start_ms": start_ms,
        "p50_ms": p50, "min_ms": min(labels), "fps": 1e3 / p50,
        "p50_with_logits_ms": statistics.median(both),
        "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
    }))


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    e = sub.add_parser("export", help="export the checkpoint's weights per scale with torch.onnx")
    e.add_argument("--checkpoint", required=True)
    e.add_argument("--grid", default="256x256x32")
    e.add_argument("--scales", default="1_1,1_2,1_4,1_8")
    e.add_argument("--out", required=True)
    t = sub.add_parser("time", help="time one exported peer graph in onnxruntime")
    t.add_argument("--graph", required=True)
    t.add_argument("--input", required=True, help=".npy occupancy [1, X, Y, Z]")
    t.add_argument("--threads", type=int, default=2)
    t.add_argument("--iters", type=int, default=10)
    args = ap.parse_args()
    export(args) if args.cmd == "export" else time_graph(args)


if __name__ == "__main__":
    main()
