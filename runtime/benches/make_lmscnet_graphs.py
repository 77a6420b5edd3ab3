"""Full-size LMSCNet graphs with random weights, following the LMSC graph contract, for `lmsc-runtime bench`
until the trainer's exporter provides real ones. Speed does not depend on the weight values, so the figures
measured on these carry over; the predictions are meaningless.

The architecture is written from the specification (/work/shared/reference/lmscnet.md section 2): a 2D UNet
over (x, y) with the 32 height slices as channels, and per scale a 3D segmentation head. Each graph holds
only what its scale needs (the 1:8 graph is the encoder plus the 1:8 head).

Usage: $LMSC_PYTHON runtime/benches/make_lmscnet_graphs.py OUT_DIR   (writes lmsc_1_*.onnx + manifest.json)
"""

import json
import os
import sys

import onnx
import torch
from torch import nn

F = 32
NUM_CLASSES = 20
GRID = (256, 256, 32)
FACTORS = {"1_1": 1, "1_2": 2, "1_4": 4, "1_8": 8}


def conv(i, o):
    return nn.Conv2d(i, o, 3, padding=1)


class Head(nn.Module):
    """Conv3d 1->8, three dilated residual branches with BatchNorm, Conv3d 8->20."""

    def __init__(self):
        super().__init__()
        self.conv0 = nn.Conv3d(1, 8, 3, padding=1)
        self.branches = nn.ModuleList()
        for d in (1, 2, 3):
            self.branches.append(
                nn.Sequential(
                    nn.Conv3d(8, 8, 3, padding=d, dilation=d, bias=False),
                    nn.BatchNorm3d(8),
                    nn.ReLU(),
                    nn.Conv3d(8, 8, 3, padding=d, dilation=d, bias=False),
                    nn.BatchNorm3d(8),
                )
            )
        self.classes = nn.Conv3d(8, NUM_CLASSES, 3, padding=1)

    def forward(self, x2d):
        x0 = torch.relu(self.conv0(x2d[:, None]))
        y = sum(b(x0) for b in self.branches)
        return self.classes(torch.relu(y + x0))  # [N, 20, Z, X, Y]


class Lmsc(nn.Module):
    def __init__(self, scale):
        super().__init__()
        self.scale = scale
        r = nn.ReLU()
        self.e1 = nn.Sequential(conv(F, F), r, conv(F, F), r)
        self.e2 = nn.Sequential(nn.MaxPool2d(2), conv(F, 48), r, conv(48, 48), r)
        self.e3 = nn.Sequential(nn.MaxPool2d(2), conv(48, 64), r, conv(64, 64), r)
        self.e4 = nn.Sequential(nn.MaxPool2d(2), conv(64, 80), r, conv(80, 80), r)
        self.out8 = conv(80, F // 8)
        if scale in ("1_4", "1_2", "1_1"):
            self.up8 = nn.ConvTranspose2d(4, 4, 6, 2, 2)
            self.d4 = conv(68, 64)
            self.out4 = conv(64, F // 4)
        if scale in ("1_2", "1_1"):
            self.up4 = nn.ConvTranspose2d(8, 8, 6, 2, 2)
            self.x82 = nn.ConvTranspose2d(4, 4, 4, 4, 0)
            self.d2 = conv(60, 48)
            self.out2 = conv(48, F // 2)
        if scale == "1_1":
            self.up2 = nn.ConvTranspose2d(16, 16, 6, 2, 2)
            self.x41 = nn.ConvTranspose2d(8, 8, 4, 4, 0)
            self.x81 = nn.ConvTranspose2d(4, 4, 8, 8, 0)
            self.d1 = conv(60, F)
        self.head = Head()

    def forward(self, occupancy):
        x = occupancy.to(torch.float32).permute(0, 3, 1, 2)  # [N, Z, X, Y]: height slices as channels
        s1 = self.e1(x)
        s2 = self.e2(s1)
        s4 = self.e3(s2)
        s8 = self.e4(s4)
        o8 = self.out8(s8)
        top = o8
        if self.scale != "1_8":
            o4 = self.out4(torch.relu(self.d4(torch.cat([self.up8(o8), s4], 1))))
            top = o4
        if self.scale in ("1_2", "1_1"):
            o2 = self.out2(torch.relu(self.d2(torch.cat([self.up4(o4), s2, self.x82(o8)], 1))))
            top = o2
        if self.scale == "1_1":
            top = torch.relu(self.d1(torch.cat([self.up2(o2), s1, self.x41(o4), self.x81(o8)], 1)))
        logits = self.head(top).permute(0, 1, 3, 4, 2)  # [N, 20, X, Y, Z], file layout
        labels = torch.argmax(logits, 1).to(torch.uint8)
        return logits, labels


def metadata(scale):
    out = tuple(g // FACTORS[scale] for g in GRID)
    here = os.path.dirname(os.path.abspath(__file__))
    sys.path.insert(0, os.path.join(here, "..", "tests", "fixtures"))
    from make_contract_graph import CLASS_COLORS, CLASS_NAMES, INVERSE_LEARNING_MAP

    return {
        "lmsc.format": "1",
        "lmsc.model": "LMSCNet",
        "lmsc.scale": scale,
        "lmsc.grid_dims": "x".join(map(str, GRID)),
        "lmsc.output_dims": "x".join(map(str, out)),
        "lmsc.voxel_size": "0.2",
        "lmsc.grid_origin": json.dumps([0.0, -25.6, -2.0]),
        "lmsc.num_classes": str(NUM_CLASSES),
        "lmsc.class_names": json.dumps(CLASS_NAMES),
        "lmsc.class_colors": json.dumps(CLASS_COLORS),
        "lmsc.inverse_learning_map": json.dumps(INVERSE_LEARNING_MAP),
        "lmsc.training_run": json.dumps({"weights": "random", "source": "make_lmscnet_graphs.py"}),
    }


def main():
    out_dir = sys.argv[1]
    os.makedirs(out_dir, exist_ok=True)
    torch.manual_seed(0)
    graphs = []
    for scale in ("1_8", "1_4", "1_2", "1_1"):
        model = Lmsc(scale).eval()
        params = sum(p.numel() for p in model.parameters())
        path = os.path.join(out_dir, f"lmsc_{scale}.onnx")
        dummy = torch.zeros((1, *GRID), dtype=torch.uint8)
        torch.onnx.export(
            model, (dummy,), path, input_names=["occupancy"], output_names=["logits", "labels"],
            dynamic_axes={"occupancy": {0: "N"}, "logits": {0: "N"}, "labels": {0: "N"}},
            opset_version=17, dynamo=False,
        )
        m = onnx.load(path)
        onnx.helper.set_model_props(m, metadata(scale))
        m.ir_version = min(m.ir_version, 10)
        onnx.checker.check_model(m)
        onnx.save(m, path)
        graphs.append({"scale": scale, "file": f"lmsc_{scale}.onnx", "params": params})
        print(f"{path}: {params} params")
    manifest = {"format": 1, "model": "LMSCNet", "grid_dims": list(GRID), "num_classes": NUM_CLASSES,
                "graphs": graphs}
    with open(os.path.join(out_dir, "manifest.json"), "w") as f:
        json.dump(manifest, f, indent=2)


if __name__ == "__main__":
    main()
