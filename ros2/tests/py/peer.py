"""The other side of lmsc_ros2_node in its tests: Eclipse Cyclone DDS (the DDS of rmw_cyclonedds_cpp) with
ROS 2's topic and type names, in the network namespace the Rust test made.

    python peer.py PLAN.json

PLAN: {"node": [argv...], "node_log": path, "input": "rt/points", "node_fqn": "/lmsc_node",
       "steps": [{"op": ...}, ...]}. The peer starts the node, runs the steps in order, and stops it.
Ops:
  scan      publish one scan (a KITTI .bin) in a layout other than the node's own, best effort or
            reliable; the one output must equal the reference records, carry the header, and the status
            must have the given key=value pairs
  hostile   malformed clouds: no output for any, then a good scan passes; the node is still running
  params    list_parameters and get_parameters through the node's parameter services
  tf_static publish a static transform (transient local, as tf2's static broadcaster does)
  sigint    SIGINT: the node must exit 0 within `within_s`
  bench     scans at `hz` for `count` scans; prints completed, dropped, latency p50/p95
Prints "peer: ..." lines; exits 1 with "peer: FAIL: ..." on the first mismatch.
"""
import json
import math
import os
import signal
import struct
import subprocess
import sys
import time

from cyclonedds.core import Policy, Qos
from cyclonedds.domain import DomainParticipant
from cyclonedds.pub import DataWriter
from cyclonedds.sub import DataReader
from cyclonedds.topic import Topic
from cyclonedds.util import duration

import ros2_types as R

CDR = Policy.DataRepresentation(use_cdrv0_representation=True)
RELIABLE = Policy.Reliability.Reliable(duration(seconds=2))
BEST_EFFORT = Policy.Reliability.BestEffort
# The node's output cloud: x, y, z float32, class uint8 (+3 pad), rgb float32.
OUT_FIELDS = [("x", 0, 7, 1), ("y", 4, 7, 1), ("z", 8, 7, 1), ("class", 12, 2, 1), ("rgb", 16, 7, 1)]


def fail(msg):
    print(f"peer: FAIL: {msg}", flush=True)
    raise SystemExit(1)


def say(msg):
    print(f"peer: {msg}", flush=True)


def layout(points, kind):
    """A KITTI scan's (x, y, z, i) float32 points as a PointCloud2 in a driver-like layout:
    'organized_f32': 64 rows (ring), point_step 32 (x y z f32, pad, intensity f32 at 16, ring u16 at 20,
    time f32 at 24), rows padded by 8 bytes, missing points NaN;
    'f64': unorganized, x y z float64 at 8/16/24 after a uint32 `t` at 0, intensity at 32, point_step 40."""
    n = len(points) // 16
    xyzi = [struct.unpack_from("<4f", points, 16 * k) for k in range(n)]
    if kind == "organized_f32":
        rows = 64
        width = (n + rows - 1) // rows
        step, pad = 32, 8
        row_step = width * step + pad
        data = bytearray(row_step * rows)
        nan = struct.pack("<3f", math.nan, math.nan, math.nan)
        for k in range(rows * width):
            r, c = divmod(k, width)
            o = r * row_step + c * step
            if k < n:
                x, y, z, i = xyzi[k]
                struct.pack_into("<3f4xfHxxf", data, o, x, y, z, i, r, 0.1 * c / width)
            else:
                data[o:o + 12] = nan
        fields = [("x", 0, 7), ("y", 4, 7), ("z", 8, 7), ("intensity", 16, 7), ("ring", 20, 4), ("time", 24, 7)]
        return fields, step, row_step, width, rows, bytes(data)
    if kind == "f64":
        step = 40
        data = bytearray(step * n)
        for k, (x, y, z, i) in enumerate(xyzi):
            struct.pack_into("<I4x3df", data, step * k, k, x, y, z, i)
        fields = [("t", 0, 6), ("x", 8, 8), ("y", 16, 8), ("z", 24, 8), ("intensity", 32, 7)]
        return fields, step, step * n, n, 1, bytes(data)
    fail(f"unknown layout {kind}")


def cloud(fields, step, row_step, width, height, data, stamp, frame_id="velodyne"):
    return R.PointCloud2(
        header=R.Header(stamp=R.Time(sec=stamp[0], nanosec=stamp[1]), frame_id=frame_id),
        height=height, width=width,
        fields=[R.PointField(name=n, offset=o, datatype=t, count=1) for n, o, t in fields],
        is_bigendian=False, point_step=step, row_step=row_step, data=data, is_dense=False)


def status_fields(s):
    return dict(kv.split("=", 1) for kv in s.data.split())


class Peer:
    def __init__(self, plan):
        self.plan = plan
        self.dp = DomainParticipant(int(os.environ.get("ROS_DOMAIN_ID", "0")))
        qos_out = Qos(RELIABLE, Policy.History.KeepLast(20), CDR)
        prefix = "rt" + plan["node_fqn"]
        self.voxels = DataReader(self.dp, Topic(self.dp, prefix + "/voxels", R.PointCloud2), qos=qos_out)
        self.markers = DataReader(self.dp, Topic(self.dp, prefix + "/markers", R.MarkerArray), qos=qos_out)
        self.status = DataReader(self.dp, Topic(self.dp, prefix + "/status", R.String), qos=qos_out)
        self.occupancy = DataReader(self.dp, Topic(self.dp, prefix + "/occupancy", R.OccupancyGrid), qos=qos_out)
        self.input_topic = Topic(self.dp, plan["input"], R.PointCloud2)
        self.writers = {}
        self.got = {"voxels": [], "markers": [], "status": [], "occupancy": []}
        self.status_times = []  # arrival time of each status sample
        log = open(plan["node_log"], "w")
        self.node = subprocess.Popen(plan["node"], stdout=log, stderr=subprocess.STDOUT)

    def writer(self, reliable):
        if reliable not in self.writers:
            qos = Qos(RELIABLE if reliable else BEST_EFFORT, Policy.History.KeepLast(1), CDR)
            w = DataWriter(self.dp, self.input_topic, qos=qos)
            end = time.time() + 30
            while w.get_publication_matched_status().current_count < 1:
                if self.node.poll() is not None:
                    fail(f"the node exited with {self.node.returncode} before subscribing; see its log")
                if time.time() > end:
                    fail(f"the node never matched a {'reliable' if reliable else 'best-effort'} writer "
                         f"on {self.plan['input']}")
                time.sleep(0.05)
            # Its output readers must be matched too, or the first output is lost.
            for r in (self.voxels, self.markers, self.status, self.occupancy):
                while r.get_subscription_matched_status().current_count < 1:
                    if time.time() > end:
                        fail("the node's outputs never matched the peer's readers")
                    time.sleep(0.05)
            self.writers[reliable] = w
        return self.writers[reliable]

    def drain(self):
        for name, r in (("voxels", self.voxels), ("markers", self.markers), ("status", self.status),
                        ("occupancy", self.occupancy)):
            got = r.take(N=100)
            self.got[name].extend(got)
            if name == "status":
                self.status_times.extend([time.time()] * len(got))

    def wait_outputs(self, n, timeout):
        end = time.time() + timeout
        while time.time() < end:
            self.drain()
            if all(len(v) >= n for v in self.got.values()):
                return True
            if self.node.poll() is not None:
                fail(f"the node exited with {self.node.returncode}")
            time.sleep(0.01)
        return False

    def send(self, msg, reliable):
        self.writer(reliable).write(msg)

    # ---- ops ----

    def op_scan(self, s):
        points = open(s["scan"], "rb").read()
        msg = cloud(*layout(points, s["layout"]), stamp=s["stamp"], frame_id=s.get("frame_id", "velodyne"))
        size = len(msg.data)
        before = len(self.got["status"])
        t0 = time.time()
        self.send(msg, s["reliable"])
        timeout = s.get("timeout", 60)
        # Best effort may lose the sample, as a sensor's would: the writer can see the node's reader
        # matched before the node has taken in the writer (under load, seconds later), and DDS drops
        # data from a writer it does not know yet. Resent until the first output, as the next scan
        # of a sensor would come.
        resent = 0
        while not s["reliable"] and not self.wait_outputs(before + 1, 5) and time.time() < t0 + timeout:
            self.send(msg, False)
            resent += 1
        if resent:
            say(f"{s['name']}: best-effort cloud resent {resent} time(s) before the node's first output")
        if not self.wait_outputs(before + 1, max(0.0, t0 + timeout - time.time())):
            self.drain()
            fail(f"{s['name']}: no output within {s.get('timeout', 60)} s for a {size / 1e6:.1f} MB "
                 f"{'reliable' if s['reliable'] else 'best-effort'} cloud (got {len(self.got['status']) - before})")
        v, m, st = self.got["voxels"][before], self.got["markers"][before], self.got["status"][before]
        self.check_output(s, v, m, st)
        grid = self.check_occupancy(s, self.got["occupancy"][before])
        say(f"{s['name']}: {size / 1e6:.1f} MB {s['layout']} cloud ({'reliable' if s['reliable'] else 'best effort'}) "
            f"-> {v.width} voxels == reference{grid} in {time.time() - t0:.2f} s; {st.data}")

    def check_occupancy(self, s, g):
        """~/occupancy: the input's header; with an "occupancy" expectation, the map's geometry and every
        cell equal to the library's grid of the same scan."""
        name, want_stamp = s["name"], (s["stamp"][0], s["stamp"][1])
        h = g.header
        if (h.stamp.sec, h.stamp.nanosec) != want_stamp or h.frame_id != s.get("frame_id", "velodyne"):
            fail(f"{name}: occupancy header {h} is not the input's")
        if (g.info.map_load_time.sec, g.info.map_load_time.nanosec) != want_stamp:
            fail(f"{name}: occupancy map_load_time {g.info.map_load_time} is not the input's stamp")
        want = s.get("occupancy")
        if want is None:
            return ""
        i, p, q = g.info, g.info.origin.position, g.info.origin.orientation
        if (i.width, i.height) != (want["width"], want["height"]) or abs(i.resolution - want["resolution"]) > 1e-6:
            fail(f"{name}: occupancy {i.width}x{i.height} at {i.resolution} m, expected "
                 f"{want['width']}x{want['height']} at {want['resolution']} m")
        got_pose = [p.x, p.y, p.z, q.x, q.y, q.z, q.w]
        if any(abs(a - b) > 1e-5 for a, b in zip(got_pose, want["origin"])):
            fail(f"{name}: occupancy origin {got_pose}, expected {want['origin']}")
        raw = open(want["expect"], "rb").read()
        cells = list(struct.unpack(f"{len(raw)}b", raw))
        got = list(g.data)
        if got != cells:
            diff = sum(1 for a, b in zip(got, cells) if a != b) + abs(len(got) - len(cells))
            fail(f"{name}: {diff} of {len(cells)} occupancy cells differ from the library's grid")
        counts = {k: got.count(k) for k in (0, 100, -1)}
        if not counts[0] or not counts[100]:
            fail(f"{name}: occupancy has no free or no occupied cell: {counts}")
        return f"; occupancy {i.width}x{i.height} == library cell for cell ({counts[0]} free, {counts[100]} occupied)"

    def check_output(self, s, v, m, st):
        name = s["name"]
        want_stamp = (s["stamp"][0], s["stamp"][1])
        for what, h in (("voxels", v.header), ("status", None), *(("marker", k.header) for k in m.markers)):
            if h is not None and ((h.stamp.sec, h.stamp.nanosec) != want_stamp or h.frame_id != s.get("frame_id", "velodyne")):
                fail(f"{name}: {what} header {h} is not the input's")
        fields = [(f.name, f.offset, f.datatype, f.count) for f in v.fields]
        if fields != OUT_FIELDS or v.point_step != 20 or v.height != 1 or v.is_bigendian:
            fail(f"{name}: output layout {fields}, point_step {v.point_step}, height {v.height}")
        data = bytes(v.data)
        if v.row_step != 20 * v.width or len(data) != v.row_step:
            fail(f"{name}: row_step {v.row_step}, {len(data)} bytes for width {v.width}")
        ref = open(s["expect"], "rb").read()
        want = [struct.unpack_from("<3fB3B", ref, 16 * k) for k in range(len(ref) // 16)]
        got = [struct.unpack_from("<3fB3xI", data, 20 * k) for k in range(v.width)]
        if len(got) != len(want):
            fail(f"{name}: {len(got)} voxels published, the engine gives {len(want)}")
        for k, (g, w) in enumerate(zip(got, want)):
            rgb = (w[4] << 16) | (w[5] << 8) | w[6]
            if g[:4] != w[:4] or g[4] != rgb:
                fail(f"{name}: voxel {k} is {g}, the engine gives {w[:4]} rgb {rgb:#08x}")
        per_class = {}
        for g in got:
            per_class.setdefault(g[3], []).append(g[:3])
        if m.markers[0].action != 3:
            fail(f"{name}: the first marker is not DELETEALL")
        cubes = {k.id: k for k in m.markers[1:]}
        if set(cubes) != set(per_class) or any(k.type != 6 for k in cubes.values()):
            fail(f"{name}: CUBE_LIST markers for classes {sorted(cubes)}, voxels of {sorted(per_class)}")
        for c, k in cubes.items():
            pts = [(p.x, p.y, p.z) for p in k.points]
            if pts != [tuple(float(x) for x in p) for p in per_class[c]]:
                fail(f"{name}: marker of class {c} does not hold its {len(per_class[c])} voxel centres")
            if not (abs(k.scale.x - s["voxel_size"]) < 1e-6 and k.color.a == 1.0):
                fail(f"{name}: marker of class {c}: scale {k.scale.x}, alpha {k.color.a}")
        f = status_fields(st)
        if f.get("stamp") != f"{want_stamp[0]}.{want_stamp[1]:09d}":
            fail(f"{name}: status stamp {f.get('stamp')}")
        for key, val in s.get("status", {}).items():
            if f.get(key) != str(val):
                fail(f"{name}: status {key}={f.get(key)}, expected {val}: {st.data}")
        if int(f["voxels"]) != v.width:
            fail(f"{name}: status voxels={f['voxels']} for {v.width} published")

    def op_hostile(self, s):
        xyz = [("x", 0, 7), ("y", 4, 7), ("z", 8, 7)]
        nan = struct.pack("<3f", math.nan, math.nan, math.nan) + b"\0" * 4
        t = (100, 0)
        bad = {
            "no x field": cloud([("y", 4, 7), ("z", 8, 7)], 16, 1600, 100, 1, b"\0" * 1600, t),
            "point_step shorter than its fields": cloud(xyz, 8, 800, 100, 1, b"\0" * 800, t),
            "data shorter than declared": cloud(xyz, 16, 1600, 100, 1, b"\0" * 1599, t),
            "empty cloud": cloud(xyz, 16, 0, 0, 1, b"", t),
            "absurd width*height": cloud(xyz, 16, 2**31, 2**27, 2**31, b"\0" * 64, t),
            "NaN-filled organized cloud": cloud(xyz, 16, 16 * 64, 64, 32, nan * (64 * 32), t),
        }
        before = len(self.got["status"])
        for what, m in bad.items():
            self.send(m, True)
            time.sleep(0.3)  # one at a time, so none is dropped as stale
        time.sleep(1.0)
        self.drain()
        if self.node.poll() is not None:
            fail(f"the node died on the hostile clouds (exit {self.node.returncode})")
        n = [len(v) - before for v in self.got.values()]
        if any(n):
            fail(f"hostile clouds produced outputs (voxels, markers, status, occupancy): {n}")
        say(f"hostile: {len(bad)} malformed clouds, no output, node running")
        good = dict(s["then"], name="after the hostile clouds")
        good.setdefault("status", {})["rejected"] = len(bad)
        self.op_scan(good)

    def op_params(self, s):
        fqn = self.plan["node_fqn"]
        rel = Qos(RELIABLE, Policy.History.KeepLast(1), CDR)

        def call(service, req_type, resp_type, request):
            rq = DataWriter(self.dp, Topic(self.dp, f"rq{fqn}/{service}Request", req_type), qos=rel)
            rr = DataReader(self.dp, Topic(self.dp, f"rr{fqn}/{service}Reply", resp_type), qos=rel)
            end = time.time() + 20
            while (rq.get_publication_matched_status().current_count < 1
                   or rr.get_subscription_matched_status().current_count < 1):
                if time.time() > end:
                    fail(f"the node offers no {service} service on rq{fqn}/{service}Request")
                time.sleep(0.05)
            # The node's reply writer may learn of this reader a moment after this reader saw it, and a
            # reply sent before that is lost (volatile): ask again each second until one comes.
            next_ask = 0.0
            while time.time() < end:
                if time.time() >= next_ask:
                    rq.write(request)
                    next_ask = time.time() + 1.0
                got = rr.take(N=1)
                if got:
                    return got[0]
                time.sleep(0.02)
            fail(f"no reply from {service}")

        listed = call("list_parameters", R.ListParametersRequest, R.ListParametersResponse,
                      R.ListParametersRequest(prefixes=[], depth=0))
        names = sorted(listed.result.names)
        if not set(s["names"]) <= set(names):
            fail(f"list_parameters: {names}, expected at least {s['names']}")
        got = call("get_parameters", R.GetParametersRequest, R.GetParametersResponse,
                   R.GetParametersRequest(names=list(s["values"])))
        field = {1: "bool_value", 2: "integer_value", 3: "double_value", 4: "string_value",
                 7: "integer_array_value", 8: "double_array_value"}
        for (name, (typ, want)), v in zip(s["values"].items(), got.values):
            have = getattr(v, field[typ]) if v.type == typ else None
            if v.type != typ or (list(have) if typ in (7, 8) else have) != want:
                fail(f"get_parameters {name}: type {v.type} value {have!r}, expected type {typ} value {want!r}")
        said = f"params: list_parameters {names}; get_parameters typed as declared"
        if "refuse" in s:
            name, (typ, value) = s["refuse"]
            v = R.ParameterValue(type=typ, **{field[typ]: value})
            res = call("set_parameters", R.SetParametersRequest, R.SetParametersResponse,
                       R.SetParametersRequest(parameters=[R.Parameter(name=name, value=v)]))
            if len(res.results) != 1 or res.results[0].successful or "read-only" not in res.results[0].reason:
                fail(f"set_parameters {name}:={value!r} was not refused as read-only: {res.results}")
            said += f"; set_parameters {name} refused: {res.results[0].reason}"
        say(said)

    def op_tf_static(self, s):
        qos = Qos(RELIABLE, Policy.Durability.TransientLocal, Policy.History.KeepLast(1), CDR)
        if not hasattr(self, "tf_static_writer"):
            self.tf_static_writer = DataWriter(self.dp, Topic(self.dp, "rt/tf_static", R.TFMessage), qos=qos)
        t = R.TransformStamped(header=R.Header(frame_id=s["parent"]), child_frame_id=s["child"],
                               transform=R.Transform(translation=R.Vector3(*s["xyz"]),
                                                     rotation=R.Quaternion(*s["quat"])))
        self.tf_static_writer.write(R.TFMessage(transforms=[t]))
        time.sleep(s.get("settle_s", 1.0))
        say(f"tf_static: {s['parent']} <- {s['child']} at {s['xyz']}")

    def op_sigint(self, s):
        t0 = time.time()
        self.node.send_signal(signal.SIGINT)
        try:
            code = self.node.wait(timeout=s["within_s"])
        except subprocess.TimeoutExpired:
            self.node.kill()
            fail(f"the node still ran {s['within_s']} s after SIGINT")
        dt = time.time() - t0
        if code != 0:
            fail(f"the node exited {code} after SIGINT")
        say(f"sigint: the node exited 0 after {dt * 1000:.0f} ms")

    def op_bench(self, s):
        scans = [open(p, "rb").read() for p in s["scans"]]
        msgs = [cloud(*layout(p, s["layout"]), stamp=(0, 0)) for p in scans]
        w = self.writer(s["reliable"])
        self.drain()
        before = len(self.got["status"])
        period = 1.0 / s["hz"]
        t_next = time.time()
        sent = {}
        for k in range(s["count"]):
            m = msgs[k % len(msgs)]
            m.header.stamp = R.Time(sec=1000 + k // 10, nanosec=(k % 10) * 100_000_000)
            sent[f"{m.header.stamp.sec}.{m.header.stamp.nanosec:09d}"] = None
            while time.time() < t_next:
                self.drain()
                time.sleep(0.002)
            sent[f"{m.header.stamp.sec}.{m.header.stamp.nanosec:09d}"] = time.time()
            w.write(m)
            t_next += period
        end = time.time() + 10
        while time.time() < end:
            self.drain()
            st = self.got["status"][before:]
            if st and len(st) + int(status_fields(st[-1])["dropped"]) >= s["count"]:
                break
            time.sleep(0.05)
        st = [status_fields(x) for x in self.got["status"][before:]]
        if not st:
            fail("bench: no output")
        lat = sorted(float(x["latency_ms"]) for x in st)
        # Publish (after the peer serialized the cloud) to the status' arrival at the peer.
        e2e = sorted(1e3 * (t - sent[x["stamp"]]) for x, t in zip(st, self.status_times[before:]))
        pct = lambda v, q: v[min(len(v) - 1, int(q * len(v)))]
        say(f"bench: {s['hz']} Hz, scale 1:{st[-1]['scale']}: {s['count']} scans sent, {len(st)} completed, "
            f"{st[-1]['dropped']} dropped by the node, {s['count'] - len(st) - int(st[-1]['dropped'])} lost "
            f"before it; completion latency p50 {pct(lat, 0.5):.1f} ms p95 {pct(lat, 0.95):.1f} ms; "
            f"publish-to-status p50 {pct(e2e, 0.5):.1f} ms p95 {pct(e2e, 0.95):.1f} ms")

    def run(self):
        try:
            for s in self.plan["steps"]:
                getattr(self, "op_" + s["op"])(s)
        finally:
            if self.node.poll() is None:
                self.node.kill()
                self.node.wait()


def main():
    plan = json.load(open(sys.argv[1]))
    if plan.get("check_types"):
        R.check_against_rosbags()
        R.check_codec()
        say("types: every struct matches rosbags' ROS 2 Humble and Jazzy definitions; the fast cloud codec "
            "writes the generic serializer's bytes")
    Peer(plan).run()
    say("OK")


if __name__ == "__main__":
    main()
