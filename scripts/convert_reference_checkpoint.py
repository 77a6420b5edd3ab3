"""Converts a checkpoint saved by the reference PyTorch LMSCNet code into a trainer checkpoint.

The reference saves `torch.save({'startEpoch': e + 1, 'model': state_dict, 'optimizer': ..., ...})`; the
trainer reads NAME.safetensors (every parameter and BatchNorm running statistic under its state-dict key,
float32) with NAME.json beside it (model config and training state). `num_batches_tracked` buffers are
dropped: the trainer's BatchNorm (momentum 0.1) never reads them.

Every key the architecture needs must be present with the right shape; anything else is an error, so a
checkpoint of another model or grid height never converts silently.

Usage:
  $LMSC_PYTHON scripts/convert_reference_checkpoint.py IN.pth OUT.safetensors \
      [--variant LMSCNet|LMSCNet-SS] [--grid 256x256x32] [--num-classes 20] [--unsafe-load]
Then: trainer export --checkpoint OUT.safetensors --out models/
"""

import argparse
import json
import os
import sys
import tempfile

import numpy as np
import torch
from safetensors.numpy import save as safetensors_bytes

VARIANTS = ("LMSCNet", "LMSCNet-SS")
BN_LEAVES = ("weight", "bias", "running_mean", "running_var")


def conv(shape_out, shape_in, k, dims=2, bias=True):
    spec = {"weight": (shape_out, shape_in) + (k,) * dims}
    if bias:
        spec["bias"] = (shape_out,)
    return spec


def deconv(c, k):
    # PyTorch ConvTranspose2d weight: [in, out, k, k].
    return {"weight": (c, c, k, k), "bias": (c,)}


def head(classes, planes=8):
    spec = {"conv0." + k: v for k, v in conv(planes, 1, 3, dims=3).items()}
    for i in range(3):
        spec[f"conv1.{i}.weight"] = (planes, planes, 3, 3, 3)
        spec[f"conv2.{i}.weight"] = (planes, planes, 3, 3, 3)
        for bn in ("bn1", "bn2"):
            for leaf in BN_LEAVES:
                spec[f"{bn}.{i}.{leaf}"] = (planes,)
    spec.update({"conv_classes." + k: v for k, v in conv(classes, planes, 3, dims=3).items()})
    return spec


def expected_shapes(variant, f, classes):
    """State-dict key -> shape of the reference LMSCNet (lmscnet.md section 2) for grid height f."""
    c1, c2, c3, c4 = f, int(f * 1.5), 2 * f, int(f * 2.5)
    o8, o4, o2 = f // 8, f // 4, f // 2
    modules = {
        "Encoder_block1.0": conv(c1, f, 3),
        "Encoder_block1.2": conv(c1, c1, 3),
        "Encoder_block2.1": conv(c2, c1, 3),
        "Encoder_block2.3": conv(c2, c2, 3),
        "Encoder_block3.1": conv(c3, c2, 3),
        "Encoder_block3.3": conv(c3, c3, 3),
        "Encoder_block4.1": conv(c4, c3, 3),
        "Encoder_block4.3": conv(c4, c4, 3),
        "conv_out_scale_1_8": conv(o8, c4, 3),
        "deconv1_8": deconv(o8, 6),
        "conv1_4": conv(c3, o8 + c3, 3),
        "conv_out_scale_1_4": conv(o4, c3, 3),
        "deconv1_4": deconv(o4, 6),
        "deconv_1_8__1_2": deconv(o8, 4),
        "conv1_2": conv(c2, o4 + c2 + o8, 3),
        "conv_out_scale_1_2": conv(o2, c2, 3),
        "deconv1_2": deconv(o2, 6),
        "deconv_1_4__1_1": deconv(o4, 4),
        "deconv_1_8__1_1": deconv(o8, 8),
        "conv1_1": conv(c1, o2 + c1 + o4 + o8, 3),
    }
    heads = ["seg_head_1_1"] + (["seg_head_1_8", "seg_head_1_4", "seg_head_1_2"] if variant == "LMSCNet" else [])
    for h in heads:
        modules[h] = head(classes)
    return {f"{m}.{k}": tuple(v) for m, spec in modules.items() for k, v in spec.items()}


def parse_grid(text):
    parts = text.replace(",", "x").split("x")
    try:
        dims = [int(p) for p in parts]
    except ValueError:
        dims = []
    if len(dims) != 3 or any(d <= 0 or d % 8 for d in dims):
        raise SystemExit(f"--grid {text!r}: expected three positive multiples of 8 like 256x256x32")
    return dims


def load_state_dict(path, unsafe):
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=not unsafe)
    except FileNotFoundError:
        raise SystemExit(f"{path}: no such file")
    except Exception as e:  # noqa: BLE001 - torch raises many types; all mean "cannot read"
        hint = "" if unsafe else (
            " If it is a trusted reference checkpoint whose 'config_dict' holds non-tensor objects, rerun "
            "with --unsafe-load (this runs pickle code from the file)."
        )
        raise SystemExit(f"{path}: cannot read it as a PyTorch checkpoint: {e}.{hint}")
    if isinstance(ckpt, dict) and "model" in ckpt and isinstance(ckpt["model"], dict):
        sd, extra = ckpt["model"], ckpt
    elif isinstance(ckpt, dict) and ckpt and all(torch.is_tensor(v) for v in ckpt.values()):
        sd, extra = ckpt, {}
    else:
        keys = list(ckpt)[:8] if isinstance(ckpt, dict) else type(ckpt).__name__
        raise SystemExit(
            f"{path}: expected a reference checkpoint (a dict whose 'model' entry is the state_dict), "
            f"found {keys}"
        )
    # nn.DataParallel prefixes every key with "module.".
    if sd and all(k.startswith("module.") for k in sd):
        sd = {k[len("module."):]: v for k, v in sd.items()}
    return sd, extra


def convert(args):
    sd, extra = load_state_dict(args.input, args.unsafe_load)
    grid = parse_grid(args.grid)
    variant = args.variant or ("LMSCNet" if any(k.startswith("seg_head_1_8.") for k in sd) else "LMSCNet-SS")
    f = grid[2]
    first = sd.get("Encoder_block1.0.weight")
    if first is not None and tuple(first.shape)[1] != f:
        raise SystemExit(
            f"{args.input}: Encoder_block1.0 takes {tuple(first.shape)[1]} height slices but --grid {args.grid} "
            f"has height {f}; pass the grid the model was trained on"
        )
    expected = expected_shapes(variant, f, args.num_classes)

    problems = []
    for key, shape in expected.items():
        if key not in sd:
            problems.append(f"missing {key} (expected shape {list(shape)})")
        elif tuple(sd[key].shape) != shape:
            problems.append(f"{key}: shape {list(sd[key].shape)}, expected {list(shape)}")
    unexpected = sorted(k for k in sd if k not in expected and not k.endswith(".num_batches_tracked"))
    problems += [f"unexpected key {k} (shape {list(sd[k].shape)})" for k in unexpected]
    if problems:
        shown = "\n  ".join(problems[:20]) + ("" if len(problems) <= 20 else f"\n  ... {len(problems) - 20} more")
        raise SystemExit(
            f"{args.input} does not match {variant} on a {'x'.join(map(str, grid))} grid with "
            f"{args.num_classes} classes:\n  {shown}\n"
            "Check --variant, --grid (its height is the network's channel count) and --num-classes."
        )
    bad_var = [k for k in expected if k.endswith("running_var") and bool((sd[k] < 0).any())]
    if bad_var:
        raise SystemExit(f"{args.input}: negative BatchNorm running_var in {bad_var[:3]}: corrupt checkpoint")

    tensors = {k: sd[k].detach().to(torch.float32).contiguous().numpy() for k in expected}
    nonfinite = [k for k, v in tensors.items() if not np.isfinite(v).all()]
    if nonfinite:
        raise SystemExit(f"{args.input}: non-finite values in {nonfinite[:3]}: refusing to convert")

    start_epoch = extra.get("startEpoch")
    epoch = int(start_epoch) - 1 if isinstance(start_epoch, int) and start_epoch > 0 else 0
    lr = 0.001
    opt = extra.get("optimizer")
    if isinstance(opt, dict) and opt.get("param_groups"):
        lr = float(opt["param_groups"][0].get("lr", lr))
    meta = {
        "format": 1,
        "model": {
            "grid": {"x": grid[0], "y": grid[1], "z": grid[2]},
            "num_classes": args.num_classes,
            "variant": variant,
        },
        "epoch": epoch,
        "lr": lr,
        "best_miou": 0.0,
        "best_epoch": 0,
        "run": {
            "source": "reference LMSCNet checkpoint",
            "converted_from": os.path.abspath(args.input),
            "reference_start_epoch": start_epoch if isinstance(start_epoch, int) else None,
        },
    }
    out = args.output
    if not out.endswith(".safetensors"):
        raise SystemExit(f"{out}: the output must end in .safetensors (the trainer reads NAME.safetensors + NAME.json)")
    os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)
    # Weights first, then the JSON: a reader that finds the JSON always finds complete weights.
    write_atomic(out, safetensors_bytes(tensors, metadata={"format": "pt"}))
    write_atomic(out[: -len(".safetensors")] + ".json", (json.dumps(meta, indent=2) + "\n").encode())
    dropped = sum(1 for k in sd if k.endswith(".num_batches_tracked"))
    print(f"{variant} {'x'.join(map(str, grid))}: {len(tensors)} tensors -> {out} "
          f"(dropped {dropped} num_batches_tracked), epoch {epoch}")


def write_atomic(path, data):
    """Writes `data` (bytes) to `path` through a temporary file in the same directory and a rename, so
    that a crash or a full disk never leaves a partial checkpoint where the trainer would read it."""
    directory = os.path.dirname(os.path.abspath(path))
    fd, tmp = tempfile.mkstemp(prefix="." + os.path.basename(path) + ".", suffix=".tmp", dir=directory)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("input", help="reference checkpoint (.pth)")
    ap.add_argument("output", help="trainer checkpoint to write (.safetensors; the .json goes beside it)")
    ap.add_argument("--variant", choices=VARIANTS, help="default: LMSCNet if seg_head_1_8 is present")
    ap.add_argument("--grid", default="256x256x32", help="input grid XxYxZ the model was trained on")
    ap.add_argument("--num-classes", type=int, default=20)
    ap.add_argument("--unsafe-load", action="store_true",
                    help="allow pickled Python objects in the checkpoint (trusted files only)")
    convert(ap.parse_args())


if __name__ == "__main__":
    main()
