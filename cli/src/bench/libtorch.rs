//! The libtorch eager forward of the same weights, timed by the trainer beside this executable: what a
//! PyTorch-in-Rust user would run, for comparison.

use super::{resolved_threads, BenchArgs, Record};
use anyhow::anyhow;
use lmsc_runtime::engine::Manifest;
use lmsc_runtime::grid::Scale;
use serde::Deserialize;
use std::process::Command;

#[derive(Deserialize)]
struct TorchTiming {
    scale: String,
    median_ms: f64,
    min_ms: f64,
}

/// Times the same weights in libtorch through the trainer next to this executable, when possible.
pub(super) fn libtorch(
    args: &BenchArgs,
    manifest: Option<&Manifest>,
    ort: &[(Scale, f64)],
) -> Vec<Record> {
    let note = |text: String| vec![Record::Note { text }];
    let Some(trainer) = std::env::current_exe()
        .ok()
        .and_then(|e| e.parent().map(|d| d.join("trainer")))
        .filter(|t| t.is_file())
    else {
        return note(
            "libtorch comparison skipped: no `trainer` binary next to lmsc-runtime (build it with \
             `cargo build --release -p trainer` into the same target directory)"
                .to_string(),
        );
    };
    let checkpoint = match manifest.and_then(|m| m.checkpoint_in(&args.models)) {
        Some(c) if c.exists() => c,
        Some(c) => {
            return note(format!(
                "libtorch comparison skipped: the manifest's checkpoint {} does not exist",
                c.display()
            ))
        }
        None => {
            return note(format!(
                "libtorch comparison skipped: {} has no manifest with a \"checkpoint\" entry",
                args.models.display()
            ))
        }
    };
    let mut records = Vec::new();
    for &(scale, ort_p50) in ort {
        let run = Command::new(&trainer)
            .arg("bench-forward")
            .arg("--checkpoint")
            .arg(&checkpoint)
            .arg("--scales")
            .arg(scale.name())
            .arg("--iters")
            .arg(args.iters.to_string())
            .arg("--threads")
            .arg(resolved_threads(args).to_string())
            .args(
                args.grid
                    .map(|g| vec!["--grid".to_string(), g.to_string()])
                    .unwrap_or_default(),
            )
            .arg("--json")
            .output();
        let result = run
            .map_err(|e| anyhow!("cannot start {}: {e}", trainer.display()))
            .and_then(|o| {
                if o.status.success() {
                    Ok(String::from_utf8_lossy(&o.stdout).into_owned())
                } else {
                    let err = String::from_utf8_lossy(&o.stderr).into_owned();
                    Err(anyhow!(
                        "{}",
                        err.lines()
                            .rev()
                            .find(|l| !l.trim().is_empty())
                            .unwrap_or("failed")
                    ))
                }
            })
            .and_then(|text| {
                text.lines()
                    .filter_map(|l| serde_json::from_str::<TorchTiming>(l).ok())
                    .find(|t| t.scale.parse::<Scale>().ok() == Some(scale))
                    .ok_or_else(|| anyhow!("no JSON line for scale {scale} in its output"))
            });
        records.push(match result {
            Ok(t) => Record::Libtorch {
                scale: scale.name().to_string(),
                median_ms: t.median_ms,
                min_ms: t.min_ms,
                ort_p50_ms: ort_p50,
                speedup: t.median_ms / ort_p50,
            },
            Err(e) => Record::Note {
                text: format!("libtorch comparison at {scale} failed: trainer bench-forward: {e}"),
            },
        });
    }
    records
}
