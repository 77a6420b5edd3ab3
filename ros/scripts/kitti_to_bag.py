#!/usr/bin/python3
"""SemanticKITTI velodyne scans (+ times.txt) -> a rosbag of sensor_msgs/PointCloud2 at the recorded stamps.

Laid out as a Velodyne driver publishes: x, y, z, intensity float32 at offsets 0, 4, 8, 16, a uint16 ring
at 20 when the scan order gives it (KITTI stores a scan ring by ring, each starting at the front),
point_step 32 with padding, height 1, is_dense false.

  kitti_to_bag.py --out scans.bag sequences/00/velodyne [--times sequences/00/times.txt]
  kitti_to_bag.py --out scans.bag 000000.bin 000005.bin.gz          # no times: 10 Hz
"""
import argparse
import gzip
import math
import os
import sys

import numpy as np
import rosbag
import rospy
from sensor_msgs.msg import PointCloud2, PointField

# Stamp of times.txt's 0.0: 2011-10-03 12:00 UTC (the KITTI odometry recordings' day); ROS rejects time 0.
DEFAULT_T0 = 1317643200.0


def read_scan(path):
    raw = gzip.open(path, "rb").read() if path.endswith(".gz") else open(path, "rb").read()
    if len(raw) % 16:
        raise ValueError(f"{path}: {len(raw)} bytes is not a KITTI scan (4 float32 per point)")
    return np.frombuffer(raw, dtype="<f4").reshape(-1, 4)


def rings(xyz, expected=64):
    """Ring index per point from the scan order, or None when it does not give `expected` rings.

    A KITTI scan is stored ring by ring, each sweeping counter-clockwise from the front; a ring starts
    where consecutive points step from the front-right quadrant (x > 0, y < 0) into the front-left one."""
    x, y = xyz[:, 0], xyz[:, 1]
    starts = np.flatnonzero(((x[:-1] > 0) & (y[:-1] < 0)) & ((x[1:] > 0) & (y[1:] >= 0))) + 1
    if len(starts) + 1 != expected:
        return None
    ring = np.zeros(len(xyz), dtype="<u2")
    for s in starts:
        ring[s:] += 1
    return ring


def to_msg(scan, stamp, frame_id, seq):
    ring = rings(scan[:, :3])
    n = len(scan)
    rec = np.zeros(n, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("_p0", "V4"), ("intensity", "<f4"),
                             ("ring", "<u2"), ("_p1", "V10")])
    assert rec.itemsize == 32
    rec["x"], rec["y"], rec["z"], rec["intensity"] = scan[:, 0], scan[:, 1], scan[:, 2], scan[:, 3]
    fields = [PointField(name, off, PointField.FLOAT32, 1) for name, off in
              (("x", 0), ("y", 4), ("z", 8), ("intensity", 16))]
    if ring is not None:
        rec["ring"] = ring
        fields.append(PointField("ring", 20, PointField.UINT16, 1))
    msg = PointCloud2()
    msg.header.seq = seq
    msg.header.stamp = stamp
    msg.header.frame_id = frame_id
    msg.height, msg.width = 1, n
    msg.fields = fields
    msg.is_bigendian = False
    msg.point_step, msg.row_step = 32, 32 * n
    msg.is_dense = False
    msg.data = rec.tobytes()
    return msg, ring is not None


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("inputs", nargs="+", help="a velodyne directory or .bin / .bin.gz scans")
    ap.add_argument("--out", required=True, help="the bag to write")
    ap.add_argument("--times", help="times.txt (seconds per scan of the whole sequence, indexed by frame number)")
    ap.add_argument("--hz", type=float, default=10.0, help="scan rate when there is no times.txt (default 10)")
    ap.add_argument("--t0", type=float, default=DEFAULT_T0, help="epoch seconds of times.txt's 0")
    ap.add_argument("--loop", type=int, default=1,
                    help="write the scans N times over, stamped 1/hz apart (benchmarks; ignores --times)")
    ap.add_argument("--topic", default="/velodyne_points")
    ap.add_argument("--frame-id", default="velodyne")
    a = ap.parse_args()

    scans = []
    for p in a.inputs:
        if os.path.isdir(p):
            scans += sorted(os.path.join(p, f) for f in os.listdir(p) if f.endswith((".bin", ".bin.gz")))
        else:
            scans.append(p)
    if not scans:
        sys.exit("kitti_to_bag: no scans given")
    times = None
    if a.times:
        times = [float(l) for l in open(a.times) if l.strip()]
    if a.loop > 1:
        scans, times = scans * a.loop, None
    with rosbag.Bag(a.out, "w") as bag:
        for i, path in enumerate(scans):
            frame = int(os.path.basename(path).split(".")[0]) if a.loop == 1 else i
            if times is not None:
                if frame >= len(times):
                    sys.exit(f"kitti_to_bag: {a.times} has no time for frame {frame}")
                t = a.t0 + times[frame]
            else:
                t = a.t0 + frame / a.hz
            stamp = rospy.Time.from_sec(t)
            msg, has_ring = to_msg(read_scan(path), stamp, a.frame_id, i)
            bag.write(a.topic, msg, stamp)
            print(f"{path}: {msg.width} points at {t:.6f}{'' if has_ring else ' (no ring field: scan order unclear)'}")
    print(f"wrote {len(scans)} scans to {a.out} on {a.topic}")


if __name__ == "__main__":
    main()
