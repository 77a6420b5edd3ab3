"""Checks exported LMSC graphs against the ONNX spec and the LMSC graph contract, then runs them.

For each graph: IR version <= 10 and default-domain opset 17; `onnx.checker.check_model(full_check=True)`
(which also runs strict shape inference); input `occupancy` uint8 [N, X, Y, Z]; outputs `logits` float32
[N, K, X/s, Y/s, Z/s] and `labels` uint8 [N, X/s, Y/s, Z/s]; the `lmsc.*` metadata, consistent with the
shapes; and a run in onnxruntime on a random batch of 2, where `labels` must equal the arg-max of
`logits` (first index on ties). For a directory, `manifest.json` must list exactly the graphs with
matching SHA-256.

Usage: $LMSC_PYTHON scripts/check_onnx.py MODELS_DIR_OR_ONNX... [--threads 2] [--no-run]
Exit status 0 when every check passes; otherwise each failure is printed.
"""

import argparse
import glob
import hashlib
import json
import os
import sys

import numpy as np
import onnx
import onnxruntime as ort

REQUIRED = [
    "lmsc.format", "lmsc.model", "lmsc.scale", "lmsc.grid_dims", "lmsc.output_dims", "lmsc.voxel_size",
    "lmsc.grid_origin", "lmsc.num_classes", "lmsc.class_names", "lmsc.class_colors",
    "lmsc.inverse_learning_map", "lmsc.training_run",
]
FACTORS = {"1_1": 1, "1_2": 2, "1_4": 4, "1_8": 8}


def dims(vi):
    return [d.dim_param if d.HasField("dim_param") else d.dim_value for d in vi.type.tensor_type.shape.dim]


def check_graph(path, threads, run):
    errors = []
    model = onnx.load(path)
    if model.ir_version > 10:
        errors.append(f"IR version {model.ir_version} > 10")
    opsets = {o.domain: o.version for o in model.opset_import}
    if opsets.get("", opsets.get("ai.onnx")) != 17 or len(opsets) != 1:
        errors.append(f"opsets {opsets}, expected only the default domain at 17")
    try:
        onnx.checker.check_model(model, full_check=True)
    except Exception as e:  # noqa: BLE001
        errors.append(f"onnx.checker: {e}")
        return errors, None
    meta = {p.key: p.value for p in model.metadata_props}
    missing = [k for k in REQUIRED if k not in meta]
    if missing:
        errors.append(f"metadata missing {missing}")
        return errors, None
    if meta["lmsc.format"] != "1":
        errors.append(f"lmsc.format {meta['lmsc.format']!r}")
    scale = meta["lmsc.scale"]
    f = FACTORS.get(scale)
    if f is None:
        return errors + [f"lmsc.scale {scale!r}"], None
    grid = [int(v) for v in meta["lmsc.grid_dims"].split("x")]
    out = [int(v) for v in meta["lmsc.output_dims"].split("x")]
    k = int(meta["lmsc.num_classes"])
    if out != [g // f for g in grid]:
        errors.append(f"output_dims {out} is not grid_dims {grid} / {f}")
    names, colors = json.loads(meta["lmsc.class_names"]), json.loads(meta["lmsc.class_colors"])
    inv = json.loads(meta["lmsc.inverse_learning_map"])
    if not (len(names) == len(colors) == len(inv) == k):
        errors.append(f"class tables of {len(names)}/{len(colors)}/{len(inv)} entries for {k} classes")
    json.loads(meta["lmsc.training_run"])
    origin = json.loads(meta["lmsc.grid_origin"])
    if len(origin) != 3 or float(meta["lmsc.voxel_size"]) <= 0:
        errors.append("bad grid_origin / voxel_size")

    ins = [(i.name, i.type.tensor_type.elem_type, dims(i)) for i in model.graph.input]
    outs = {o.name: (o.type.tensor_type.elem_type, dims(o)) for o in model.graph.output}
    if ins != [("occupancy", onnx.TensorProto.UINT8, ["N", *grid])]:
        errors.append(f"inputs {ins}, expected occupancy uint8 ['N', {grid}]")
    if outs.get("logits") != (onnx.TensorProto.FLOAT, ["N", k, *out]):
        errors.append(f"logits {outs.get('logits')}, expected float ['N', {k}, {out}]")
    if outs.get("labels") != (onnx.TensorProto.UINT8, ["N", *out]):
        errors.append(f"labels {outs.get('labels')}, expected uint8 ['N', {out}]")
    if errors or not run:
        return errors, scale

    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    sess = ort.InferenceSession(path, so, providers=["CPUExecutionProvider"])
    rng = np.random.default_rng(0)
    occ = (rng.random((2, *grid)) < 0.05).astype(np.uint8)
    logits, labels = sess.run(["logits", "labels"], {"occupancy": occ})
    if logits.dtype != np.float32 or list(logits.shape) != [2, k, *out]:
        errors.append(f"ran: logits {logits.dtype} {list(logits.shape)}")
    elif labels.dtype != np.uint8 or list(labels.shape) != [2, *out]:
        errors.append(f"ran: labels {labels.dtype} {list(labels.shape)}")
    elif not np.isfinite(logits).all():
        errors.append("ran: non-finite logits")
    elif not np.array_equal(labels, logits.argmax(axis=1).astype(np.uint8)):
        n = int((labels != logits.argmax(axis=1)).sum())
        errors.append(f"ran: labels differ from argmax(logits) at {n} voxels")
    return errors, scale


def check_manifest(directory, files):
    errors = []
    path = os.path.join(directory, "manifest.json")
    if not os.path.exists(path):
        return [f"{path} missing"]
    m = json.load(open(path))
    listed = {g["file"]: g for g in m.get("graphs", [])}
    names = {os.path.basename(f) for f in files}
    if set(listed) != names:
        errors.append(f"manifest lists {sorted(listed)} but the directory holds {sorted(names)}")
    for name, g in listed.items():
        p = os.path.join(directory, name)
        if os.path.exists(p):
            digest = hashlib.sha256(open(p, "rb").read()).hexdigest()
            if g.get("sha256") != digest:
                errors.append(f"{name}: manifest sha256 {g.get('sha256')} != file {digest}")
    if m.get("format") != 1:
        errors.append(f"manifest format {m.get('format')}")
    return errors


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("paths", nargs="+")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--no-run", action="store_true", help="skip the onnxruntime run")
    args = ap.parse_args()
    failed = False
    for p in args.paths:
        files = sorted(glob.glob(os.path.join(p, "*.onnx"))) if os.path.isdir(p) else [p]
        if not files:
            print(f"FAIL {p}: no .onnx files")
            failed = True
            continue
        for f in files:
            errors, scale = check_graph(f, args.threads, not args.no_run)
            print(("ok   " if not errors else "FAIL ") + f + (f" (scale {scale})" if scale else ""))
            for e in errors:
                print("     " + e)
            failed |= bool(errors)
        if os.path.isdir(p):
            errors = check_manifest(p, files)
            print(("ok   " if not errors else "FAIL ") + os.path.join(p, "manifest.json"))
            for e in errors:
                print("     " + e)
            failed |= bool(errors)
    sys.exit(1 if failed else 0)


if __name__ == "__main__":
    main()
