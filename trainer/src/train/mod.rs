//! Training: a run's options, loss, optimizer, the epoch loop with validation, checkpoints, the training
//! curve, and the real-data protocol (folds by sequence), and independent runs trained side by side.

pub mod checkpoint;
pub mod curve;
pub mod evaluate;
pub mod fit;
pub mod fixed_choice;
pub mod fusion_choice;
pub mod logit_adjust;
pub mod loss;
pub mod optim;
pub mod options;
pub mod parallel;
pub mod protocol;
pub mod run_log;
mod step;

use indicatif::{ProgressBar, ProgressStyle};

/// A bar on stderr for long loops, or a hidden one (tests, `--json`, the pipeline's quiet passes).
pub(crate) fn progress_bar(len: u64, what: &str, visible: bool) -> ProgressBar {
    if !visible {
        return ProgressBar::hidden();
    }
    let pb = ProgressBar::new(len);
    let style = ProgressStyle::with_template("{prefix:>9} [{bar:30}] {pos}/{len} {msg} ETA {eta}")
        .unwrap_or_else(|_| ProgressStyle::default_bar())
        .progress_chars("=> ");
    pb.set_style(style);
    pb.set_prefix(what.to_string());
    pb
}
