#!/usr/bin/python3
"""The end-to-end checker of ros/test/e2e.sh: a rospy node beside lmsc_node.

  check.py replay   BAG REF_DIR SCALE   rosbag play BAG; one voxels cloud per scan (or a reported drop), each
                                        byte for byte the reference's (lmsc_reference) at SCALE, markers too;
                                        ~occupancy cell for cell REF_DIR's map_server pair (the CLI's
                                        --occupancy output; occupancy_reference's where tf sets the pose)
  check.py hostile  BAG REF_DIR SCALE   malformed clouds are rejected without output, then a good one passes
  check.py bench    BAG - -             rosbag play BAG at its stamps; prints outputs, drops, p50/p95 latency
  check.py tf       BAG REF_DIR SCALE [X]  replay with a static tf lmsc_grid <- velodyne (x + X m, default 2)
                                         on /tf_static; ~occupancy's origin X m behind the grid's
  check.py notf     BAG REF_DIR SCALE   replay to a node whose ~grid_frame tf2 never has: the parameter pose
                                        places every scan (REF_DIR's results) and the status says pose=param_tf_failed
  check.py rviz     BAG DISPLAY PNG [occupancy]  loop BAG to the node while RViz on DISPLAY draws its
                                        markers over ~occupancy (ros/rviz/lmsc.rviz); screenshot to PNG once
                                        the road and the map show; "occupancy": the map alone from above
                                        (ros/rviz/occupancy.rviz), once its free and occupied cells show
  check.py deadline BAG REF_DIR MODE    the same scan 5 times to a deadline-mode node; MODE "fast": scales
                                        8, 4, 2, 1, 1; "slow": always 8; each result (voxels and
                                        ~occupancy) equals the reference
Exit status 0 on success; every failure says what differed.
"""
import os
import struct
import zlib
import subprocess
import sys
import threading
import time

import rosbag
import rospy
from sensor_msgs.msg import PointCloud2, PointField
from nav_msgs.msg import OccupancyGrid
from std_msgs.msg import String
from visualization_msgs.msg import MarkerArray

INPUT = "/velodyne_points"
NODE = "/lmsc_node"
OUT_FIELDS = [("x", 0, 7), ("y", 4, 7), ("z", 8, 7), ("class", 12, 2), ("rgb", 16, 7)]


def fail(msg):
    print(f"check: FAIL: {msg}", flush=True)
    sys.exit(1)


class Outputs:
    def __init__(self):
        self.lock = threading.Lock()
        self.voxels, self.status, self.markers, self.occupancy = [], [], [], []
        rospy.Subscriber(NODE + "/voxels", PointCloud2, self._add(self.voxels), queue_size=100)
        rospy.Subscriber(NODE + "/status", String, self._add(self.status), queue_size=100)
        rospy.Subscriber(NODE + "/markers", MarkerArray, self._add(self.markers), queue_size=100)
        rospy.Subscriber(NODE + "/occupancy", OccupancyGrid, self._add(self.occupancy), queue_size=100)

    def _add(self, into):
        def cb(msg):
            with self.lock:
                into.append(msg)
        return cb

    def wait(self, n, timeout):
        """Waits until n status messages (and their clouds, markers and occupancy grids) have arrived."""
        end = time.time() + timeout
        while time.time() < end and not rospy.is_shutdown():
            with self.lock:
                if min(len(self.status), len(self.voxels), len(self.markers), len(self.occupancy)) >= n:
                    return
            time.sleep(0.05)

    def count(self):
        with self.lock:
            return len(self.status)


def status_fields(msg):
    return dict(kv.split("=", 1) for kv in msg.data.split())


def wait_for_subscriber(topic, timeout=60, node=NODE):
    end = time.time() + timeout
    master = rospy.get_master()
    while time.time() < end:
        _, _, state = master.getSystemState()
        subs = dict((t, n) for t, n in state[1])
        if any(n == node or n.startswith(node + "_") for n in subs.get(topic, [])):
            return
        time.sleep(0.1)
    fail(f"{node} never subscribed to {topic}")


def wait_for_publishers(pubs, timeout=20):
    end = time.time() + timeout
    while time.time() < end:
        if all(p.get_num_connections() > 0 for p in pubs):
            return
        time.sleep(0.05)
    fail("lmsc_node never connected to the checker's publisher")


def scans(bag_path):
    with rosbag.Bag(bag_path) as bag:
        return [m for _, m, _ in bag.read_messages(topics=[INPUT])]


def reference(ref_dir, scale, frame):
    path = os.path.join(ref_dir, f"s{scale}", f"{frame:06d}.voxels")
    return open(path, "rb").read()


def frame_of(stamp, first_stamp):
    # kitti_to_bag without times.txt: frame N at t0 + N / 10 s
    return round((stamp - first_stamp).to_sec() * 10)


def check_cloud(v, want, what):
    fields = [(f.name, f.offset, f.datatype) for f in v.fields]
    if fields != OUT_FIELDS or v.point_step != 20 or v.height != 1:
        fail(f"{what}: layout {fields} point_step {v.point_step} height {v.height}")
    if v.row_step != 20 * v.width or len(v.data) != v.row_step:
        fail(f"{what}: row_step {v.row_step}, {len(v.data)} bytes for width {v.width}")
    if bytes(v.data) != want:
        n = min(len(want), len(v.data)) // 20
        diff = sum(1 for i in range(n) if v.data[i * 20:i * 20 + 20] != want[i * 20:i * 20 + 20])
        fail(f"{what}: {v.width} voxels published, {len(want) // 20} in the reference, {diff} records differ")
    labels = [v.data[i * 20 + 12] for i in range(v.width)]
    if v.width == 0 or 0 in labels:
        fail(f"{what}: {v.width} voxels, empty class published")
    return labels


def check_markers(m, labels, what):
    cubes = [k for k in m.markers if k.type == k.CUBE_LIST]
    per_class = {}
    for c in labels:
        per_class[c] = per_class.get(c, 0) + 1
    got = {k.id: len(k.points) for k in cubes}
    if got != per_class:
        fail(f"{what}: markers per class {got} != voxels per class {per_class}")


def read_map(ref_dir, scale, frame):
    """The reference's map_server pair FRAME.yaml + FRAME.pgm: (width, height, resolution, [x, y, yaw],
    cells in nav_msgs/OccupancyGrid order), decoded with map_server's trinary thresholds."""
    stem = f"{frame:06d}" if scale == 1 else f"{frame:06d}_1_{scale}"  # the CLI's output names
    yaml_path = os.path.join(ref_dir, f"s{scale}", f"{stem}.yaml")
    keys = dict(line.split(":", 1) for line in open(yaml_path).read().splitlines() if ":" in line)
    keys = {k.strip(): v.strip() for k, v in keys.items()}
    if keys.get("mode", "trinary") != "trinary" or keys["negate"] != "0":
        fail(f"{yaml_path}: not a trinary map: {keys}")
    origin = [float(x) for x in keys["origin"].strip("[]").split(",")]
    pgm = open(os.path.join(os.path.dirname(yaml_path), keys["image"].strip('"')), "rb").read()
    fields, at = [], 2
    while len(fields) < 3:
        while pgm[at:at + 1].isspace() or pgm[at:at + 1] == b"#":
            at = pgm.index(b"\n", at) + 1 if pgm[at:at + 1] == b"#" else at + 1
        end = at
        while pgm[end:end + 1].isdigit():
            end += 1
        fields.append(int(pgm[at:end]))
        at = end
    w, h, maxval = fields
    pixels = pgm[at + 1:]
    if not pgm.startswith(b"P5") or maxval != 255 or len(pixels) != w * h:
        fail(f"{yaml_path}: image is not a {w}x{h} P5 map")
    occ, free = float(keys["occupied_thresh"]), float(keys["free_thresh"])

    def cell(v):
        p = (255 - v) / 255.0
        return 100 if p > occ else 0 if p < free else -1
    rows = [pixels[r * w:(r + 1) * w] for r in range(h)]
    data = [cell(v) for row in reversed(rows) for v in row]
    return w, h, float(keys["resolution"]), origin, data


def check_occupancy(g, v, ref_dir, scale, frame, what, shift=0.0):
    """~occupancy against the reference map: the cloud's header, the map's size and resolution, its origin
    (moved back by `shift` m along x when the grid frame sits at x + shift), every cell."""
    if g.header.stamp != v.header.stamp or g.header.frame_id != v.header.frame_id:
        fail(f"{what}: occupancy stamped {g.header.stamp} / {g.header.frame_id!r}, not like the cloud")
    w, h, res, origin, want = read_map(ref_dir, scale, frame)
    i, p, q = g.info, g.info.origin.position, g.info.origin.orientation
    if (i.width, i.height) != (w, h) or abs(i.resolution - res) > 1e-6:
        fail(f"{what}: occupancy {i.width}x{i.height} at {i.resolution} m, reference {w}x{h} at {res} m")
    if abs(p.x - (origin[0] - shift)) > 1e-4 or abs(p.y - origin[1]) > 1e-4 or abs(p.z - (-1.73)) > 1e-4 \
            or (q.x, q.y, q.z, q.w) != (0, 0, 0, 1) or origin[2] != 0:
        fail(f"{what}: occupancy origin {p} {q}, reference {origin} (x - {shift}, z -1.73)")
    got = list(g.data)
    if got != want:
        diff = sum(1 for a, b in zip(got, want) if a != b)
        fail(f"{what}: {diff} of {len(want)} occupancy cells differ from the reference map")
    counts = {k: got.count(k) for k in (0, 100, -1)}
    if not counts[0] or not counts[100]:
        fail(f"{what}: occupancy has no free or no occupied cell: {counts}")
    return counts


def birdseye_png(v, path, px=0.1):
    """A bird's-eye PNG of a published voxels cloud: the grid's 51.2 m x 51.2 m, x up, each voxel a square
    of its class colour (the highest voxel of a column on top), 0.1 m per pixel."""
    n = int(51.2 / px)
    recs = sorted((struct.unpack_from("<3fB3xI", v.data, i * 20) for i in range(v.width)), key=lambda r: r[2])
    xs = sorted({r[0] for r in recs})
    size = min((b - a for a, b in zip(xs, xs[1:])), default=0.2)
    img = bytearray(b"\x1e" * (n * n * 3))
    for x, y, _, _, rgb in recs:
        # pixel (row, col) covers x in [(n-1-row) px, (n-row) px), y in [25.6 - (col+1) px, 25.6 - col px)
        r0, r1 = n - round((x + size / 2) / px), n - round((x - size / 2) / px)
        c0, c1 = round((25.6 - y - size / 2) / px), round((25.6 - y + size / 2) / px)
        colour = bytes(((rgb >> 16) & 255, (rgb >> 8) & 255, rgb & 255))
        for r in range(max(0, r0), min(n, r1)):
            img[(r * n + max(0, c0)) * 3:(r * n + min(n, c1)) * 3] = colour * max(0, min(n, c1) - max(0, c0))
    raw = b"".join(b"\0" + bytes(img[r * n * 3:(r + 1) * n * 3]) for r in range(n))

    def chunk(kind, data):
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)
    with open(path, "wb") as f:
        f.write(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", n, n, 8, 2, 0, 0, 0)) +
                chunk(b"IDAT", zlib.compress(raw, 9)) + chunk(b"IEND", b""))
    print(f"check: wrote {path} ({n}x{n}, bird's-eye of the published cloud)", flush=True)


def replay(bag_path, ref_dir, scale, out, shift=0.0, pose=None):
    # The status names the pose that placed each scan: tf2's with a shift, else the parameter's.
    pose = pose or ("tf" if shift else "param")
    msgs = scans(bag_path)
    wait_for_subscriber(INPUT)
    play = subprocess.run(["rosbag", "play", "--quiet", "--wait-for-subscribers", bag_path],
                          stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, timeout=120)
    if play.returncode != 0:
        fail(f"rosbag play failed: {play.stdout}")
    out.wait(len(msgs), 60)
    with out.lock:
        status, voxels, markers, grids = list(out.status), list(out.voxels), list(out.markers), list(out.occupancy)
    dropped = int(status_fields(status[-1])["dropped"]) if status else 0
    print(f"check: replay: {len(msgs)} scans played, {len(voxels)} clouds, {len(markers)} marker arrays, "
          f"{len(status)} status, {dropped} dropped", flush=True)
    if len(voxels) + dropped != len(msgs) or len(status) != len(voxels) or len(markers) != len(voxels) \
            or len(grids) != len(voxels):
        fail(f"not one output per scan (outputs + dropped != scans; {len(grids)} occupancy grids)")
    first = msgs[0].header.stamp
    stamps = {m.header.stamp for m in msgs}
    for v, m, s, g in zip(voxels, markers, status, grids):
        if v.header.stamp not in stamps or v.header.frame_id != msgs[0].header.frame_id:
            fail(f"output stamped {v.header.stamp} / {v.header.frame_id!r}, not an input's header")
        if m.markers[-1].header.stamp != v.header.stamp or status_fields(s)["stamp"] != \
                f"{v.header.stamp.secs}.{v.header.stamp.nsecs:09d}":
            fail("markers / status not stamped like the cloud")
        frame = frame_of(v.header.stamp, first)
        what = f"frame {frame:06d} at 1:{scale}"
        labels = check_cloud(v, reference(ref_dir, scale, frame), what)
        check_markers(m, labels, what)
        fields = status_fields(s)
        if fields["scale"] != str(scale) or fields.get("pose") != pose:
            fail(f"{what}: status says {s.data} (want scale={scale} pose={pose})")
        counts = check_occupancy(g, v, ref_dir, scale, frame, what, shift)
        print(f"check: {what}: {v.width} voxels == reference byte for byte; occupancy {g.info.width}x"
              f"{g.info.height} == reference map cell for cell ({counts[0]} free, {counts[100]} occupied, "
              f"{counts[-1]} unknown); {s.data}", flush=True)
        if os.environ.get("LMSC_ROS_PNG_DIR"):
            birdseye_png(v, os.path.join(os.environ["LMSC_ROS_PNG_DIR"], f"lmsc_node_{frame:06d}_1_{scale}.png"))


def cloud(fields, point_step, width, height, data, stamp, row_step=None):
    m = PointCloud2()
    m.header.stamp = stamp
    m.header.frame_id = "velodyne"
    m.fields = [PointField(n, o, t, 1) for n, o, t in fields]
    m.point_step, m.width, m.height = point_step, width, height
    m.row_step = point_step * width if row_step is None else row_step
    m.is_bigendian, m.is_dense = False, False
    m.data = data
    return m


def hostile(bag_path, ref_dir, scale, out):
    good = scans(bag_path)[0]
    xyz = [("x", 0, 7), ("y", 4, 7), ("z", 8, 7)]
    t = rospy.Time(100, 0)
    nan = struct.pack("<3f", *[float("nan")] * 3) + b"\0" * 4
    bad = {
        "no x field": cloud([("y", 4, 7), ("z", 8, 7)], 16, 100, 1, b"\0" * 1600, t),
        "point_step shorter than its fields": cloud(xyz, 8, 100, 1, b"\0" * 800, t),
        "data shorter than declared": cloud(xyz, 16, 100, 1, b"\0" * 1599, t),
        "NaN-filled organized cloud": cloud(xyz, 16, 64, 32, nan * (64 * 32), t),
        "empty cloud": cloud(xyz, 16, 0, 1, b"", t),
    }
    pub = rospy.Publisher(INPUT, PointCloud2, queue_size=10)
    wait_for_publishers([pub])
    before = out.count()
    for name, m in bad.items():
        pub.publish(m)
        time.sleep(0.3)  # one at a time, so none is dropped as stale
    time.sleep(1.0)
    if out.count() != before:
        fail(f"a hostile message produced {out.count() - before} outputs")
    print(f"check: hostile: {len(bad)} malformed clouds, no output", flush=True)
    pub.publish(good)
    out.wait(before + 1, 30)
    with out.lock:
        if len(out.voxels) != before + 1:
            fail(f"the good cloud after the hostile ones gave {len(out.voxels) - before} outputs")
        v, s = out.voxels[-1], out.status[-1]
    check_cloud(v, reference(ref_dir, scale, 0), "frame 000000 after the hostile clouds")
    rejected = status_fields(s)["rejected"]
    if rejected != str(len(bad)):
        fail(f"status says rejected={rejected}, {len(bad)} were sent: {s.data}")
    print(f"check: hostile: then a good cloud == reference; {s.data}", flush=True)


def deadline(bag_path, ref_dir, mode, out):
    good = scans(bag_path)[0]
    want = [8, 4, 2, 1, 1] if mode == "fast" else [8] * 5
    pub = rospy.Publisher(INPUT, PointCloud2, queue_size=1)
    wait_for_subscriber(INPUT)
    wait_for_publishers([pub])
    got = []
    for i in range(len(want)):
        pub.publish(good)
        out.wait(i + 1, 60)
        with out.lock:
            if len(out.voxels) != i + 1:
                fail(f"deadline {mode}: no output for scan {i}")
            v, s, g = out.voxels[-1], out.status[-1], out.occupancy[-1]
        f = status_fields(s)
        scale = int(f["scale"])
        got.append(scale)
        what = f"deadline {mode}, scan {i} at 1:{scale}"
        check_cloud(v, reference(ref_dir, scale, 0), what)
        counts = check_occupancy(g, v, ref_dir, scale, 0, what)
        print(f"check: deadline {mode}: scan {i}: occupancy == reference map ({counts[0]} free, {counts[100]} "
              f"occupied); {s.data}", flush=True)
    if got != want:
        fail(f"deadline {mode}: scales {got}, expected {want}")
    print(f"check: deadline {mode}: scales {got} as expected, each == reference", flush=True)


def bench(bag_path, out):
    n = len(scans(bag_path))
    wait_for_subscriber(INPUT)
    time.sleep(1.0)
    subprocess.run(["rosbag", "play", "--quiet", "--wait-for-subscribers", bag_path], check=True, timeout=600)
    end = time.time() + 10
    while time.time() < end:
        with out.lock:
            last = status_fields(out.status[-1]) if out.status else None
        if last and len(out.status) + int(last["dropped"]) >= n:
            break
        time.sleep(0.1)
    with out.lock:
        status = [status_fields(s) for s in out.status]
    if not status:
        fail("bench: no output")
    lat = sorted(float(s["latency_ms"]) for s in status)
    pct = lambda q: lat[min(len(lat) - 1, int(q * len(lat)))]
    print(f"bench: scale 1:{status[-1]['scale']}: {n} scans, {len(status)} completed, "
          f"{status[-1]['dropped']} dropped, latency p50 {pct(0.5):.1f} ms p95 {pct(0.95):.1f} ms", flush=True)


# Colours of RViz's Map display ("map" scheme, alpha 0.8) over the background (30, 30, 30): a free cell is
# white, an occupied one black, an unknown one (112, 137, 134), each 80% over the background.
MAP_FREE, MAP_OCCUPIED, MAP_UNKNOWN = (210, 210, 210), (6, 6, 6), (96, 116, 113)


def rviz_shot(bag_path, display, path, kind="voxels", timeout=60):
    """Loops the bag to lmsc_node while RViz (on X display `display`) draws its outputs; saves a screenshot
    of the display to `path` once they show (RViz renders in software here, at a few frames per second).
    kind "voxels" (ros/rviz/lmsc.rviz): the road class colour of the markers covers a fair share, and the
    map's unknown cells show around them. kind "occupancy" (ros/rviz/occupancy.rviz, no markers): the
    map's free and occupied cells show."""
    from PIL import ImageGrab
    wait_for_subscriber(INPUT)
    topic = "/lmsc_node/markers" if kind == "voxels" else "/lmsc_node/occupancy"
    wait_for_subscriber(topic, node="/rviz")

    def near(p, c):
        return all(abs(a - b) <= 3 for a, b in zip(p, c))
    play = subprocess.Popen(["rosbag", "play", "--quiet", "--loop", bag_path],
                            stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT)
    try:
        end, seen = time.time() + timeout, {}
        while time.time() < end:
            time.sleep(2.0)
            img = ImageGrab.grab(xdisplay=display).convert("RGB")
            share = 0.01 * img.width * img.height
            pixels = list(img.getdata())
            if kind == "voxels":
                # road is (255, 0, 255) in the class table; lit faces keep it far from every other class
                seen = {"road": sum(1 for r, g, b in pixels if r > 200 and g < 80 and b > 200),
                        "map unknown": sum(1 for p in pixels if near(p, MAP_UNKNOWN))}
                done = seen["road"] > share and seen["map unknown"] > share
            else:
                seen = {"map free": sum(1 for p in pixels if near(p, MAP_FREE)),
                        "map occupied": sum(1 for p in pixels if near(p, MAP_OCCUPIED))}
                done = seen["map free"] > share and seen["map occupied"] > 0.1 * share
            if done:
                img.save(path)
                print(f"check: rviz: screenshot {img.width}x{img.height}, pixels {seen}: {path}", flush=True)
                return
        fail(f"RViz never showed the {kind} view (last screenshot's pixels: {seen})")
    finally:
        play.terminate()
        play.wait()


def publish_static_tf(x):
    from geometry_msgs.msg import TransformStamped
    from tf2_msgs.msg import TFMessage
    t = TransformStamped()
    t.header.stamp = rospy.Time(0)
    t.header.frame_id, t.child_frame_id = "lmsc_grid", "velodyne"
    t.transform.translation.x = x
    t.transform.rotation.w = 1.0
    pub = rospy.Publisher("/tf_static", TFMessage, queue_size=1, latch=True)
    pub.publish(TFMessage([t]))
    return pub


def main():
    mode, bag_path, ref_dir, arg = sys.argv[1:5]
    rospy.init_node("lmsc_check", anonymous=True, disable_signals=True)
    out = Outputs()
    time.sleep(0.5)
    if mode == "replay":
        replay(bag_path, ref_dir, int(arg), out)
    elif mode == "hostile":
        hostile(bag_path, ref_dir, int(arg), out)
    elif mode == "tf":
        x = float(sys.argv[5]) if len(sys.argv) > 5 else 2.0
        keep = publish_static_tf(x)  # noqa: F841 (the latched publisher must outlive the replay)
        time.sleep(1.0)
        replay(bag_path, ref_dir, int(arg), out, shift=x)
    elif mode == "notf":
        replay(bag_path, ref_dir, int(arg), out, pose="param_tf_failed")
    elif mode == "rviz":
        rviz_shot(bag_path, ref_dir, arg, *sys.argv[5:6])
    elif mode == "bench":
        bench(bag_path, out)
    elif mode == "deadline":
        deadline(bag_path, ref_dir, arg, out)
    else:
        fail(f"unknown mode {mode}")
    print(f"check: {mode}: OK", flush=True)
    rospy.signal_shutdown("done")


if __name__ == "__main__":
    main()
