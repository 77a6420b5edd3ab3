//! The stage bookkeeping: each stage's wall time, this run's and its first complete run's.

use lmsc_runtime::fsutil::write_atomic;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// Wall time per stage, printed at the end and written into the card. `RUN/stages.json` keeps each
/// stage's first complete run, so a resumed job (whose finished stages take no time) still reports what
/// the work cost.
#[derive(Default)]
pub struct Stages {
    done: Vec<(String, f64)>,
    current: Option<(String, Instant)>,
    first: std::collections::BTreeMap<String, f64>,
    path: Option<PathBuf>,
}

impl Stages {
    pub(super) fn new(run: &Path) -> Self {
        let path = run.join("stages.json");
        let first = std::fs::read(&path)
            .ok()
            .and_then(|b| serde_json::from_slice(&b).ok())
            .unwrap_or_default();
        Stages {
            first,
            path: Some(path),
            ..Default::default()
        }
    }

    pub(super) fn start(&mut self, what: &str) {
        self.finish();
        eprintln!("\n== {what}");
        self.current = Some((what.to_string(), Instant::now()));
    }

    pub(super) fn finish(&mut self) {
        if let Some((w, t)) = self.current.take() {
            let secs = t.elapsed().as_secs_f64();
            self.first.entry(w.clone()).or_insert(secs);
            self.done.push((w, secs));
            if let (Some(p), Ok(json)) = (&self.path, serde_json::to_vec_pretty(&self.first)) {
                if p.parent().is_some_and(|d| d.is_dir()) {
                    // Best effort: losing the record only loses the "first run" column.
                    let _ = write_atomic(p, &json);
                }
            }
        }
    }

    pub fn table(&self) -> String {
        let mut s = String::from("| stage | this run | first run |\n|---|---|---|\n");
        let (mut now, mut first) = (0.0, 0.0);
        for (w, t) in &self.done {
            let f = self.first.get(w).copied().unwrap_or(*t);
            (now, first) = (now + t, first + f);
            s += &format!("| {w} | {:.1} min | {:.1} min |\n", t / 60.0, f / 60.0);
        }
        s += &format!(
            "| all | {:.1} min | {:.1} min |\n",
            now / 60.0,
            first / 60.0
        );
        s
    }
}
