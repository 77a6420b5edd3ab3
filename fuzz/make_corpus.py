"""Writes the seed corpus of the fuzz targets, fuzz/corpus/TARGET/, from real files: a slice of a
SemanticKITTI scan (sequence 00 of the shared mini set), its poses and calibration, the shipped
models' manifest, tuning and lmsc.* metadata, the golden .npy fixtures, and small bags written by
cli/tests/make_bags.py. Run once with the venv of scripts/setup.sh:

  .lmsc/venv/bin/python fuzz/make_corpus.py /work/shared/data/semantickitti-mini

The corpus is committed (under 2 MB); runtime/tests/fuzz_corpus.rs and cli/tests/fuzz_corpus.rs replay it.
"""
import gzip
import json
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
    n = len(points) // point_step
    b += struct.pack("<IIIIB", point_step, point_step * n, n, 1, flags)
    return bytes(b) + points


def pointcloud2_seeds(points):
    put("pointcloud2", "xyzi_f32.bin", pointcloud2_seed(
        points.tobytes(), [("x", 0, 7), ("y", 4, 7), ("z", 8, 7), ("intensity", 12, 7)], 16))
    f64 = np.zeros(len(points), dtype=[("x", "<f8"), ("y", "<f8"), ("z", "<f8")])
    f64["x"], f64["y"], f64["z"] = points[:, 0], points[:, 1], points[:, 2]
    put("pointcloud2", "xyz_f64.bin", pointcloud2_seed(f64.tobytes(), [("x", 0, 8), ("y", 8, 8), ("z", 16, 8)], 24))
    be = points[:, :3].astype(">f4")
    put("pointcloud2", "xyz_be.bin", pointcloud2_seed(be.tobytes(), [("x", 0, 7), ("y", 4, 7), ("z", 8, 7)], 12, 1))


def capi_pointcloud2_seed(points, fields, point_step, flags=0, pose=None):
    """capi/src/fuzzing.rs's layout: field count, per field a name length (< 16), the name, offset,
    datatype, count; steps, dims, flags (bit 2: 16 doubles of pose follow), data."""
    b = bytearray([len(fields)])
    for name, off, dt in fields:
        b += bytes([len(name)]) + name.encode() + struct.pack("<IBI", off, dt, 1)
    if pose is not None:
        flags |= 4
    n = len(points) // point_step
    b += struct.pack("<IIIIB", point_step, point_step * n, n, 1, flags)
    if pose is not None:
        b += np.asarray(pose, dtype="<f8").tobytes()
    return bytes(b) + points


def capi_seeds(points):
    xyzi = [("x", 0, 7), ("y", 4, 7), ("z", 8, 7), ("intensity", 12, 7)]
    put("capi_pointcloud2", "xyzi_f32.bin", capi_pointcloud2_seed(points.tobytes(), xyzi, 16))
    # A yaw of 90 degrees and a lift: the pose path.
    pose = [0, -1, 0, 1.5, 1, 0, 0, 0, 0, 0, 1, 1.73, 0, 0, 0, 1]
    put("capi_pointcloud2", "xyzi_posed.bin", capi_pointcloud2_seed(points.tobytes(), xyzi, 16, pose=pose))
    be = points[:, :3].astype(">f4")
    put("capi_pointcloud2", "xyz_be.bin",
        capi_pointcloud2_seed(be.tobytes(), [("x", 0, 7), ("y", 4, 7), ("z", 8, 7)], 12, 1))


def one_branch(native, extra=None):
    """A `lmsc.native` with its head cut to the first ASPP branch (and `extra`'s keys added): every
    kind of record the parser reads, smaller, so the fuzzer runs more inputs. Still a spec the
    kernels accept."""
    spec = json.loads(native)
    spec.update(extra or {})
    head = spec["head"]
    head["dilations"] = head["dilations"][:1]
    head["conv1"] = head["conv1"][:1]
    head["conv2"] = head["conv2"][:1]
    return json.dumps(spec, separators=(",", ":")).encode()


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
    # The cloud entries voxelize into a 32 x 256 x 8 grid (6.4 m ahead, the ground near the car):
    # half the points from there, so the seeds reach the voxel votes, half spread out.
    near = scan[(scan[:, 0] > 2.8) & (scan[:, 0] < 6.2) & (np.abs(scan[:, 1]) < 3.0)
                & (scan[:, 2] > -1.9) & (scan[:, 2] < -1.3)]
    cloud = np.concatenate([near[:: max(1, len(near) // 16)][:16], points[:16]])
    capi_seeds(cloud)
    pointcloud2_seeds(cloud)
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
    # 16 x 16 x 16 crops of a real input grid and its invalid mask, where the scan hit most (a
    # full-size seed would make every input a 262 KB parse; the KITTI dims stay covered by the
    # ordinary tests, which read the real files).
    vox = seq / "voxels"
    occ = np.unpackbits(np.fromfile(vox / "000000.bin", dtype=np.uint8)).reshape(256, 256, 32)
    inv = np.unpackbits(np.fromfile(vox / "000000.invalid", dtype=np.uint8)).reshape(256, 256, 32)
    counts = occ.reshape(16, 16, 16, 16, 2, 16).sum(axis=(1, 3, 5))
    bx, by, bz = np.unravel_index(np.argmax(counts), counts.shape)
    crop = np.s_[bx * 16:(bx + 1) * 16, by * 16:(by + 1) * 16, bz * 16:(bz + 1) * 16]
    dims16 = bytes([15, 15, 15])
    put("voxel", "real_crop.bin", dims16 + np.packbits(occ[crop].ravel()).tobytes())
    put("voxel", "real_crop.invalid", dims16 + np.packbits(inv[crop].ravel()).tobytes())
    put("poses", "poses.txt", b"".join((seq / "poses.txt").read_bytes().splitlines(True)[:4]))
    put("poses", "calib.txt", (seq / "calib.txt").read_bytes())
    put("manifest", "manifest.json", (ROOT / "models/manifest.json").read_bytes())
    put("tuning", "tuning.json", (ROOT / "models/tuning.json").read_bytes())
    m = onnx.load(str(ROOT / "models/lmsc_1_8.onnx"))
    meta = {p.key: p.value for p in m.metadata_props}
    lines = "".join(f"{k}={v.replace(chr(10), chr(92) + 'n')}\n" for k, v in meta.items()
                    if k.startswith("lmsc.") and k != "lmsc.native")
    put("contract", "lmsc_1_8.txt", lines.encode())
    # The golden tiny-grid model's spec (its stem is 15x smaller than the shipped one's) with the
    # shipped graph's int8 ranges: 50 KB instead of the shipped 180 KB.
    golden = onnx.load(str(ROOT / "tests/fixtures/golden/lmsc_1_8.onnx"))
    tiny = {p.key: p.value for p in golden.metadata_props}["lmsc.native"]
    shipped = json.loads(meta["lmsc.native"])
    put("native_spec", "golden_one_branch.json",
        one_branch(tiny, {k: shipped[k] for k in ("ranges", "int8_float") if k in shipped}))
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
