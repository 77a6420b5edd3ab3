//! Latency figures as the CLI, the benches and the robot loop report them.

use std::time::Duration;

/// Nearest-rank percentile of durations, in milliseconds; `None` for no durations.
pub fn percentile_ms(d: &[Duration], p: f64) -> Option<f64> {
    if d.is_empty() {
        return None;
    }
    let mut v: Vec<f64> = d.iter().map(|d| d.as_secs_f64() * 1e3).collect();
    v.sort_by(f64::total_cmp);
    let rank = ((p / 100.0) * v.len() as f64).ceil().max(1.0) as usize;
    v.get(rank.min(v.len()) - 1).copied()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nearest_rank() {
        let d: Vec<Duration> = (1..=20).map(Duration::from_millis).collect();
        assert_eq!(percentile_ms(&d, 50.0), Some(10.0));
        assert_eq!(percentile_ms(&d, 95.0), Some(19.0));
        assert_eq!(percentile_ms(&d, 0.0), Some(1.0));
        assert_eq!(percentile_ms(&[], 50.0), None);
    }
}
