//! Reading parameter values from YAML as rcl types them: the shared conversions of [`crate::params`]
//! and [`crate::occupancy`].

use yaml_rust2::Yaml;

/// A string parameter; `~` (nothing) is the empty string.
pub fn string(v: &Yaml) -> Option<String> {
    match v {
        Yaml::String(s) => Some(s.clone()),
        Yaml::Null => Some(String::new()),
        _ => None,
    }
}

/// A double parameter also takes an integer (`-p deadline_ms:=100`).
pub fn number(v: &Yaml) -> Option<f64> {
    match v {
        Yaml::Integer(i) => Some(*i as f64),
        Yaml::Real(_) => v.as_f64(),
        _ => None,
    }
}

/// A value as an error message shows it.
pub fn show(v: &Yaml) -> String {
    match v {
        Yaml::Real(s) | Yaml::String(s) => format!("{s:?}"),
        Yaml::Integer(i) => i.to_string(),
        Yaml::Boolean(b) => b.to_string(),
        Yaml::Array(a) => format!("a list of {}", a.len()),
        Yaml::Hash(_) => "a map".into(),
        Yaml::Null => "nothing".into(),
        _ => format!("{v:?}"),
    }
}
