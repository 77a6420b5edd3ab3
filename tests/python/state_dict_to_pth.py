"""Test helper: wraps a reference-named state dict (the safetensors file `trainer export --format
torch-state-dict` writes) into a .pth laid out like the reference code's checkpoints, after checking that
the keys, shapes and dtypes are what `load_state_dict(strict=True)` on the reference LMSCNet needs.

Usage: $LMSC_PYTHON tests/python/state_dict_to_pth.py STATE_DICT.safetensors OUT.pth GRID_Z [BROKEN.pth]
With BROKEN.pth, also writes a copy without `seg_head_1_1.conv0.weight` there (for the converter's errors).
"""

import collections
import os
import sys

import torch
from safetensors import safe_open

SCRIPTS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..", "scripts")
sys.path.insert(0, SCRIPTS)
import convert_reference_checkpoint as crc  # noqa: E402


def main():
    src, out, f = sys.argv[1], sys.argv[2], int(sys.argv[3])
    broken = sys.argv[4] if len(sys.argv) > 4 else None
    with safe_open(src, framework="np") as st:
        tensors = {k: st.get_tensor(k) for k in st.keys()}
        meta = st.metadata() or {}
    variant = meta.get("lmsc.model", "LMSCNet")
    expected = crc.expected_shapes(variant, f, 20)
    bns = sorted({k[: -len(".running_mean")] for k in expected if k.endswith(".running_mean")})
    want = set(expected) | {b + ".num_batches_tracked" for b in bns}
    if set(tensors) != want:
        raise SystemExit(f"key mismatch: missing {sorted(want - set(tensors))[:5]}, extra {sorted(set(tensors) - want)[:5]}")
    for k, shape in expected.items():
        if tensors[k].shape != shape or tensors[k].dtype.name != "float32":
            raise SystemExit(f"{k}: {tensors[k].dtype} {tensors[k].shape}, expected float32 {shape}")
    for b in bns:
        t = tensors[b + ".num_batches_tracked"]
        if t.dtype.name != "int64" or t.shape != ():
            raise SystemExit(f"{b}.num_batches_tracked: {t.dtype} {t.shape}, expected an int64 scalar")
    sd = collections.OrderedDict((k, torch.from_numpy(tensors[k])) for k in sorted(tensors))
    torch.save(reference_checkpoint(sd), out)
    if broken:
        del sd["seg_head_1_1.conv0.weight"]
        torch.save(reference_checkpoint(sd), broken)


def reference_checkpoint(sd):
    """The dict the reference code's checkpoint.save writes (optimizer and config reduced to stubs)."""
    return {
        "startEpoch": 4,
        "model": sd,
        "optimizer": {"state": {}, "param_groups": [{"lr": 0.0005}]},
        "scheduler": {"last_epoch": 3},
        "config_dict": {"DATASET": "SemanticKITTI"},
    }


if __name__ == "__main__":
    main()
