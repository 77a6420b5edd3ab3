//! The command line of a ROS 2 node, as rcl reads it: `--ros-args` opens a section (closed by `--` or
//! the end) of `-r/--remap FROM:=TO`, `-p/--param NAME:=VALUE`, `--params-file FILE` and
//! `--log-level LEVEL`; `__node:=` and `__ns:=` remaps rename the node and put it in a namespace, and a
//! `NODE:` prefix limits a rule to the node of that name. Names resolve as rcl resolves them: `/a` is
//! absolute, `~/a` is under the node, `a` under its namespace.

use crate::Error;
use std::path::PathBuf;

/// What the command line asked of the node.
#[derive(Clone, Debug, PartialEq)]
pub struct RosArgs {
    /// The node's name (`lmsc_node` unless `-r __node:=NAME`).
    pub node_name: String,
    /// Its namespace, absolute (`/` unless `-r __ns:=/NS`).
    pub namespace: String,
    /// Topic remaps in the order given, the node prefix already applied: (from, to) as written.
    pub remaps: Vec<(String, String)>,
    /// `-p` overrides in the order given: (name, value as YAML text).
    pub params: Vec<(String, String)>,
    /// `--params-file` files in the order given.
    pub params_files: Vec<PathBuf>,
    /// `--log-level`: the threshold for this node's log lines (`debug`, `info`, `warn`, `error`, `fatal`).
    pub log_level: Option<String>,
    /// `-h` / `--help` outside the ROS section.
    pub help: bool,
}

impl RosArgs {
    /// The node's fully qualified name, `/ns/name`.
    pub fn fully_qualified_name(&self) -> String {
        join(&self.namespace, &self.node_name)
    }

    /// The absolute topic name for `name` after remapping: the first rule whose `from` resolves to the
    /// same name wins, as in rcl.
    pub fn resolve_topic(&self, name: &str) -> Result<String, Error> {
        let resolved = resolve(name, &self.namespace, &self.node_name)?;
        for (from, to) in &self.remaps {
            if resolve(from, &self.namespace, &self.node_name)? == resolved {
                return resolve(to, &self.namespace, &self.node_name);
            }
        }
        Ok(resolved)
    }
}

/// The command-line help.
pub const USAGE: &str = "\
usage: lmsc_ros2_node [--ros-args [-p NAME:=VALUE] [-r FROM:=TO] [--params-file FILE] [--log-level LEVEL] [--]]

Semantic scene completion of LiDAR scans as a ROS 2 node (node lmsc_node).
Subscribes: input (sensor_msgs/msg/PointCloud2, best effort or reliable); /tf, /tf_static with grid_frame.
Publishes:  ~/voxels (PointCloud2), ~/markers (visualization_msgs/msg/MarkerArray), ~/status (std_msgs/msg/String).
Parameters: models_dir (required), scale (4), deadline_ms (0: fixed scale), threads (2), observed (true),
            gate (\"auto\", \"on\", \"off\"), sensor_to_grid (16 doubles, row-major), grid_frame (\"\"), ort_library (\"\").
Example:    lmsc_ros2_node --ros-args -p models_dir:=models -p scale:=4 -r input:=/points";

/// Parses the arguments after the program name.
pub fn parse<I, S>(args: I) -> Result<RosArgs, Error>
where
    I: IntoIterator<Item = S>,
    S: Into<String>,
{
    let mut out = RosArgs {
        node_name: "lmsc_node".into(),
        namespace: "/".into(),
        remaps: Vec::new(),
        params: Vec::new(),
        params_files: Vec::new(),
        log_level: None,
        help: false,
    };
    // Node renames apply after every rule is read: `-r other_node:__ns:=/x` must not match a node that a
    // later `__node:=other_node` renames.
    let mut node_rules: Vec<(Option<String>, String, String)> = Vec::new();
    let mut it = args.into_iter().map(Into::into);
    let mut in_ros = false;
    let value = |it: &mut dyn Iterator<Item = String>, flag: &str| {
        it.next()
            .ok_or_else(|| Error::Config(format!("{flag} needs a value after it")))
    };
    while let Some(a) = it.next() {
        if !in_ros {
            match a.as_str() {
                "--ros-args" => in_ros = true,
                "-h" | "--help" => out.help = true,
                other => {
                    return Err(Error::Config(format!(
                        "unknown argument {other:?}: ROS arguments go after --ros-args (try --help)"
                    )))
                }
            }
            continue;
        }
        match a.as_str() {
            "--" => in_ros = false,
            "--ros-args" => {}
            "-r" | "--remap" => {
                let rule = value(&mut it, &a)?;
                let (node, from, to) = split_rule(&rule, "-r")?;
                match from.as_str() {
                    "__node" | "__name" | "__ns" => node_rules.push((node, from, to)),
                    _ if node.as_deref().is_none_or(|n| n == out.node_name) => {
                        out.remaps.push((from, to))
                    }
                    _ => {}
                }
            }
            "-p" | "--param" => {
                let rule = value(&mut it, &a)?;
                let (node, name, v) = split_rule(&rule, "-p")?;
                if node.as_deref().is_none_or(|n| n == out.node_name) {
                    out.params.push((name, v));
                }
            }
            "--params-file" => out.params_files.push(value(&mut it, &a)?.into()),
            "--log-level" => {
                let v = value(&mut it, &a)?;
                // `--log-level NAME:=LEVEL` sets one logger's level; ours is the node's name.
                let level = match v.split_once(":=") {
                    Some((logger, level)) if logger == out.node_name => level.to_string(),
                    Some(_) => continue,
                    None => v,
                };
                let l = level.to_ascii_lowercase();
                if !["debug", "info", "warn", "error", "fatal"].contains(&l.as_str()) {
                    return Err(Error::Config(format!(
                        "--log-level {level:?}: expected debug, info, warn, error or fatal"
                    )));
                }
                out.log_level = Some(l);
            }
            // Accepted for compatibility with launch files; nothing here depends on them.
            "--disable-rosout-logs"
            | "--enable-rosout-logs"
            | "--disable-stdout-logs"
            | "--enable-stdout-logs"
            | "--disable-external-lib-logs"
            | "--enable-external-lib-logs" => {}
            "-e" | "--enclave" => {
                value(&mut it, &a)?;
            }
            other => {
                return Err(Error::Config(format!(
                    "unknown ROS argument {other:?}: expected -p NAME:=VALUE, -r FROM:=TO, \
                     --params-file FILE or --log-level LEVEL"
                )))
            }
        }
    }
    for (node, from, to) in node_rules {
        if node.as_deref().is_some_and(|n| n != out.node_name) {
            continue;
        }
        if from == "__ns" {
            let ns = if to.starts_with('/') {
                to
            } else {
                format!("/{to}")
            };
            check_namespace(&ns)?;
            out.namespace = ns.trim_end_matches('/').to_string();
            if out.namespace.is_empty() {
                out.namespace = "/".into();
            }
        } else {
            check_token(&to, "node name")?;
            out.node_name = to;
        }
    }
    Ok(out)
}

/// `[NODE:]FROM:=TO` -> (node, from, to).
fn split_rule(rule: &str, flag: &str) -> Result<(Option<String>, String, String), Error> {
    let (lhs, rhs) = rule.split_once(":=").ok_or_else(|| {
        Error::Config(format!("{flag} {rule:?}: expected NAME:=VALUE (with ':=')"))
    })?;
    let (node, name) = match lhs.split_once(':') {
        Some((n, rest)) => (Some(n.to_string()), rest),
        None => (None, lhs),
    };
    if name.is_empty() {
        return Err(Error::Config(format!(
            "{flag} {rule:?}: the name before ':=' is empty"
        )));
    }
    Ok((node, name.to_string(), rhs.to_string()))
}

fn join(ns: &str, name: &str) -> String {
    if ns == "/" {
        format!("/{name}")
    } else {
        format!("{ns}/{name}")
    }
}

/// The absolute name of `name` for a node `node` in namespace `ns`, checked token by token.
pub fn resolve(name: &str, ns: &str, node: &str) -> Result<String, Error> {
    let full = if name.starts_with('/') {
        name.to_string()
    } else if name == "~" {
        join(ns, node)
    } else if let Some(rest) = name.strip_prefix("~/") {
        format!("{}/{rest}", join(ns, node))
    } else {
        join(ns, name)
    };
    let tokens: Vec<&str> = full[1..].split('/').collect();
    if tokens.iter().any(|t| t.is_empty()) {
        return Err(Error::Config(format!(
            "topic name {name:?}: empty token (doubled or trailing '/')"
        )));
    }
    for t in tokens {
        check_token(t, &format!("topic name {name:?}"))?;
    }
    Ok(full)
}

fn check_namespace(ns: &str) -> Result<(), Error> {
    let body = ns.trim_start_matches('/').trim_end_matches('/');
    if body.is_empty() {
        return Ok(());
    }
    for t in body.split('/') {
        check_token(t, &format!("namespace {ns:?}"))?;
    }
    Ok(())
}

/// A name token: a letter or '_' first, then letters, digits and '_' (rcl's rule).
fn check_token(t: &str, what: &str) -> Result<(), Error> {
    let mut c = t.chars();
    let ok = c
        .next()
        .is_some_and(|f| f.is_ascii_alphabetic() || f == '_')
        && c.all(|ch| ch.is_ascii_alphanumeric() || ch == '_');
    if ok {
        Ok(())
    } else {
        Err(Error::Config(format!(
            "{what}: {t:?} is not a valid name (letters, digits and '_', not starting with a digit)"
        )))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn p(a: &str) -> RosArgs {
        parse(a.split_whitespace()).unwrap()
    }

    #[test]
    fn the_readme_command_line_parses_as_rclcpp_would() {
        let a = p("--ros-args -p models_dir:=models -p scale:=4 -r input:=/points");
        assert_eq!(a.fully_qualified_name(), "/lmsc_node");
        assert_eq!(
            a.params,
            [
                ("models_dir".into(), "models".into()),
                ("scale".into(), "4".into())
            ]
        );
        assert_eq!(a.resolve_topic("input").unwrap(), "/points");
        assert_eq!(a.resolve_topic("~/voxels").unwrap(), "/lmsc_node/voxels");
        assert_eq!(a.resolve_topic("/tf").unwrap(), "/tf");
    }

    #[test]
    fn node_and_namespace_remaps_move_every_relative_name() {
        let a = p("--ros-args -r __node:=lmsc -r __ns:=/robot/front --params-file a.yaml -- --ros-args --params-file b.yaml");
        assert_eq!(a.fully_qualified_name(), "/robot/front/lmsc");
        assert_eq!(a.resolve_topic("input").unwrap(), "/robot/front/input");
        assert_eq!(
            a.resolve_topic("~/status").unwrap(),
            "/robot/front/lmsc/status"
        );
        assert_eq!(
            a.params_files,
            [PathBuf::from("a.yaml"), PathBuf::from("b.yaml")]
        );
        // A remap written against the node's own relative name matches after the rename too.
        let b = p(
            "--ros-args -r __ns:=/r -r input:=points -r lmsc_node:~/voxels:=/v -r other:input:=/x",
        );
        assert_eq!(b.resolve_topic("input").unwrap(), "/r/points");
        assert_eq!(b.resolve_topic("~/voxels").unwrap(), "/v");
    }

    #[test]
    fn rules_for_another_node_are_ignored() {
        let a = p("--ros-args -r other:__node:=x -p other:scale:=1 -p lmsc_node:scale:=2");
        assert_eq!(a.node_name, "lmsc_node");
        assert_eq!(a.params, [("scale".into(), "2".into())]);
    }

    #[test]
    fn malformed_command_lines_say_what_is_wrong() {
        let cases = [
            ("models", "after --ros-args"),
            ("--ros-args -p scale=4", "':='"),
            ("--ros-args -p", "needs a value"),
            ("--ros-args -x", "unknown ROS argument"),
            ("--ros-args -r __node:=9lives", "not a valid name"),
            ("--ros-args --log-level loud", "--log-level"),
            ("--ros-args -p :=3", "empty"),
        ];
        for (args, want) in cases {
            let e = parse(args.split_whitespace()).unwrap_err().to_string();
            assert!(e.contains(want), "{args:?}: {e}");
        }
        let a = p("--ros-args -r input:=/a//b");
        assert!(a.resolve_topic("input").is_err());
    }

    #[test]
    fn help_and_log_level_are_read() {
        assert!(p("--help").help);
        assert_eq!(
            p("--ros-args --log-level WARN").log_level.as_deref(),
            Some("warn")
        );
        assert_eq!(p("--ros-args --log-level other:=debug").log_level, None);
        assert_eq!(
            p("--ros-args --log-level lmsc_node:=debug")
                .log_level
                .as_deref(),
            Some("debug")
        );
    }
}
