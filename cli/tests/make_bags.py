"""Writes the test bags of cli/tests/cli_bag.rs with rosbags, an independent writer (no ROS install).

  make_bags.py OUT_DIR SCAN.bin.gz [SCAN.bin.gz ...]

Every scan becomes one sensor_msgs/PointCloud2 message, stamped T0 + STEP * i (header and record time),
with a std_msgs/String message on /chatter between them, so the reader has to pick the cloud topic.
Each bag lays its clouds out differently from the packed x, y, z, intensity of a .bin scan:

  OUT/scans_lz4.bag      ROS 1 (noetic), LZ4 chunks: a Velodyne driver's layout, x y z intensity float32
                         at 0 4 8 16, uint16 ring at 20, point_step 32
  OUT/scans_bz2.bag      ROS 1, bz2 chunks: intensity first, x y z float32 at 4 8 12, point_step 16
  OUT/scans/scans.mcap   ROS 2 (humble) rosbag2 with MCAP storage, CDR: x y z float64 at 0 8 16,
                         intensity float32 at 24, point_step 32
  OUT/two_clouds.bag     ROS 1: the first scan's first 2000 points on /front and its next 2000 on /rear
  OUT/no_cloud.bag       ROS 1: /chatter only;       OUT/no_cloud/no_cloud.mcap: the same in MCAP
  OUT/no_x.bag           ROS 1: clouds whose fields are a, y, z;   OUT/no_x/no_x.mcap: the same in MCAP
  OUT/unclosed.bag       ROS 1: the scans written but the bag never closed (no index, as a killed recorder
                         leaves it)

Prints one line per bag. Any failure raises (non-zero exit), so the Rust test fails loudly.
"""
import gzip
import sys
from pathlib import Path

import numpy as np
from rosbags.rosbag1 import Writer as Writer1
from rosbags.rosbag2 import StoragePlugin
from rosbags.rosbag2 import Writer as Writer2
from rosbags.typesys import Stores, get_typestore

# 2011-10-03 12:00 UTC (the KITTI sequence 00 recording day) plus a fraction, so nanoseconds matter.
T0_NS = 1317643200_000000000 + 123456789
STEP_NS = 103735900

ROS1 = get_typestore(Stores.ROS1_NOETIC)
ROS2 = get_typestore(Stores.ROS2_HUMBLE)
FLOAT32, FLOAT64, UINT16 = 7, 8, 4


def read_scan(path):
    return np.frombuffer(gzip.open(path, "rb").read(), dtype="<f4").reshape(-1, 4)


def velodyne_layout(scan):
    rec = np.zeros(len(scan), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("_p0", "V4"),
                                     ("intensity", "<f4"), ("ring", "<u2"), ("_p1", "V10")])
    assert rec.itemsize == 32
    rec["x"], rec["y"], rec["z"], rec["intensity"] = scan[:, 0], scan[:, 1], scan[:, 2], scan[:, 3]
    rec["ring"] = np.arange(len(scan)) % 64
    fields = [("x", 0, FLOAT32), ("y", 4, FLOAT32), ("z", 8, FLOAT32), ("intensity", 16, FLOAT32),
              ("ring", 20, UINT16)]
    return rec, fields


def intensity_first_layout(scan):
    rec = np.zeros(len(scan), dtype=[("intensity", "<f4"), ("x", "<f4"), ("y", "<f4"), ("z", "<f4")])
    rec["x"], rec["y"], rec["z"], rec["intensity"] = scan[:, 0], scan[:, 1], scan[:, 2], scan[:, 3]
    return rec, [("intensity", 0, FLOAT32), ("x", 4, FLOAT32), ("y", 8, FLOAT32), ("z", 12, FLOAT32)]


def float64_layout(scan):
    rec = np.zeros(len(scan), dtype=[("x", "<f8"), ("y", "<f8"), ("z", "<f8"), ("intensity", "<f4"),
                                     ("_p", "V4")])
    assert rec.itemsize == 32
    rec["x"], rec["y"], rec["z"], rec["intensity"] = scan[:, 0], scan[:, 1], scan[:, 2], scan[:, 3]
    return rec, [("x", 0, FLOAT64), ("y", 8, FLOAT64), ("z", 16, FLOAT64), ("intensity", 24, FLOAT32)]


def no_x_layout(scan):
    rec, fields = velodyne_layout(scan)
    return rec, [("a" if name == "x" else name, off, dt) for name, off, dt in fields]


def cloud(store, ros2, rec, fields, stamp_ns):
    t = store.types
    header = t["std_msgs/msg/Header"]
    time = t["builtin_interfaces/msg/Time"](sec=stamp_ns // 10**9, nanosec=stamp_ns % 10**9)
    hdr = header(stamp=time, frame_id="velodyne") if ros2 else header(seq=7, stamp=time, frame_id="velodyne")
    pf = t["sensor_msgs/msg/PointField"]
    return t["sensor_msgs/msg/PointCloud2"](
        header=hdr, height=1, width=len(rec),
        fields=[pf(name=n, offset=o, datatype=d, count=1) for n, o, d in fields],
        is_bigendian=False, point_step=rec.itemsize, row_step=rec.itemsize * len(rec),
        data=np.frombuffer(rec.tobytes(), dtype=np.uint8), is_dense=False)


def chatter(store, i):
    return store.types["std_msgs/msg/String"](data=f"between scans {i}")


def open_ros1(path, compression):
    w = Writer1(path)
    if compression:
        w.set_compression(compression)
    return w


def ros1_bag(path, clouds, compression=None):
    with open_ros1(path, compression) as w:
        text = w.add_connection("/chatter", "std_msgs/msg/String", typestore=ROS1)
        conns = {}
        for i, (topic, rec, fields) in enumerate(clouds):
            if topic not in conns:
                conns[topic] = w.add_connection(topic, "sensor_msgs/msg/PointCloud2", typestore=ROS1)
            stamp = T0_NS + STEP_NS * i
            w.write(conns[topic], stamp,
                    ROS1.serialize_ros1(cloud(ROS1, False, rec, fields, stamp), "sensor_msgs/msg/PointCloud2"))
            w.write(text, stamp + 1, ROS1.serialize_ros1(chatter(ROS1, i), "std_msgs/msg/String"))
        if not clouds:
            w.write(text, T0_NS, ROS1.serialize_ros1(chatter(ROS1, 0), "std_msgs/msg/String"))
    print(f"{path}: {len(clouds)} clouds")


def unclosed_bag(path, clouds):
    w = Writer1(path)
    w.open()
    conn = w.add_connection("/velodyne_points", "sensor_msgs/msg/PointCloud2", typestore=ROS1)
    for i, (rec, fields) in enumerate(clouds):
        stamp = T0_NS + STEP_NS * i
        w.write(conn, stamp, ROS1.serialize_ros1(cloud(ROS1, False, rec, fields, stamp), "sensor_msgs/msg/PointCloud2"))
    w.abort()
    print(f"{path}: {len(clouds)} clouds, not closed")


def mcap_bag(path, clouds):
    """A rosbag2 directory PATH holding PATH/<name>.mcap."""
    with Writer2(path, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        text = w.add_connection("/chatter", "std_msgs/msg/String", typestore=ROS2)
        conns = {}
        for i, (topic, rec, fields) in enumerate(clouds):
            if topic not in conns:
                conns[topic] = w.add_connection(topic, "sensor_msgs/msg/PointCloud2", typestore=ROS2)
            stamp = T0_NS + STEP_NS * i
            w.write(conns[topic], stamp,
                    ROS2.serialize_cdr(cloud(ROS2, True, rec, fields, stamp), "sensor_msgs/msg/PointCloud2"))
            w.write(text, stamp + 1, ROS2.serialize_cdr(chatter(ROS2, i), "std_msgs/msg/String"))
        if not clouds:
            w.write(text, T0_NS, ROS2.serialize_cdr(chatter(ROS2, 0), "std_msgs/msg/String"))
    print(f"{path}/{Path(path).name}.mcap: {len(clouds)} clouds")


def main():
    out = Path(sys.argv[1])
    scans = [read_scan(p) for p in sys.argv[2:]]
    if not scans:
        sys.exit("make_bags.py: no scans given")
    out.mkdir(parents=True, exist_ok=True)
    topic = "/velodyne_points"
    ros1_bag(out / "scans_lz4.bag", [(topic, *velodyne_layout(s)) for s in scans], Writer1.CompressionFormat.LZ4)
    ros1_bag(out / "scans_bz2.bag", [(topic, *intensity_first_layout(s)) for s in scans],
             Writer1.CompressionFormat.BZ2)
    mcap_bag(out / "scans", [(topic, *float64_layout(s)) for s in scans])
    first = scans[0]
    ros1_bag(out / "two_clouds.bag",
             [("/front", *velodyne_layout(first[:2000])), ("/rear", *velodyne_layout(first[2000:4000]))])
    ros1_bag(out / "no_cloud.bag", [])
    mcap_bag(out / "no_cloud", [])
    ros1_bag(out / "no_x.bag", [(topic, *no_x_layout(first[:1000]))])
    mcap_bag(out / "no_x", [(topic, *no_x_layout(first[:1000]))])
    unclosed_bag(out / "unclosed.bag", [velodyne_layout(s) for s in scans])


if __name__ == "__main__":
    main()
