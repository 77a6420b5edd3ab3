//! The node's parameters: defaults, then `--params-file` files in ROS 2's `ros__parameters` form, then
//! `-p` overrides, each later source winning; every value checked against its declared type and range
//! before the node starts, so a bad one stops it with one line naming the parameter and the source.
//!
//! A file section applies when its key path matches the node's fully qualified name: `lmsc_node:` (the
//! root namespace), `/robot/lmsc_node:`, a nested `robot: {lmsc_node: ...}`, or wildcards (`/**`,
//! `/**/lmsc_node`, `/*/lmsc_node`). Names unknown to this node are an error in a section or `-p` meant
//! for it, and are passed over in a wildcard section (it is shared by every node of a launch).

use crate::args::RosArgs;
use crate::occupancy::{self, OccupancyParams};
use crate::yaml::{number, show, string};
use crate::Error;
use lmsc_runtime::engine::Gate;
use lmsc_runtime::grid::Scale;
use lmsc_runtime::voxelize::SensorPose;
use ros2_client::ParameterValue;
use std::path::PathBuf;
use yaml_rust2::{Yaml, YamlLoader};

/// The checked parameters.
#[derive(Clone, Debug, PartialEq)]
pub struct Params {
    /// Folder of `manifest.json` and `lmsc_1_*.onnx`.
    pub models_dir: PathBuf,
    /// `libonnxruntime.so` to load; `None` searches (`ORT_DYLIB_PATH`, then the usual places).
    pub ort_library: Option<PathBuf>,
    /// Fixed scale, used unless `deadline_ms` > 0.
    pub scale: Scale,
    /// > 0: the anytime mode, the finest scale whose latency fits this many milliseconds per scan.
    pub deadline_ms: f64,
    /// Intra-op threads; 0 lets ONNX Runtime choose.
    pub threads: usize,
    /// The observed-voxel rule (no voxel the scan hit is labelled empty).
    pub observed: bool,
    /// Whether the 1:1 head is computed only near what the coarse heads and the scan see.
    pub gate: Gate,
    /// Sensor frame -> grid frame, row-major 4x4; `None`: mounted like KITTI's HDL-64E.
    pub sensor_to_grid: Option<[f64; 16]>,
    /// When set, the pose comes from tf (grid_frame <- the cloud's frame), this parameter's pose
    /// (or the KITTI mount) only when tf has none.
    pub grid_frame: String,
    /// The built-in ROS 2 parameter; the node stamps outputs with the input's header either way.
    pub use_sim_time: bool,
    /// `~/occupancy` and the projection's options.
    pub occupancy: OccupancyParams,
}

impl Default for Params {
    fn default() -> Self {
        Params {
            models_dir: PathBuf::new(),
            ort_library: None,
            scale: Scale::S1_4,
            deadline_ms: 0.0,
            threads: 2,
            observed: true,
            gate: Gate::Auto,
            sensor_to_grid: None,
            grid_frame: String::new(),
            use_sim_time: false,
            occupancy: OccupancyParams::default(),
        }
    }
}

/// The names this node declares, in the order `--help` lists them: its own, then the occupancy
/// grid's ([`occupancy::NAMES`]).
pub const NAMES: [&str; 15] = [
    "models_dir",
    "scale",
    "deadline_ms",
    "threads",
    "observed",
    "gate",
    "sensor_to_grid",
    "grid_frame",
    "ort_library",
    occupancy::NAMES[0],
    occupancy::NAMES[1],
    occupancy::NAMES[2],
    occupancy::NAMES[3],
    occupancy::NAMES[4],
    occupancy::NAMES[5],
];

impl Params {
    /// The parameters as ROS 2 declares them (name, typed value), for the parameter services.
    pub fn declared(&self) -> Vec<(&'static str, ParameterValue)> {
        let path = |p: &Option<PathBuf>| p.as_ref().map(|p| p.display().to_string());
        let mut d = vec![
            (
                "models_dir",
                ParameterValue::String(self.models_dir.display().to_string()),
            ),
            ("scale", ParameterValue::Integer(self.scale.factor() as i64)),
            ("deadline_ms", ParameterValue::Double(self.deadline_ms)),
            ("threads", ParameterValue::Integer(self.threads as i64)),
            ("observed", ParameterValue::Boolean(self.observed)),
            ("gate", ParameterValue::String(self.gate.name().into())),
            (
                "sensor_to_grid",
                ParameterValue::DoubleArray(self.sensor_to_grid.map(Vec::from).unwrap_or_default()),
            ),
            (
                "grid_frame",
                ParameterValue::String(self.grid_frame.clone()),
            ),
            (
                "ort_library",
                ParameterValue::String(path(&self.ort_library).unwrap_or_default()),
            ),
        ];
        d.extend(self.occupancy.declared());
        d
    }

    /// The parameter pose, checked rigid at load.
    pub fn pose(&self) -> Option<SensorPose> {
        self.sensor_to_grid
            .and_then(|m| SensorPose::from_matrix(matrix(&m)).ok())
    }
}

/// Row-major 16 -> 4x4.
pub fn matrix(m: &[f64; 16]) -> [[f64; 4]; 4] {
    let mut out = [[0.0; 4]; 4];
    for (i, v) in m.iter().enumerate() {
        out[i / 4][i % 4] = *v;
    }
    out
}

/// Reads the parameters the command line names (files first, then `-p`). The second value lists the
/// wildcard-section names this node passed over, for one log line.
pub fn load(args: &RosArgs) -> Result<(Params, Vec<String>), Error> {
    let fqn = args.fully_qualified_name();
    let mut p = Params::default();
    let mut models_dir_set = false;
    let mut ignored = Vec::new();
    for file in &args.params_files {
        let text = std::fs::read_to_string(file).map_err(|e| {
            Error::Config(format!(
                "--params-file {}: cannot read it: {e}",
                file.display()
            ))
        })?;
        let origin = format!("--params-file {}", file.display());
        for (name, value, strict) in file_values(&text, &fqn, &origin)? {
            let known = apply(&mut p, &name, &value, strict, &origin)?;
            models_dir_set |= known && name == "models_dir";
            if !known {
                ignored.push(name);
            }
        }
    }
    for (name, text) in &args.params {
        let origin = format!("-p {name}:={text}");
        let value = scalar(text, &origin)?;
        apply(&mut p, name, &value, true, &origin)?;
        models_dir_set |= name == "models_dir";
    }
    p.occupancy.check()?;
    if !models_dir_set || p.models_dir.as_os_str().is_empty() {
        return Err(Error::Config(
            "parameter models_dir is not set: pass -p models_dir:=DIR (the folder of manifest.json \
             and lmsc_1_*.onnx, e.g. the repository's models/)"
                .into(),
        ));
    }
    Ok((p, ignored))
}

/// A `-p` value: YAML, as rcl reads it (`4` an integer, `4.0` a double, `[1, 0]` an array).
fn scalar(text: &str, origin: &str) -> Result<Yaml, Error> {
    let docs = YamlLoader::load_from_str(text)
        .map_err(|e| Error::Config(format!("{origin}: the value is not YAML: {e}")))?;
    Ok(docs
        .into_iter()
        .next()
        .unwrap_or_else(|| Yaml::String(String::new())))
}

/// (name, value, strict) for every parameter of the sections of `text` that match `fqn`.
fn file_values(text: &str, fqn: &str, origin: &str) -> Result<Vec<(String, Yaml, bool)>, Error> {
    let docs = YamlLoader::load_from_str(text)
        .map_err(|e| Error::Config(format!("{origin}: not YAML: {e}")))?;
    let mut sections = Vec::new();
    for doc in &docs {
        find_sections(doc, &mut Vec::new(), &mut sections, origin)?;
    }
    if sections.is_empty() && !docs.is_empty() {
        return Err(Error::Config(format!(
            "{origin}: no `ros__parameters:` section; write `lmsc_node:` (or `/**:`) then \
             `ros__parameters:` above the parameters"
        )));
    }
    let node: Vec<&str> = fqn.split('/').filter(|t| !t.is_empty()).collect();
    let mut out = Vec::new();
    for (path, params) in sections {
        let pattern: Vec<&str> = path.iter().map(String::as_str).collect();
        if !matches(&pattern, &node) {
            continue;
        }
        let strict = !pattern.iter().any(|t| t.contains('*'));
        let Yaml::Hash(h) = params else {
            return Err(Error::Config(format!(
                "{origin}: `ros__parameters` of /{} must map names to values",
                path.join("/")
            )));
        };
        flatten(
            h,
            "",
            &mut |name, v| out.push((name, v.clone(), strict)),
            origin,
        )?;
    }
    Ok(out)
}

/// Collects (key path, the `ros__parameters` value) under `y`; keys split on '/'.
fn find_sections<'a>(
    y: &'a Yaml,
    path: &mut Vec<String>,
    out: &mut Vec<(Vec<String>, &'a Yaml)>,
    origin: &str,
) -> Result<(), Error> {
    let Yaml::Hash(h) = y else {
        return Ok(());
    };
    for (k, v) in h {
        let Some(key) = k.as_str() else {
            return Err(Error::Config(format!(
                "{origin}: key {k:?} is not a node name"
            )));
        };
        if key == "ros__parameters" {
            out.push((path.clone(), v));
            continue;
        }
        let n = path.len();
        path.extend(key.split('/').filter(|t| !t.is_empty()).map(String::from));
        find_sections(v, path, out, origin)?;
        path.truncate(n);
    }
    Ok(())
}

/// rcl's node-name wildcards: `**` any number of tokens, `*` exactly one.
fn matches(pattern: &[&str], name: &[&str]) -> bool {
    match (pattern.first(), name.first()) {
        (None, None) => true,
        (Some(&"**"), _) => {
            matches(&pattern[1..], name) || (!name.is_empty() && matches(pattern, &name[1..]))
        }
        (Some(&p), Some(&n)) => (p == "*" || p == n) && matches(&pattern[1..], &name[1..]),
        _ => false,
    }
}

/// Nested maps under `ros__parameters` name parameters with dots (`a: {b: 1}` is `a.b`).
fn flatten(
    h: &yaml_rust2::yaml::Hash,
    prefix: &str,
    f: &mut dyn FnMut(String, &Yaml),
    origin: &str,
) -> Result<(), Error> {
    for (k, v) in h {
        let key = match k {
            Yaml::String(s) => s.clone(),
            Yaml::Integer(i) => i.to_string(),
            other => {
                return Err(Error::Config(format!(
                    "{origin}: parameter name {other:?} is not a string"
                )))
            }
        };
        let name = if prefix.is_empty() {
            key
        } else {
            format!("{prefix}.{key}")
        };
        match v {
            Yaml::Hash(inner) => flatten(inner, &name, f, origin)?,
            _ => f(name, v),
        }
    }
    Ok(())
}

/// Sets `name` on `p`; false for a name this node does not have (an error when `strict`).
fn apply(p: &mut Params, name: &str, v: &Yaml, strict: bool, origin: &str) -> Result<bool, Error> {
    let bad = |want: &str| {
        Error::Config(format!(
            "parameter {name} ({origin}): expected {want}, got {}",
            show(v)
        ))
    };
    match name {
        "models_dir" => p.models_dir = string(v).ok_or_else(|| bad("a path (string)"))?.into(),
        "ort_library" => {
            let s = string(v).ok_or_else(|| bad("a path (string)"))?;
            p.ort_library = (!s.is_empty()).then(|| s.into());
        }
        "grid_frame" => {
            let s = string(v).ok_or_else(|| bad("a frame name (string)"))?;
            p.grid_frame = s.trim_start_matches('/').to_string();
        }
        "scale" => {
            let want = "an integer 1, 2, 4 or 8";
            let f = v.as_i64().ok_or_else(|| bad(want))?;
            p.scale = usize::try_from(f)
                .ok()
                .and_then(|f| Scale::from_factor(f).ok())
                .ok_or_else(|| bad(want))?;
        }
        "deadline_ms" => {
            let want = "milliseconds >= 0 (0: the fixed scale)";
            let d = number(v).ok_or_else(|| bad(want))?;
            if !(d.is_finite() && d >= 0.0) {
                return Err(bad(want));
            }
            p.deadline_ms = d;
        }
        "threads" => {
            let want = "an integer 0..=256 (0: ONNX Runtime chooses)";
            let t = v.as_i64().ok_or_else(|| bad(want))?;
            p.threads = usize::try_from(t)
                .ok()
                .filter(|&t| t <= 256)
                .ok_or_else(|| bad(want))?;
        }
        "observed" => p.observed = v.as_bool().ok_or_else(|| bad("true or false"))?,
        "gate" => {
            let want = "\"auto\", \"on\" or \"off\"";
            // rcl types an unquoted on/off as a bool: take it as the same word.
            p.gate = match v {
                Yaml::Boolean(true) => Gate::On,
                Yaml::Boolean(false) => Gate::Off,
                _ => string(v)
                    .and_then(|s| s.parse().ok())
                    .ok_or_else(|| bad(want))?,
            };
        }
        "use_sim_time" => p.use_sim_time = v.as_bool().ok_or_else(|| bad("true or false"))?,
        "sensor_to_grid" => {
            let want = "16 numbers (a row-major rigid 4x4), or [] for the KITTI mount";
            let Yaml::Array(a) = v else {
                return Err(bad(want));
            };
            if a.is_empty() {
                p.sensor_to_grid = None;
                return Ok(true);
            }
            let m: Vec<f64> = a
                .iter()
                .map(number)
                .collect::<Option<_>>()
                .ok_or_else(|| bad(want))?;
            let m: [f64; 16] = m.try_into().map_err(|_| bad(want))?;
            SensorPose::from_matrix(matrix(&m)).map_err(|e| {
                Error::Config(format!("parameter sensor_to_grid ({origin}): {e:#}"))
            })?;
            p.sensor_to_grid = Some(m);
        }
        _ if p.occupancy.apply(name, v, origin)? => {}
        _ if strict => {
            return Err(Error::Config(format!(
                "unknown parameter {name:?} ({origin}): this node declares {}",
                NAMES.join(", ")
            )))
        }
        _ => return Ok(false),
    }
    Ok(true)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::args::parse;
    use std::io::Write;

    fn load_args(a: &str) -> Result<Params, Error> {
        load(&parse(a.split_whitespace()).unwrap()).map(|(p, _)| p)
    }

    fn yaml(text: &str) -> tempfile::NamedTempFile {
        let mut f = tempfile::NamedTempFile::new().unwrap();
        f.write_all(text.as_bytes()).unwrap();
        f
    }

    #[test]
    fn command_line_values_are_typed_like_rclcpp_reads_them() {
        let p = load_args("--ros-args -p models_dir:=models -p scale:=8 -p deadline_ms:=100 -p threads:=1 -p observed:=false -p grid_frame:=/map -p gate:=off").unwrap();
        assert_eq!(p.models_dir, PathBuf::from("models"));
        assert_eq!(p.scale, Scale::S1_8);
        assert_eq!((p.deadline_ms, p.threads, p.observed), (100.0, 1, false));
        assert_eq!(p.grid_frame, "map");
        assert_eq!(p.gate, Gate::Off);
        let on = |v: &str| {
            load_args(&format!("--ros-args -p models_dir:=m -p gate:={v}"))
                .unwrap()
                .gate
        };
        assert_eq!(
            (on("true"), on("false"), on("on"), on("auto")),
            (Gate::On, Gate::Off, Gate::On, Gate::Auto)
        );
        let pose = "[1,0,0,0.5,0,1,0,0,0,0,1,-1.0,0,0,0,1]";
        let q = load_args(&format!(
            "--ros-args -p models_dir:=m -p sensor_to_grid:={pose}"
        ))
        .unwrap();
        assert_eq!(q.sensor_to_grid.unwrap()[3], 0.5);
        assert!(q.pose().is_some());
    }

    #[test]
    fn a_params_file_in_ros2_form_is_read_for_this_node_only() {
        let f = yaml(
            "/**:\n  ros__parameters:\n    use_sim_time: false\n    frame_prefix: x\n\
             lmsc_node:\n  ros__parameters:\n    models_dir: /opt/models\n    scale: 2\n    sensor_to_grid: [1.0, 0.0, 0.0, 0.0,  0.0, 1.0, 0.0, 0.0,  0.0, 0.0, 1.0, 0.3,  0.0, 0.0, 0.0, 1.0]\n\
             other_node:\n  ros__parameters:\n    scale: 9\n",
        );
        let a = parse([
            "--ros-args",
            "--params-file",
            f.path().to_str().unwrap(),
            "-p",
            "scale:=1",
        ])
        .unwrap();
        let (p, ignored) = load(&a).unwrap();
        assert_eq!(p.models_dir, PathBuf::from("/opt/models"));
        assert_eq!(p.scale, Scale::S1_1, "-p wins over the file");
        assert_eq!(p.sensor_to_grid.unwrap()[11], 0.3);
        assert_eq!(ignored, ["frame_prefix"]);
        // Nested namespaces and wildcards, with the node moved by __ns.
        let g = yaml("robot:\n  lmsc_node:\n    ros__parameters:\n      models_dir: m\n/**/lmsc_node:\n  ros__parameters:\n    threads: 1\n/*:\n  ros__parameters:\n    threads: 7\n");
        let a = parse([
            "--ros-args",
            "-r",
            "__ns:=/robot",
            "--params-file",
            g.path().to_str().unwrap(),
        ])
        .unwrap();
        let (p, _) = load(&a).unwrap();
        assert_eq!(
            (p.models_dir.to_str(), p.threads),
            (Some("m"), 1),
            "/* is one token: not /robot/lmsc_node"
        );
    }

    #[test]
    fn bad_values_name_the_parameter_and_where_it_came_from() {
        let cases = [
            ("--ros-args -p scale:=4", "models_dir is not set"),
            (
                "--ros-args -p models_dir:=m -p scale:=3",
                "parameter scale (-p scale:=3): expected an integer 1, 2, 4 or 8, got 3",
            ),
            (
                "--ros-args -p models_dir:=m -p scale:=four",
                "parameter scale",
            ),
            (
                "--ros-args -p models_dir:=m -p deadline_ms:=-1",
                "deadline_ms",
            ),
            ("--ros-args -p models_dir:=m -p threads:=1.5", "threads"),
            (
                "--ros-args -p models_dir:=m -p observed:=maybe",
                "true or false",
            ),
            (
                "--ros-args -p models_dir:=m -p gate:=sometimes",
                "parameter gate (-p gate:=sometimes): expected \"auto\", \"on\" or \"off\"",
            ),
            (
                "--ros-args -p models_dir:=m -p sensor_to_grid:=[1,2,3]",
                "16 numbers",
            ),
            (
                "--ros-args -p models_dir:=m -p scal:=4",
                "unknown parameter \"scal\"",
            ),
            (
                "--ros-args -p models_dir:=m -p sensor_to_grid:=[2,0,0,0,0,1,0,0,0,0,1,0,0,0,0,1]",
                "sensor_to_grid",
            ),
        ];
        for (a, want) in cases {
            let e = load_args(a).unwrap_err().to_string();
            assert!(e.contains(want), "{a}: {e}");
        }
        let f = yaml("lmsc_node:\n  ros__parameters:\n    models_dir: m\n    threads: many\n");
        let e = load_args(&format!("--ros-args --params-file {}", f.path().display()))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("threads") && e.contains(&f.path().display().to_string()),
            "{e}"
        );
        let g = yaml("lmsc_node:\n  models_dir: m\n");
        let e = load_args(&format!("--ros-args --params-file {}", g.path().display()))
            .unwrap_err()
            .to_string();
        assert!(e.contains("ros__parameters"), "{e}");
        let e = load_args("--ros-args --params-file /no/such.yaml")
            .unwrap_err()
            .to_string();
        assert!(e.contains("/no/such.yaml"), "{e}");
    }

    #[test]
    fn declared_values_carry_ros2_types() {
        let p = load_args("--ros-args -p models_dir:=m").unwrap();
        let d = p.declared();
        assert_eq!(d.len(), NAMES.len());
        assert!(d.iter().map(|(n, _)| *n).eq(NAMES));
        assert!(matches!(d[1].1, ParameterValue::Integer(4)));
        assert!(matches!(d[2].1, ParameterValue::Double(_)));
        assert!(matches!(&d[5].1, ParameterValue::String(g) if g == "auto"));
        assert!(matches!(&d[6].1, ParameterValue::DoubleArray(v) if v.is_empty()));
    }
}
