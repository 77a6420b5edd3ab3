//! What the node's DDS tests share: the Cyclone DDS peer (`tests/py/peer.py`) started inside a network
//! namespace this process makes (`unshare -n`: `lo`, a veth pair and a multicast route, because RustDDS
//! does not discover over `lo` alone), real scans, and the Rust engine's reference output for a scan.
#![allow(dead_code)]

use lmsc_ros2::params::Params;
use lmsc_runtime::embed::{complete_cloud, SceneCompletion};
use lmsc_runtime::formats::pointcloud2::{datatype, PointCloud2, PointField};
use lmsc_runtime::grid::Scale;
use lmsc_runtime::nav::{occupancy_grid, OccupancyOptions};
use lmsc_runtime::voxelize::SensorPose;
use std::io::Read;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::{Mutex, MutexGuard};

/// One DDS test at a time: each starts a node and a peer, and two cores run them.
static SERIAL: Mutex<()> = Mutex::new(());

pub fn serial() -> MutexGuard<'static, ()> {
    SERIAL.lock().unwrap_or_else(|p| p.into_inner())
}

/// The workspace root.
pub fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("ros2/ has a parent")
        .to_path_buf()
}

pub fn node_bin() -> PathBuf {
    PathBuf::from(env!("CARGO_BIN_EXE_lmsc_ros2_node"))
}

/// The venv's python (scripts/setup.sh), with cyclonedds and rosbags; panics saying how to get it.
pub fn python() -> PathBuf {
    let p = std::env::var_os("LMSC_PYTHON")
        .map(PathBuf::from)
        .map(|p| if p.is_absolute() { p } else { root().join(p) })
        .unwrap_or_else(|| root().join(".lmsc/venv/bin/python"));
    let ok = Command::new(&p)
        .args(["-c", "import cyclonedds, rosbags"])
        .status()
        .is_ok_and(|s| s.success());
    assert!(
        ok,
        "{} cannot import cyclonedds and rosbags: run `bash scripts/setup.sh` (it pins both)",
        p.display()
    );
    p
}

/// A KITTI `.bin` scan of the repository's fixture (sequence 00), unzipped.
pub fn fixture_scan(frame: &str) -> Vec<u8> {
    let path = root().join(format!(
        "runtime/tests/fixtures/semantickitti/{frame}.bin.gz"
    ));
    let f = std::fs::File::open(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let mut out = Vec::new();
    flate2::read::GzDecoder::new(f)
        .read_to_end(&mut out)
        .expect("gunzip fixture");
    out
}

/// The node's parameters for `models/` at `scale`.
pub fn params(scale: Scale) -> Params {
    Params {
        models_dir: root().join("models"),
        scale,
        ..Params::default()
    }
}

/// The library's completion of `scan` (x, y, z, intensity float32) at `scale` with `pose`, and the
/// class colours.
fn complete(scan: &[u8], scale: Scale, pose: Option<[f64; 16]>) -> (SceneCompletion, Vec<[u8; 3]>) {
    let p = Params {
        sensor_to_grid: pose,
        ..params(scale)
    };
    let engine = lmsc_ros2::node::open_engine(&p).expect("open models/");
    let colors = engine
        .graphs()
        .next()
        .expect("a graph")
        .class_colors
        .clone();
    let f = |name, offset| PointField {
        name,
        offset,
        datatype: datatype::FLOAT32,
        count: 1,
    };
    let fields = [f("x", 0), f("y", 4), f("z", 8), f("intensity", 12)];
    let n = (scan.len() / 16) as u32;
    let cloud = PointCloud2 {
        fields: &fields,
        point_step: 16,
        row_step: 16 * n,
        width: n,
        height: 1,
        is_bigendian: false,
        is_dense: false,
        data: scan,
    };
    let pose = pose.map(|m| SensorPose::from_matrix(lmsc_ros2::params::matrix(&m)).expect("rigid"));
    let s = complete_cloud(&engine, &cloud, pose.as_ref(), scale).expect("complete");
    (s, colors)
}

/// What the node must publish for `scan` at `scale` with `pose`: one 16-byte record per voxel
/// (x, y, z f32 in the sensor frame, class u8, r, g, b u8), in the library's order, from
/// `complete_cloud` on the scan's own (x, y, z, intensity) layout.
pub fn reference(scan: &[u8], scale: Scale, pose: Option<[f64; 16]>) -> Vec<u8> {
    let (s, colors) = complete(scan, scale, pose);
    let pose = pose.map(|m| SensorPose::from_matrix(lmsc_ros2::params::matrix(&m)).expect("rigid"));
    let mut out = Vec::new();
    for c in s.voxel_centres(pose.as_ref()) {
        for v in c.xyz {
            out.extend_from_slice(&v.to_le_bytes());
        }
        out.push(c.class);
        out.extend_from_slice(&colors[c.class as usize]);
    }
    assert!(!out.is_empty(), "the engine found nothing in the scan");
    out
}

/// What `~/occupancy` must hold for `scan` at `scale` with `pose`, as the peer's "occupancy"
/// expectation: the library's grid (`nav::occupancy_grid` with `options`) of the same completion, its
/// cells written to `dir/name`, and the map origin worked out here: the grid's corner moved back by the
/// pose's translation (the poses of these tests only translate), axes unrotated.
pub fn occupancy_reference(
    dir: &Path,
    name: &str,
    scan: &[u8],
    scale: Scale,
    pose: Option<[f64; 16]>,
    options: &OccupancyOptions,
) -> serde_json::Value {
    let (s, _) = complete(scan, scale, pose);
    let g = occupancy_grid(&s, options).expect("project");
    let t = pose.map_or([0.0; 3], |m| [m[3], m[7], m[11]]);
    if let Some(m) = pose {
        assert_eq!([m[0], m[5], m[10]], [1.0; 3], "a translation only");
    }
    let cells: Vec<u8> = g.data.iter().map(|&v| v as u8).collect();
    serde_json::json!({
        "expect": write(dir, name, &cells),
        "width": g.width,
        "height": g.height,
        "resolution": g.resolution,
        "origin": [f64::from(g.origin[0]) - t[0], f64::from(g.origin[1]) - t[1],
                   f64::from(g.origin[2]) - t[2], 0.0, 0.0, 0.0, 1.0],
    })
}

/// Runs the peer with `plan` in a fresh network namespace; returns its output. Panics with the peer's
/// and the node's output when the peer fails.
pub fn run_peer(dir: &Path, plan: &serde_json::Value) -> String {
    for (tool, arg) in [("unshare", "--version"), ("ip", "-V")] {
        let ok = Command::new(tool)
            .arg(arg)
            .output()
            .is_ok_and(|o| o.status.success());
        assert!(
            ok,
            "`{tool}` is needed to give each DDS test a network namespace of its own \
             (apt-get install util-linux iproute2; run as root, as CI does)"
        );
    }
    let plan_path = dir.join("plan.json");
    std::fs::write(&plan_path, serde_json::to_vec_pretty(plan).expect("json")).expect("write plan");
    let peer = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/py/peer.py");
    // Nothing here leaves the namespace: its only links are lo and the veth pair inside it.
    let script = r#"set -e
ip link set lo up
ip link add v0 type veth peer name v1
ip addr add 10.77.0.1/24 dev v0
ip addr add 10.77.0.2/24 dev v1
ip link set v0 up
ip link set v1 up
ip route add 224.0.0.0/4 dev v0
exec "$0" "$1" "$2"
"#;
    let out = Command::new("unshare")
        .args(["-n", "sh", "-c", script])
        .arg(python())
        .arg(&peer)
        .arg(&plan_path)
        .env("PYTHONPATH", peer.parent().expect("py dir"))
        .env("PYTHONUNBUFFERED", "1")
        .output()
        .expect("start unshare");
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    let log = plan["node_log"]
        .as_str()
        .and_then(|p| std::fs::read_to_string(p).ok())
        .unwrap_or_default();
    assert!(
        out.status.success() && text.contains("peer: OK"),
        "the peer failed ({}):\n{text}\n--- node log:\n{log}",
        out.status
    );
    println!("{text}--- node log:\n{log}");
    text
}

/// Writes `bytes` to `dir/name` and returns the path as a string for the plan.
pub fn write(dir: &Path, name: &str, bytes: &[u8]) -> String {
    let p = dir.join(name);
    std::fs::write(&p, bytes).expect("write");
    p.display().to_string()
}
