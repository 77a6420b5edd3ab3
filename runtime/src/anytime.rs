//! The anytime choice of scale for a stream of scans under a per-scan deadline: what a robot node does
//! when it must keep up with its LiDAR rather than run one fixed graph. The same rule as the C++ nodes'
//! (`capi/include/lmsc_node.hpp`, `lmsc::AnytimeScale`), so a Rust node and a C++ node on the same
//! scans pick the same scales.
//!
//! Start at the coarsest scale offered (1:8 is an early exit of the network, the cheapest graph). After
//! each scan, go one offered scale coarser if it missed the deadline; else go one finer if that graph's
//! last measured latency, or 3x this scan's when it has not run yet (a finer graph costs a few times
//! more), fits the deadline. Latency varies from scan to scan, so the choice follows what was measured.
//!
//! What a scale last measured fades by [`FADE`] for every scan run at another scale. A graph's first
//! run is cold (its buffers allocated, its pages first touched: 524 ms against 281 ms warm for the
//! gated 1:1 graph on a 2-core Zen 3), and one slow scan is jitter; without the fade either would bar
//! that scale for good. With it a scale 1.75x over the deadline is tried again after 28 scans (under
//! 3 s at 10 Hz), and one that truly does not fit costs one missed scan every `ln(ratio) / 0.02`.
//! The nodes also warm every graph up at start-up ([`crate::engine::Engine::warm_up`]), so the cold run
//! is not a scan's.

use crate::error::{ensure, invalid};
use crate::grid::Scale;

/// Factor by which a scale's remembered latency shrinks for each scan run at another scale.
pub const FADE: f64 = 0.98;

/// Finest to coarsest, the order of [`Scale::ALL`].
fn slot(scale: Scale) -> usize {
    match scale {
        Scale::S1_1 => 0,
        Scale::S1_2 => 1,
        Scale::S1_4 => 2,
        Scale::S1_8 => 3,
    }
}

/// The scale to run each scan at, given the latencies measured so far.
#[derive(Clone, Debug)]
pub struct AnytimeScale {
    offered: [bool; 4],
    deadline_ms: f64,
    scale: Scale,
    latency_ms: [Option<f64>; 4],
}

impl AnytimeScale {
    /// Chooses among `offered` (the scales the engine loaded, [`crate::engine::Engine::scales`]) so that
    /// each scan takes at most `deadline_ms`. Errors when nothing is offered or the deadline is not a
    /// positive number of milliseconds.
    pub fn new(offered: &[Scale], deadline_ms: f64) -> crate::Result<AnytimeScale> {
        ensure!(
            deadline_ms.is_finite() && deadline_ms > 0.0,
            invalid!("deadline {deadline_ms} ms: give a positive number of milliseconds per scan")
        );
        let mut mask = [false; 4];
        for &s in offered {
            mask[slot(s)] = true;
        }
        let scale = Scale::ALL
            .into_iter()
            .rev()
            .find(|&s| mask[slot(s)])
            .ok_or_else(|| {
                invalid!("the engine offers no scale: open it with at least one graph loaded")
            })?;
        Ok(AnytimeScale {
            offered: mask,
            deadline_ms,
            scale,
            latency_ms: [None; 4],
        })
    }

    /// The scale to run the next scan at.
    pub fn next(&self) -> Scale {
        self.scale
    }

    /// The deadline this chooser was made for.
    pub fn deadline_ms(&self) -> f64 {
        self.deadline_ms
    }

    /// Records that a scan at `scale` took `ms` and picks the next scan's scale.
    pub fn record(&mut self, scale: Scale, ms: f64) {
        let i = slot(scale);
        for (j, l) in self.latency_ms.iter_mut().enumerate() {
            if let (true, Some(v)) = (j != i, l.as_mut()) {
                *v *= FADE;
            }
        }
        self.latency_ms[i] = Some(ms);
        if ms > self.deadline_ms || ms.is_nan() {
            // One offered scale coarser (higher slot), if there is one.
            if let Some(j) = (i + 1..4).find(|&j| self.offered[j]) {
                self.scale = Scale::ALL[j];
            }
            return;
        }
        let Some(j) = (0..i).rev().find(|&j| self.offered[j]) else {
            return;
        };
        let estimate = self.latency_ms[j].unwrap_or(3.0 * ms);
        if estimate <= self.deadline_ms {
            self.scale = Scale::ALL[j];
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Runs `n` scans whose latency at each scale is `cost(scale)`; returns the scales chosen.
    fn run(a: &mut AnytimeScale, n: usize, cost: impl Fn(Scale) -> f64) -> Vec<usize> {
        (0..n)
            .map(|_| {
                let s = a.next();
                a.record(s, cost(s));
                s.factor()
            })
            .collect()
    }

    #[test]
    fn a_generous_deadline_walks_from_coarsest_to_finest_and_stays() {
        let mut a = AnytimeScale::new(&Scale::ALL, 1e6).unwrap();
        assert_eq!(
            run(&mut a, 5, |s| 10.0 / s.factor() as f64),
            [8, 4, 2, 1, 1]
        );
    }

    #[test]
    fn an_impossible_deadline_stays_at_the_coarsest() {
        let mut a = AnytimeScale::new(&Scale::ALL, 0.001).unwrap();
        assert_eq!(run(&mut a, 4, |_| 5.0), [8, 8, 8, 8]);
    }

    #[test]
    fn it_settles_on_the_finest_scale_that_fits() {
        // 1:8 20 ms, 1:4 40 ms, 1:2 150 ms, 1:1 600 ms against 100 ms: 1:2's 3x estimate from 1:4 (120 ms)
        // keeps it from being tried at all.
        let cost = |s: Scale| match s {
            Scale::S1_8 => 20.0,
            Scale::S1_4 => 40.0,
            Scale::S1_2 => 150.0,
            Scale::S1_1 => 600.0,
        };
        let mut a = AnytimeScale::new(&Scale::ALL, 100.0).unwrap();
        assert_eq!(run(&mut a, 4, cost), [8, 4, 4, 4]);
    }

    #[test]
    fn a_missed_deadline_steps_coarser_and_the_measured_latency_keeps_it_there() {
        // 1:2 looks affordable from 1:4 (3 x 30 = 90 <= 100) but takes 250 ms: one scan there, back to
        // 1:4, and 1:2's measured 250 ms keeps it from being tried again.
        let cost = |s: Scale| match s {
            Scale::S1_8 => 10.0,
            Scale::S1_4 => 30.0,
            Scale::S1_2 => 250.0,
            Scale::S1_1 => 900.0,
        };
        let mut a = AnytimeScale::new(&Scale::ALL, 100.0).unwrap();
        assert_eq!(run(&mut a, 6, cost), [8, 4, 2, 4, 4, 4]);
    }

    #[test]
    fn a_cold_first_run_fades_and_the_scale_is_tried_again() {
        // The gated 1:1 graph on 2 cores: 524 ms cold, 285 ms warm, against 300 ms.
        let mut runs_1_1 = 0;
        let mut cost = |s: Scale| match s {
            Scale::S1_8 => 30.0,
            Scale::S1_4 => 50.0,
            Scale::S1_2 => 90.0,
            Scale::S1_1 => {
                runs_1_1 += 1;
                if runs_1_1 == 1 {
                    524.0
                } else {
                    285.0
                }
            }
        };
        let mut a = AnytimeScale::new(&Scale::ALL, 300.0).unwrap();
        let mut chosen = Vec::new();
        for _ in 0..60 {
            let s = a.next();
            a.record(s, cost(s));
            chosen.push(s.factor());
        }
        assert_eq!(chosen[..5], [8, 4, 2, 1, 2], "{chosen:?}");
        // 524 x 0.98^k <= 300 after k = 28 scans at 1:2; from then on 1:1 fits and stays.
        let back = chosen.iter().skip(4).position(|&f| f == 1).unwrap() + 4;
        assert_eq!(back, 4 + 28, "{chosen:?}");
        assert!(chosen[back..].iter().all(|&f| f == 1), "{chosen:?}");
    }

    #[test]
    fn a_scale_that_never_fits_costs_one_miss_now_and_then() {
        let mut a = AnytimeScale::new(&Scale::ALL, 300.0).unwrap();
        let cost = |s: Scale| if s == Scale::S1_1 { 900.0 } else { 90.0 };
        let n = 1000;
        let misses = run(&mut a, n, cost).iter().filter(|&&f| f == 1).count();
        // ln(900 / 300) / -ln(0.98) = 54.4: one try in every ~56 scans.
        assert!((15..=20).contains(&misses), "{misses} misses in {n} scans");
    }

    #[test]
    fn the_fade_brings_a_missed_scale_back_as_the_cpp_rule_does() {
        // capi/tests/cpp/node_helpers.cpp runs the same sequence through lmsc::AnytimeScale.
        let mut a = AnytimeScale::new(&Scale::ALL, 10.0).unwrap();
        for (ms, want) in [(2.0, 4), (3.0, 2), (12.0, 4)] {
            let s = a.next();
            a.record(s, ms);
            assert_eq!(a.next().factor(), want);
        }
        let mut scans = 0;
        while a.next() == Scale::S1_4 {
            a.record(Scale::S1_4, 3.0);
            scans += 1;
        }
        // 12 x 0.98^k <= 10 first at k = 10.
        assert_eq!((scans, a.next()), (10, Scale::S1_2));
    }

    #[test]
    fn only_offered_scales_are_chosen() {
        let mut a = AnytimeScale::new(&[Scale::S1_1, Scale::S1_4], 1e6).unwrap();
        assert_eq!(run(&mut a, 3, |_| 1.0), [4, 1, 1]);
        let mut b = AnytimeScale::new(&[Scale::S1_1, Scale::S1_4], 10.0).unwrap();
        // 1:1 misses: back to 1:4, the only coarser one offered.
        assert_eq!(
            run(&mut b, 4, |s| if s == Scale::S1_1 { 50.0 } else { 1.0 }),
            [4, 1, 4, 4]
        );
    }

    #[test]
    fn bad_arguments_are_refused_with_a_reason() {
        let e = AnytimeScale::new(&[], 100.0).unwrap_err();
        assert!(e.to_string().contains("no scale"), "{e}");
        for d in [0.0, -5.0, f64::NAN, f64::INFINITY] {
            let e = AnytimeScale::new(&Scale::ALL, d).unwrap_err();
            assert!(matches!(e, crate::Error::InvalidInput(_)), "{e}");
        }
    }
}
