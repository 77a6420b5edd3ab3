//! Throughput of lmsc_ros2_node (not a timed test): the two real fixture scans published at 10 Hz by a
//! Cyclone DDS peer in a network namespace, best effort, in an organized 32-byte-point layout (4 MB
//! per scan); prints scans completed, dropped, and p50/p95 latency from the node's status, with the CPU.
//!
//!   cargo bench -p lmsc-ros2 --bench throughput --profile dev -- [SCANS=100] [SCALE=4] [HZ=10]

#[path = "../tests/common/mod.rs"]
mod common;

use common::*;
use serde_json::json;

fn cpu() -> String {
    let info = std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
    let field = |k: &str| {
        info.lines()
            .find(|l| l.starts_with(k))
            .and_then(|l| l.split(':').nth(1))
            .map(|v| v.trim().to_string())
            .unwrap_or_else(|| "?".into())
    };
    format!(
        "{} (family {}, model {}), {} cores",
        field("model name"),
        field("cpu family"),
        field("model\t"),
        std::thread::available_parallelism().map_or(0, |n| n.get())
    )
}

fn main() {
    let mut args = std::env::args().skip(1).filter(|a| !a.starts_with("--"));
    let count: usize = args.next().map_or(100, |a| a.parse().expect("SCANS"));
    let scale: usize = args.next().map_or(4, |a| a.parse().expect("SCALE"));
    let hz: f64 = args.next().map_or(10.0, |a| a.parse().expect("HZ"));
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let scans: Vec<String> = ["000000", "000005"]
        .iter()
        .map(|f| write(d, &format!("{f}.bin"), &fixture_scan(f)))
        .collect();
    println!("throughput: CPU {}", cpu());
    println!("throughput: {count} scans at {hz} Hz, scale 1:{scale}, node threads 2");
    let plan = json!({
        "node": [node_bin(), "--ros-args", "-p", format!("models_dir:={}", root().join("models").display()),
                 "-p", format!("scale:={scale}"), "-p", "threads:=2"],
        "node_log": d.join("node.log"),
        "input": "rt/input",
        "node_fqn": "/lmsc_node",
        "steps": [
            {"op": "bench", "scans": scans, "layout": "organized_f32", "reliable": false, "hz": hz, "count": count},
            {"op": "sigint", "within_s": 2.0},
        ],
    });
    let out = run_peer(d, &plan);
    for l in out
        .lines()
        .filter(|l| l.contains("bench:") || l.contains("sigint:"))
    {
        println!("throughput: {l}");
    }
}
