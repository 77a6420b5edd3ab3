//! What a finished run did, the lines `lmsc-runtime` prints about it, and the tally that counts it
//! frame by frame.

use super::Outcome;
use anyhow::Result;
use lmsc_runtime::grid::Scale;
use lmsc_runtime::latency::percentile_ms;
use lmsc_runtime::metrics::Report;
use std::fmt;
use std::time::Duration;

/// What a finished run did.
#[derive(Clone, Debug, Default)]
pub struct RunSummary {
    pub scale: Option<Scale>,
    pub frames: usize,
    pub processed: usize,
    pub skipped: usize,
    pub failed: usize,
    pub non_finite_points: usize,
    /// Engine time per processed frame.
    pub inference: Vec<Duration>,
    /// Read + voxelize + infer + write per processed frame.
    pub per_frame: Vec<Duration>,
    pub wall: Duration,
    pub evaluated: usize,
    pub eval_missing: usize,
    pub report: Option<Report>,
    /// Said once per run: e.g. that the inputs look like v1.0 files read as v1.1.
    pub notice: Option<String>,
    /// How the graph runs, when it is not as asked ([`GraphInfo::notice`](lmsc_runtime::engine::GraphInfo)).
    pub graph_notices: Vec<String>,
    /// Every frame ran flip-averaged (`--tta`): its inference time is two passes and the averaging.
    pub tta: bool,
}

impl fmt::Display for RunSummary {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let ms = |d: &[Duration], p| {
            percentile_ms(d, p).map_or("-".to_string(), |v| format!("{v:.1} ms"))
        };
        writeln!(
            f,
            "frames: {} ({} processed, {} skipped as complete, {} failed) at scale {}",
            self.frames,
            self.processed,
            self.skipped,
            self.failed,
            self.scale.map_or("-", Scale::name)
        )?;
        writeln!(
            f,
            "latency (inference{}): p50 {}, p95 {}; per frame incl. I/O: p50 {}, p95 {}",
            if self.tta {
                ", --tta: two passes and the averaging"
            } else {
                ""
            },
            ms(&self.inference, 50.0),
            ms(&self.inference, 95.0),
            ms(&self.per_frame, 50.0),
            ms(&self.per_frame, 95.0)
        )?;
        let fps = if self.processed > 0 && self.wall > Duration::ZERO {
            format!("{:.2}", self.processed as f64 / self.wall.as_secs_f64())
        } else {
            "-".to_string()
        };
        write!(
            f,
            "throughput: {fps} FPS over {:.2} s",
            self.wall.as_secs_f64()
        )?;
        if self.non_finite_points > 0 {
            write!(f, "\nskipped {} non-finite points", self.non_finite_points)?;
        }
        if let Some(r) = &self.report {
            write!(
                f,
                "\nevaluation at scale {} over {} frames ({} without ground truth):\n{r}",
                self.scale.map_or("-", Scale::name),
                self.evaluated,
                self.eval_missing
            )?;
        }
        Ok(())
    }
}

/// Counts each frame's outcome into the summary and moves the bar; ends the run on an error unless
/// `keep_going`.
pub(super) struct Tally {
    pub(super) summary: RunSummary,
    pub(super) bar: indicatif::ProgressBar,
    pub(super) keep_going: bool,
}

impl Tally {
    pub(super) fn record(
        &mut self,
        what: impl FnOnce() -> String,
        outcome: Result<Outcome>,
    ) -> Result<()> {
        let summary = &mut self.summary;
        match outcome {
            Ok(Outcome::Skipped) => summary.skipped += 1,
            Ok(Outcome::Done(stats)) => {
                summary.processed += 1;
                summary.inference.push(stats.inference);
                summary.per_frame.push(stats.total);
                summary.non_finite_points += stats.non_finite;
                match stats.evaluated {
                    Some(true) => summary.evaluated += 1,
                    Some(false) => summary.eval_missing += 1,
                    None => {}
                }
            }
            Err(e) => {
                let e = e.context(what());
                if !self.keep_going {
                    self.bar.finish_and_clear();
                    return Err(e);
                }
                summary.failed += 1;
                self.bar.suspend(|| eprintln!("error: {e:#}"));
            }
        }
        self.bar.inc(1);
        Ok(())
    }
}
