//! Absolute caps on what outside data and callers may make the library allocate or start, checked
//! before the allocation: points per cloud (`.pcd`, velodyne `.bin`, PointCloud2), ONNX Runtime threads
//! and sessions per graph, and the size of `tuning.json`. The defaults are far above any real sensor or
//! machine and far below what exhausts one; each is raised or lowered for a process through its
//! environment variable ([`Limits::ENV`]), read once.

use crate::error::{invalid, Result};
use std::sync::OnceLock;

/// The caps in force.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Limits {
    /// Points in one cloud. A 128-beam spinning LiDAR gives ~260 000 per sweep; the default, 4 Mi
    /// points (64 MiB as x, y, z, intensity), leaves room for merged sweeps. `LMSC_MAX_POINTS`.
    pub max_points: usize,
    /// ONNX Runtime intra-op threads and native kernel threads per engine. `LMSC_MAX_THREADS`.
    pub max_threads: usize,
    /// Sessions per graph (`EngineOptions::sessions_per_graph`), each a copy of the graph's working
    /// memory. `LMSC_MAX_SESSIONS`.
    pub max_sessions: usize,
    /// Bytes of a models directory's `tuning.json` (a few KiB when `bench --tune` writes it).
    /// `LMSC_MAX_TUNING_BYTES`.
    pub max_tuning_bytes: u64,
}

impl Limits {
    pub const DEFAULT: Limits = Limits {
        max_points: 4 << 20,
        max_threads: 256,
        max_sessions: 64,
        max_tuning_bytes: 1 << 20,
    };

    /// The variables that override the defaults, in field order.
    pub const ENV: [&'static str; 4] = [
        "LMSC_MAX_POINTS",
        "LMSC_MAX_THREADS",
        "LMSC_MAX_SESSIONS",
        "LMSC_MAX_TUNING_BYTES",
    ];

    /// The defaults with the overrides `var` gives (an environment lookup); an override must be a
    /// positive integer.
    pub fn from_vars(var: impl Fn(&str) -> Option<String>) -> Result<Limits> {
        let get = |name: &str, default: u64| -> Result<u64> {
            match var(name) {
                None => Ok(default),
                Some(v) => v.trim().parse::<u64>().ok().filter(|&n| n > 0).ok_or_else(|| {
                    invalid!("{name}={v:?}: expected a positive whole number (unset it for the default {default})")
                }),
            }
        };
        let d = Limits::DEFAULT;
        let size = |name: &str, default: usize| -> Result<usize> {
            usize::try_from(get(name, default as u64)?)
                .map_err(|_| invalid!("{name} does not fit this machine's address size"))
        };
        Ok(Limits {
            max_points: size(Limits::ENV[0], d.max_points)?,
            max_threads: size(Limits::ENV[1], d.max_threads)?,
            max_sessions: size(Limits::ENV[2], d.max_sessions)?,
            max_tuning_bytes: get(Limits::ENV[3], d.max_tuning_bytes)?,
        })
    }
}

/// The caps of this process: [`Limits::DEFAULT`] with the environment's overrides, read on first use.
pub fn limits() -> Result<Limits> {
    static LIMITS: OnceLock<std::result::Result<Limits, String>> = OnceLock::new();
    LIMITS
        .get_or_init(|| Limits::from_vars(|k| std::env::var(k).ok()).map_err(|e| e.to_string()))
        .clone()
        .map_err(|e| invalid!("{e}"))
}

/// Refuses a cloud of more than [`Limits::max_points`] points; `what` names it.
pub(crate) fn check_points(points: u64, what: impl std::fmt::Display) -> Result<()> {
    let max = limits()?.max_points;
    if points > max as u64 {
        return Err(invalid!(
            "{what}: {points} points is more than the {max} one cloud may hold (LMSC_MAX_POINTS raises the cap)"
        ));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn overrides_must_be_positive_numbers() {
        assert_eq!(Limits::from_vars(|_| None).unwrap(), Limits::DEFAULT);
        let l = Limits::from_vars(|k| (k == "LMSC_MAX_POINTS").then(|| "1000".into())).unwrap();
        assert_eq!(l.max_points, 1000);
        assert_eq!(l.max_threads, Limits::DEFAULT.max_threads);
        for bad in ["0", "-1", "many", ""] {
            let err = Limits::from_vars(|k| (k == "LMSC_MAX_THREADS").then(|| bad.into()))
                .unwrap_err()
                .to_string();
            assert!(err.contains("LMSC_MAX_THREADS"), "{err}");
        }
    }
}
