#!/usr/bin/python3
"""Checks ros/scripts/kitti_to_bag.py --times on the two real fixture scans (frames 000000 and 000005).

Each message must be stamped t0 + times.txt[frame] (header and bag record time alike; the frame number
comes from the file name, not the position on the command line), and laid out as a Velodyne driver
publishes: x, y, z, intensity float32 at 0, 4, 8, 16, a uint16 ring at 20 when present, point_step 32,
height 1, holding the scan's own values. A times.txt without a line for a scan's frame must be refused.

Needs ROS 1's Python packages (rosbag, rospy, sensor_msgs) and numpy; where they are absent it prints
"ros group: kitti_to_bag --times: NOT RUN: ..." and exits 0, like ros/test/e2e.sh.
Exit status 0 on success; every failure says what differed.
"""
import gzip
import os
import subprocess
import sys
import tempfile
from decimal import Decimal

WHAT = "ros group: kitti_to_bag --times"
try:
    import numpy as np
    import rosbag
    from sensor_msgs.msg import PointField
except ImportError as e:
    print(f"{WHAT}: NOT RUN: {e} (apt-get install python3-rosbag python3-sensor-msgs python3-numpy)")
    sys.exit(0)

ROOT = os.path.abspath(os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", ".."))
SCRIPT = os.path.join(ROOT, "ros", "scripts", "kitti_to_bag.py")
FIXTURES = os.path.join(ROOT, "runtime", "tests", "fixtures", "semantickitti")
FRAMES = ("000000", "000005")
# The first six lines of SemanticKITTI sequence 00's times.txt (seconds, as the dataset writes them).
TIMES = ["0.000000e+00", "1.037359e-01", "2.073381e-01", "3.110752e-01", "4.146917e-01", "5.184302e-01"]
# kitti_to_bag.py's default --t0 (2011-10-03 12:00 UTC), written out here so that a changed default fails.
T0 = Decimal("1317643200")
# A float64 of ~1.3e9 s resolves ~0.24 us; times.txt itself has 1 us steps, frames are ~100 ms apart.
TOLERANCE_NS = 1000


def fail(msg):
    print(f"{WHAT}: FAIL: {msg}", flush=True)
    sys.exit(1)


def convert(tmp, bag, times_lines):
    times = os.path.join(tmp, "times.txt")
    with open(times, "w") as f:
        f.write("".join(line + "\n" for line in times_lines))
    scans = [os.path.join(FIXTURES, f + ".bin.gz") for f in FRAMES]
    return subprocess.run([sys.executable, SCRIPT, "--out", bag, "--times", times, *scans],
                          capture_output=True, text=True)


def check_layout(msg, frame):
    scan = np.frombuffer(gzip.open(os.path.join(FIXTURES, frame + ".bin.gz")).read(), dtype="<f4").reshape(-1, 4)
    n = len(scan)
    fields = [(f.name, f.offset, f.datatype, f.count) for f in msg.fields]
    want = [("x", 0, PointField.FLOAT32, 1), ("y", 4, PointField.FLOAT32, 1), ("z", 8, PointField.FLOAT32, 1),
            ("intensity", 16, PointField.FLOAT32, 1)]
    has_ring = len(fields) == 5 and fields[4] == ("ring", 20, PointField.UINT16, 1)
    if fields[:4] != want or not (len(fields) == 4 or has_ring):
        fail(f"{frame}: fields {fields}, expected {want} (+ ring at 20, uint16)")
    if (msg.height, msg.width, msg.point_step, msg.row_step) != (1, n, 32, 32 * n):
        fail(f"{frame}: height/width/point_step/row_step {msg.height}/{msg.width}/{msg.point_step}/"
             f"{msg.row_step}, expected 1/{n}/32/{32 * n}")
    if msg.is_bigendian or msg.is_dense or len(msg.data) != 32 * n:
        fail(f"{frame}: is_bigendian {msg.is_bigendian}, is_dense {msg.is_dense}, {len(msg.data)} data bytes")
    rec = np.frombuffer(bytes(msg.data), dtype=np.dtype({"names": ["x", "y", "z", "intensity", "ring"],
                                                         "formats": ["<f4"] * 4 + ["<u2"],
                                                         "offsets": [0, 4, 8, 16, 20], "itemsize": 32}))
    for i, name in enumerate(("x", "y", "z", "intensity")):
        if not np.array_equal(rec[name], scan[:, i]):
            fail(f"{frame}: field {name} differs from the scan's values")
    if has_ring:
        ring = rec["ring"]
        steps = np.diff(ring.astype(np.int32))
        if ring[0] != 0 or ring[-1] != 63 or not np.all((steps == 0) | (steps == 1)):
            fail(f"{frame}: ring runs {ring[0]}..{ring[-1]} with steps {sorted(set(steps.tolist()))}, "
                 "expected 0..63 in scan order")
    return has_ring


def main():
    with tempfile.TemporaryDirectory() as tmp:
        bag = os.path.join(tmp, "scans.bag")
        r = convert(tmp, bag, TIMES)
        if r.returncode != 0:
            fail(f"kitti_to_bag.py exited {r.returncode}:\n{r.stdout}{r.stderr}")
        with rosbag.Bag(bag) as b:
            got = list(b.read_messages())
        if [topic for topic, _, _ in got] != ["/velodyne_points"] * len(FRAMES):
            fail(f"topics {[topic for topic, _, _ in got]}, expected /velodyne_points once per scan")
        rings = []
        for (_, msg, t), frame in zip(got, FRAMES):
            want_ns = int((T0 + Decimal(TIMES[int(frame)])) * 1_000_000_000)
            for what, stamp in (("header stamp", msg.header.stamp), ("bag time", t)):
                if abs(stamp.to_nsec() - want_ns) > TOLERANCE_NS:
                    fail(f"{frame}: {what} {stamp.to_nsec()} ns, expected t0 + times.txt[{int(frame)}] = {want_ns} ns")
            if msg.header.frame_id != "velodyne":
                fail(f"{frame}: frame_id {msg.header.frame_id!r}, expected 'velodyne'")
            rings.append(check_layout(msg, frame))

        # A times.txt that ends before frame 5 is refused, naming the frame, and the 10 Hz fallback is not used.
        short = convert(tmp, os.path.join(tmp, "short.bag"), TIMES[:5])
        if short.returncode == 0 or "no time for frame 5" not in short.stderr:
            fail(f"a times.txt without frame 5 was not refused (exit {short.returncode}):\n{short.stdout}{short.stderr}")
    ring_note = ", ".join(f"{f} {'yes' if r else 'no'}" for f, r in zip(FRAMES, rings))
    print(f"{WHAT}: OK ({len(FRAMES)} scans stamped from times.txt; ring field: {ring_note})")


if __name__ == "__main__":
    main()
