//! Progress bars of long work (frames of a run), hidden when asked or when there is nothing to watch.

use indicatif::{ProgressBar, ProgressStyle};

/// A bar over `n` frames; hidden with `quiet` or for a single frame.
pub fn frames(n: usize, quiet: bool) -> ProgressBar {
    if quiet || n < 2 {
        return ProgressBar::hidden();
    }
    let bar = ProgressBar::new(n as u64);
    if let Ok(style) =
        ProgressStyle::with_template("{bar:40} {pos}/{len} frames [{elapsed} < {eta}] {per_sec}")
    {
        bar.set_style(style);
    }
    bar
}
