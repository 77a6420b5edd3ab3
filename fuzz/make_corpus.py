"""Writes the seed corpus of the fuzz targets, fuzz/corpus/TARGET/, from real files: a slice of a
SemanticKITTI scan (sequence 00 of the shared mini set), its poses and calibration, the shipped
models' manifest, tuning and lmsc.* metadata, the golden .npy fixtures, and small bags written by
cli/tests/make_bags.py. Run once with the venv of scripts/setup.sh:

  .lmsc/venv/bin/python fuzz/make_corpus.py /work/shared/data/semantickitti-mini

The corpus is committed (under 2 MB); runtime/tests/fuzz_corpus.rs and cli/tests/fuzz_corpus.rs replay it.
"""
import gzip
import struct
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import onnx

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "fuzz" / "corpus"


def put(target, name, data):
    d = OUT / target
    d.mkdir(parents=True, exist_ok=True)
    (d / name).write_bytes(data)


def lzf_literals(raw):
    """LZF with literal runs only (control byte n < 32: n + 1 literal bytes): valid, if not small."""
    out = bytearray()
    for i in range(0, len(raw), 32):
        chunk = raw[i:i + 32]
        out.append(len(chunk) - 1)
        out += chunk
    return bytes(out)


def pcd_files(points):
    n = len(points)
    head = ("# .PCD v0.7\nVERSION 0.7\nFIELDS x y z intensity\nSIZE 4 4 4 4\nTYPE F F F F\n"
            f"COUNT 1 1 1 1\nWIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\n")
    ascii_body = "".join(" ".join(f"{v:.4f}" for v in p) + "\n" for p in points)
    put("pcd", "ascii.pcd", (head + "DATA ascii\n" + ascii_body).encode())
    put("pcd", "binary.pcd", (head + "DATA binary\n").encode() + points.astype("<f4").tobytes())
    soa = np.ascontiguousarray(points.astype("<f4").T).tobytes()
    comp = lzf_literals(soa)
    put("pcd", "binary_compressed.pcd",
        (head + "DATA binary_compressed\n").encode() + struct.pack("<II", len(comp), len(soa)) + comp)


def pointcloud2_seed(points, fields, point_step, flags=0):
    """The fuzz entry's layout: field count, 10 bytes a field, steps, dims, flags, data."""
    names = {"x": 0, "y": 1, "z": 2, "intensity": 3}
    b = bytearray([len(fields)])
    for name, off, dt in fields:
        b += struct.pack("<BIBI", names[name], off, dt, 1)
    b += struct.pack("<IIIIB", point_step, point_step * len(points), len(points), 1, flags)
    return bytes(b) + points


def main(mini):
    seq = Path(mini) / "sequences" / "00"
    scan = np.fromfile(seq / "velodyne" / "000000.bin", dtype="<f4").reshape(-1, 4)
    # Points spread over the scan, so some land in the grid.
    points = scan[:: len(scan) // 64][:64]
    put("velodyne", "scan64.bin", points.tobytes())
    put("velodyne", "scan3.bin", points[:3].tobytes())
    labels = np.fromfile(seq / "labels" / "000000.label", dtype="<u4")[:: len(scan) // 64][:64]
    put("velodyne", "labels64.label", labels.tobytes())
    pcd_files(points[:16])
    put("pointcloud2", "xyzi_f32.bin", pointcloud2_seed(
        points.tobytes(), [("x", 0, 7), ("y", 4, 7), ("z", 8, 7), ("intensity", 12, 7)], 16))
    f64 = np.zeros(len(points), dtype=[("x", "<f8"), ("y", "<f8"), ("z", "<f8")])
    f64["x"], f64["y"], f64["z"] = points[:, 0], points[:, 1], points[:, 2]
    put("pointcloud2", "xyz_f64.bin", pointcloud2_seed(f64.tobytes(), [("x", 0, 8), ("y", 8, 8), ("z", 16, 8)], 24))
    be = points[:, :3].astype(">f4")
    put("pointcloud2", "xyz_be.bin", pointcloud2_seed(be.tobytes(), [("x", 0, 7), ("y", 4, 7), ("z", 8, 7)], 12, 1))
    for f in ["input.npy", "expected_logits_1_8.npy"]:
        put("npy", f, (ROOT / "tests/fixtures/golden" / f).read_bytes())
    with tempfile.TemporaryDirectory() as t:
        for dt, name in [("<u2", "u16.npy"), ("u1", "u8.npy"), ("<f4", "f32_2x3.npy")]:
            np.save(Path(t) / name, np.arange(6, dtype=dt).reshape(2, 3))
            put("npy", name, (Path(t) / name).read_bytes())
    # Voxel files: 3 bytes of dims (8 x 8 x 4 here), then the file.
    dims = bytes([7, 7, 3])
    occ = np.zeros(256, dtype=np.uint8)
    occ[::3] = 1
    put("voxel", "small.bin", dims + np.packbits(occ).tobytes())
    put("voxel", "small.label", dims + (np.arange(256) % 260).astype("<u2").tobytes())
    real = seq / "voxels" / "000000.bin"
    if real.exists():
        put("voxel", "kitti.bin", dims + real.read_bytes())
    put("poses", "poses.txt", b"".join((seq / "poses.txt").read_bytes().splitlines(True)[:4]))
    put("poses", "calib.txt", (seq / "calib.txt").read_bytes())
    put("manifest", "manifest.json", (ROOT / "models/manifest.json").read_bytes())
    put("tuning", "tuning.json", (ROOT / "models/tuning.json").read_bytes())
    m = onnx.load(str(ROOT / "models/lmsc_1_8.onnx"))
    meta = {p.key: p.value for p in m.metadata_props}
    lines = "".join(f"{k}={v.replace(chr(10), chr(92) + 'n')}\n" for k, v in meta.items()
                    if k.startswith("lmsc.") and k != "lmsc.native")
    put("contract", "lmsc_1_8.txt", lines.encode())
    put("native_spec", "lmsc_1_8.json", meta["lmsc.native"].encode())
    bags(points)


def bags(points):
    with tempfile.TemporaryDirectory() as t:
        t = Path(t)
        scans = []
        for i in range(2):
            p = t / f"{i}.bin.gz"
            p.write_bytes(gzip.compress(points[i * 16:(i + 1) * 16].tobytes()))
            scans.append(str(p))
        subprocess.run([sys.executable, str(ROOT / "cli/tests/make_bags.py"), str(t / "out")] + scans,
                       check=True, stdout=subprocess.DEVNULL)
        out = t / "out"
        for name in ["scans_lz4.bag", "scans_bz2.bag", "no_x.bag", "unclosed.bag", "no_cloud.bag"]:
            put("bag_ros1", name, (out / name).read_bytes())
        for mcap in out.rglob("*.mcap"):
            put("bag_mcap", mcap.name, mcap.read_bytes())
        from rosbags.rosbag1 import Reader
        with Reader(out / "scans_bz2.bag") as r:
            for conn, _, raw in r.messages():
                if conn.msgtype == "sensor_msgs/msg/PointCloud2":
                    put("bag_cloud", "ros1_cloud.bin", raw)
                    break
        from rosbags.rosbag2 import Reader as Reader2
        with Reader2(out / "scans") as r:
            for conn, _, raw in r.messages():
                if conn.msgtype == "sensor_msgs/msg/PointCloud2":
                    put("bag_cloud", "cdr_cloud.bin", raw)
                    break


if __name__ == "__main__":
    main(sys.argv[1])
