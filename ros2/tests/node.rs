//! lmsc_ros2_node against Eclipse Cyclone DDS (the DDS of rmw_cyclonedds_cpp) with ROS 2's names, each
//! test in a network namespace of its own: real scans in other drivers' layouts, best effort and
//! reliable, 2-4 MB each; every voxel checked against the Rust engine on the same scan.

mod common;

use common::*;
use lmsc_runtime::grid::Scale;
use lmsc_runtime::nav::{
    OccupancyOptions, DEFAULT_GROUND_CLASSES, DEFAULT_OBSTACLE_CLASSES, KITTI_GROUND_Z,
};
use serde_json::json;
use std::process::Command;

const KITTI: Option<[f64; 16]> = None;

fn x_shift(dx: f64) -> Option<[f64; 16]> {
    Some([
        1.0, 0.0, 0.0, dx, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0,
    ])
}

fn models() -> String {
    root().join("models").display().to_string()
}

#[test]
fn scans_from_cyclone_publishers_come_back_as_the_engines_voxels() {
    let _one = serial();
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let (s0, s5) = (fixture_scan("000000"), fixture_scan("000005"));
    let r0 = reference(&s0, Scale::S1_4, KITTI);
    let r5 = reference(&s5, Scale::S1_4, KITTI);
    assert_ne!(r0, r5);
    let defaults = OccupancyOptions::default();
    let g0 = occupancy_reference(d, "g0.bin", &s0, Scale::S1_4, KITTI, &defaults);
    let g5 = occupancy_reference(d, "g5.bin", &s5, Scale::S1_4, KITTI, &defaults);
    let node = vec![
        node_bin().display().to_string(),
        "--ros-args".into(),
        "-p".into(),
        format!("models_dir:={}", models()),
        "-p".into(),
        "scale:=4".into(),
        "-r".into(),
        "input:=/points".into(),
    ];
    let plan = json!({
        "check_types": true,
        "node": node,
        "node_log": d.join("node.log"),
        "input": "rt/points",
        "node_fqn": "/lmsc_node",
        "steps": [
            {"op": "scan", "name": "000000 best effort", "scan": write(d, "000000.bin", &s0),
             "layout": "organized_f32", "reliable": false, "stamp": [1_700_000_000, 123_456_789],
             "frame_id": "velodyne", "expect": write(d, "r0.bin", &r0), "voxel_size": 0.8,
             "occupancy": g0, "status": {"scale": 4, "pose": "kitti", "rejected": 0, "dropped": 0}},
            {"op": "scan", "name": "000005 reliable", "scan": write(d, "000005.bin", &s5),
             "layout": "f64", "reliable": true, "stamp": [1_700_000_001, 5],
             "frame_id": "os_sensor", "expect": write(d, "r5.bin", &r5), "voxel_size": 0.8,
             "occupancy": g5, "status": {"scale": 4, "pose": "kitti", "seq": 2}},
            {"op": "params", "names": ["models_dir", "scale", "deadline_ms", "threads", "observed",
                                       "gate", "sensor_to_grid", "grid_frame", "ort_library", "use_sim_time",
                                       "occupancy", "obstacle_classes", "ground_classes", "band_min",
                                       "band_max", "nominal_ground_z"],
             "values": {"scale": [2, 4], "threads": [2, 2], "observed": [1, true], "deadline_ms": [3, 0.0],
                        "gate": [4, "auto"],
                        "models_dir": [4, models()], "sensor_to_grid": [8, []], "grid_frame": [4, ""],
                        "occupancy": [1, true], "ground_classes": [7, DEFAULT_GROUND_CLASSES],
                        "obstacle_classes": [7, DEFAULT_OBSTACLE_CLASSES], "band_min": [3, 0.0],
                        "band_max": [3, 2.0], "nominal_ground_z": [3, f64::from(KITTI_GROUND_Z)]},
             "refuse": ["scale", [2, 8]]},
            {"op": "sigint", "within_s": 1.0},
        ],
    });
    let out = run_peer(d, &plan);
    assert!(out.contains("peer: types: every struct matches"), "{out}");
    let log = std::fs::read_to_string(d.join("node.log")).unwrap();
    assert!(log.contains("lmsc_node: shut down (engine freed)"), "{log}");
}

#[test]
fn hostile_messages_cost_one_log_line_and_publish_nothing() {
    let _one = serial();
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let s0 = fixture_scan("000000");
    let r0 = reference(&s0, Scale::S1_8, KITTI);
    let plan = json!({
        "node": [node_bin(), "--ros-args", "-p", format!("models_dir:={}", models()), "-p", "scale:=8"],
        "node_log": d.join("node.log"),
        "input": "rt/input",
        "node_fqn": "/lmsc_node",
        "steps": [
            {"op": "hostile", "then": {"op": "scan", "scan": write(d, "000000.bin", &s0),
             "layout": "organized_f32", "reliable": true, "stamp": [42, 0], "expect": write(d, "r0.bin", &r0),
             "voxel_size": 1.6, "status": {"scale": 8}}},
            {"op": "sigint", "within_s": 1.0},
        ],
    });
    run_peer(d, &plan);
    let log = std::fs::read_to_string(d.join("node.log")).unwrap();
    let lines: Vec<&str> = log
        .lines()
        .filter(|l| l.contains("rejected a PointCloud2"))
        .collect();
    assert_eq!(
        lines.len(),
        1,
        "six hostile clouds within 5 s: one throttled line, got:\n{log}"
    );
    assert!(lines[0].starts_with("[WARN]"), "{}", lines[0]);
}

#[test]
fn a_params_file_a_namespace_and_the_tf_pose_with_its_fallback() {
    let _one = serial();
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let s0 = fixture_scan("000000");
    // The parameter pose (x + 1 m) until tf has lmsc_grid <- velodyne (x + 2 m).
    let by_param = reference(&s0, Scale::S1_8, x_shift(1.0));
    let by_tf = reference(&s0, Scale::S1_8, x_shift(2.0));
    assert_ne!(by_param, by_tf);
    assert_ne!(by_param, reference(&s0, Scale::S1_8, KITTI));
    // Occupancy parameters from the file (a list, a comma-separated string, a number) shape ~/occupancy:
    // a lower band, vegetation as ground.
    let options = OccupancyOptions {
        ground_classes: vec![9, 10, 11, 12, 17, 15],
        obstacle_classes: vec![1, 2, 3, 4, 5, 6, 7, 8, 13, 14, 16, 18, 19],
        band_max: 1.2,
        ..OccupancyOptions::default()
    };
    let g_param = occupancy_reference(d, "g_param.bin", &s0, Scale::S1_8, x_shift(1.0), &options);
    let g_tf = occupancy_reference(d, "g_tf.bin", &s0, Scale::S1_8, x_shift(2.0), &options);
    let g_default = occupancy_reference(
        d,
        "g_default.bin",
        &s0,
        Scale::S1_8,
        x_shift(2.0),
        &OccupancyOptions::default(),
    );
    assert_ne!(
        std::fs::read(g_tf["expect"].as_str().unwrap()).unwrap(),
        std::fs::read(g_default["expect"].as_str().unwrap()).unwrap(),
        "the occupancy parameters must change the map, or the test shows nothing"
    );
    let yaml = format!(
        "/**:\n  ros__parameters:\n    use_sim_time: false\n    some_other_nodes_param: 3\n\
         /robot/lmsc_node:\n  ros__parameters:\n    models_dir: {}\n    scale: 8\n    threads: 1\n\
         \x20   grid_frame: lmsc_grid\n    sensor_to_grid: [1, 0, 0, 1.0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1]\n\
         \x20   ground_classes: [9, 10, 11, 12, 17, 15]\n    obstacle_classes: \"1,2,3,4,5,6,7,8,13,14,16,18,19\"\n\
         \x20   band_max: 1.2\n",
        models()
    );
    let params_file = write(d, "lmsc.yaml", yaml.as_bytes());
    let scan = write(d, "000000.bin", &s0);
    let plan = json!({
        "node": [node_bin(), "--ros-args", "-r", "__ns:=/robot", "--params-file", params_file],
        "node_log": d.join("node.log"),
        "input": "rt/robot/input",
        "node_fqn": "/robot/lmsc_node",
        "steps": [
            {"op": "scan", "name": "before tf", "scan": scan, "layout": "organized_f32", "reliable": false,
             "stamp": [10, 0], "expect": write(d, "param.bin", &by_param), "voxel_size": 1.6,
             "occupancy": g_param, "status": {"scale": 8, "pose": "fallback:sensor_to_grid"}},
            {"op": "tf_static", "parent": "lmsc_grid", "child": "velodyne", "xyz": [2.0, 0.0, 0.0],
             "quat": [0.0, 0.0, 0.0, 1.0]},
            {"op": "scan", "name": "with tf", "scan": scan, "layout": "f64", "reliable": false,
             "stamp": [11, 0], "expect": write(d, "tf.bin", &by_tf), "voxel_size": 1.6,
             "occupancy": g_tf, "status": {"scale": 8, "pose": "tf"}},
            {"op": "params", "names": ["scale", "grid_frame", "sensor_to_grid", "threads"],
             "values": {"scale": [2, 8], "threads": [2, 1], "grid_frame": [4, "lmsc_grid"],
                        "ground_classes": [7, [9, 10, 11, 12, 17, 15]], "band_max": [3, f64::from(1.2f32)],
                        "obstacle_classes": [7, [1, 2, 3, 4, 5, 6, 7, 8, 13, 14, 16, 18, 19]],
                        "sensor_to_grid": [8, [1.0, 0.0, 0.0, 1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0]]}},
            {"op": "sigint", "within_s": 1.0},
        ],
    });
    run_peer(d, &plan);
    let log = std::fs::read_to_string(d.join("node.log")).unwrap();
    assert!(log.contains("no tf lmsc_grid <- \"velodyne\""), "{log}");
    assert!(
        log.contains("some_other_nodes_param"),
        "the wildcard section's other names are reported: {log}"
    );
}

#[test]
fn the_deadline_mode_walks_from_the_coarsest_scale_to_the_finest_that_fits() {
    let _one = serial();
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let s0 = fixture_scan("000000");
    let scan = write(d, "000000.bin", &s0);
    // A deadline no scale misses: 1:8 first, then one finer per scan (lmsc_runtime::anytime).
    let steps: Vec<_> = [Scale::S1_8, Scale::S1_4, Scale::S1_2, Scale::S1_1]
        .into_iter()
        .enumerate()
        .map(|(k, s)| {
            json!({"op": "scan", "name": format!("scan {k} at 1:{}", s.factor()), "scan": scan,
                   "layout": "organized_f32", "reliable": true, "stamp": [k, 0], "timeout": 120,
                   "expect": write(d, &format!("r{k}.bin"), &reference(&s0, s, KITTI)),
                   "voxel_size": 0.2 * s.factor() as f64, "status": {"scale": s.factor()}})
        })
        .chain([json!({"op": "sigint", "within_s": 1.0})])
        .collect();
    let plan = json!({
        "node": [node_bin(), "--ros-args", "-p", format!("models_dir:={}", models()), "-p", "deadline_ms:=1000000"],
        "node_log": d.join("node.log"),
        "input": "rt/input",
        "node_fqn": "/lmsc_node",
        "steps": steps,
    });
    run_peer(d, &plan);
}

#[test]
fn bad_parameters_stop_the_node_with_one_line() {
    let m = format!("models_dir:={}", models());
    let cases: [(&[&str], i32, &str); 8] = [
        (
            &["--ros-args", "-p", "scale:=4"],
            2,
            "models_dir is not set",
        ),
        (
            &["--ros-args", "-p", &m, "-p", "scale:=3"],
            2,
            "parameter scale (-p scale:=3)",
        ),
        (
            &["--ros-args", "-p", &m, "-p", "treads:=2"],
            2,
            "unknown parameter \"treads\"",
        ),
        (
            &["--ros-args", "-p", &m, "-p", "sensor_to_grid:=[1,0,0]"],
            2,
            "16 numbers",
        ),
        (
            &["--ros-args", "-p", "models_dir:=/no/such/models"],
            1,
            "cannot open /no/such/models",
        ),
        (&["--points", "x"], 2, "after --ros-args"),
        (
            &["--ros-args", "-p", &m, "-p", "ground_classes:=1"],
            2,
            "occupancy parameters: class 1 is in both",
        ),
        (
            &["--ros-args", "-p", &m, "-p", "band_max:=high"],
            2,
            "parameter band_max (-p band_max:=high)",
        ),
    ];
    for (args, code, want) in cases {
        let out = Command::new(node_bin()).args(args).output().unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(code), "{args:?}: {err}");
        let lines: Vec<&str> = err.lines().collect();
        assert_eq!(lines.len(), 1, "{args:?}: one line, got {err}");
        assert!(
            lines[0].starts_with("lmsc_node: error: ") && lines[0].contains(want),
            "{args:?}: {err}"
        );
    }
    let help = Command::new(node_bin()).arg("--help").output().unwrap();
    assert!(help.status.success() && String::from_utf8_lossy(&help.stdout).contains("models_dir"));
}
