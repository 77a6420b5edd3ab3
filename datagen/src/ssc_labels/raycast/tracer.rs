//! The DDA walker: per pass, the set-up toward one sensor position; per free voxel, the walk toward it
//! that marks every voxel it passes in the shared ray cache and ends on the first stop flag. A frame
//! walks ~10^8 ray steps, so the inner loop is short: every way a walk ends (an occupied voxel,
//! leaving the grid, the low-side quirk, the sensor voxel) is a flag of the voxel it steps into, so one
//! test per step decides it.

use super::super::GridFrame;
use super::layout::{work_index, Grids, EXIT, HIDDEN, LOW, OCC, SEEN};

/// Work done, for benchmarks.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct TraceStats {
    pub traces: u64,
    /// Voxels walked over all traces.
    pub steps: u64,
    /// Future passes run (a pass is skipped once nothing is left unobserved).
    pub passes: u32,
    /// Voxels visited by the future passes (the candidate lists' lengths, summed).
    pub visits: u64,
}

/// Per-pass set-up of one axis at one index: what [`Tracer::trace`] needs from the start voxel's
/// coordinate on that axis, computed once per pass instead of once per trace.
#[derive(Clone, Copy, Default)]
struct AxisStart {
    t_next: f32,
    t_delta: f32,
    step: isize,
    /// LOW of this axis if the walk goes down from above index 0, else 0.
    stop: u8,
}

/// One DDA walker; holds the sensor-dependent set-up.
pub(super) struct Tracer {
    frame: GridFrame,
    n: [i32; 3],
    /// Working-layout strides of x, y, z.
    stride: [isize; 3],
    /// Working index of the sensor voxel while it carries EXIT; `None` when it lies outside the grid
    /// (then it is never reached).
    sensor_idx: Option<usize>,
    /// Per axis, per index: the walk set-up toward the current sensor.
    starts: [Vec<AxisStart>; 3],
    /// The last trace's outcome: the next walk marks it as it goes, since neighbouring rays mostly
    /// agree, and walks again only if it ends otherwise.
    last: u8,
    pub(super) stats: TraceStats,
}

impl Tracer {
    pub(super) fn new(frame: &GridFrame) -> Self {
        let d = frame.dims;
        Tracer {
            frame: *frame,
            n: frame.n(),
            stride: [1, ((d.z + 2) * (d.x + 2)) as isize, (d.x + 2) as isize],
            sensor_idx: None,
            starts: [
                vec![AxisStart::default(); d.x],
                vec![AxisStart::default(); d.y],
                vec![AxisStart::default(); d.z],
            ],
            last: HIDDEN,
            stats: TraceStats::default(),
        }
    }

    /// Sets up a pass toward `s`: marks its sensor voxel (voxelizer.md §9.1: truncation) as a stop and
    /// fills the per-axis start table.
    pub(super) fn set_sensor(&mut self, g: &mut Grids, s: [f32; 3]) {
        self.clear_sensor(g);
        let e = self.frame.sensor_voxel(s);
        let inside = (0..3).all(|a| e[a] >= 0 && e[a] < self.n[a]);
        if inside {
            let w = work_index(self.frame.dims, e[0] as usize, e[1] as usize, e[2] as usize);
            g.cells[w] |= EXIT;
            self.sensor_idx = Some(w);
        }
        let h = self.frame.voxel;
        let half = 0.5 * h;
        for a in 0..3 {
            for (p, st) in self.starts[a].iter_mut().enumerate() {
                let c = self.frame.origin[a] + (p as f32 + 0.5) * h;
                let dir = s[a] - c;
                *st = if dir < 0.0 {
                    AxisStart {
                        t_next: half / -dir,
                        t_delta: h / -dir,
                        step: -self.stride[a],
                        // The quirk; a start at 0 leaves into the border.
                        stop: if p > 0 { LOW[a] } else { 0 },
                    }
                } else {
                    AxisStart {
                        t_next: half / dir,
                        t_delta: h / dir,
                        step: self.stride[a],
                        stop: 0,
                    }
                };
            }
        }
    }

    /// Removes the sensor mark of the last pass (real voxels never carry EXIT otherwise).
    pub(super) fn clear_sensor(&mut self, g: &mut Grids) {
        if let Some(w) = self.sensor_idx.take() {
            g.cells[w] &= !EXIT;
        }
    }

    /// Walks from the centre of free voxel `v` (working index; `p` its coordinates) toward the sensor
    /// and stores the outcome in the cache of every voxel walked (overwriting earlier entries, as the
    /// reference does). Returns SEEN or HIDDEN.
    ///
    /// The walk marks the last trace's outcome as it goes and walks again to mark the other one when
    /// it ends otherwise, which is cheaper than recording every path: ~3% of steps are walked twice.
    pub(super) fn trace(&mut self, g: &mut Grids, v: usize, p: [usize; 3]) -> u8 {
        let [sx, sy, sz] = [
            self.starts[0][p[0]],
            self.starts[1][p[1]],
            self.starts[2][p[2]],
        ];
        // What ends the walk besides an occupied voxel: the border and the sensor (EXIT), and index 0
        // of an axis walked downward from above it.
        let stop = EXIT | sx.stop | sy.stop | sz.stop;
        let ray = Ray {
            t_next: [sx.t_next, sy.t_next, sz.t_next],
            t_delta: [sx.t_delta, sy.t_delta, sz.t_delta],
            step: [sx.step, sy.step, sz.step],
        };
        let mask = stop | OCC;
        let (len, end) = walk(&mut g.cache, &g.cells, v, &ray, mask, self.last);
        // Stepping into a stop voxel ends the walk seen; reaching the sensor voxel comes before that
        // voxel's occupancy test.
        let state = if g.cells[end] & stop != 0 {
            SEEN
        } else {
            HIDDEN
        };
        self.stats.traces += 1;
        self.stats.steps += len as u64;
        if state != self.last {
            walk(&mut g.cache, &g.cells, v, &ray, mask, state);
            self.last = state;
        }
        state
    }
}

/// One walk's set-up.
#[derive(Clone, Copy, Debug)]
struct Ray {
    t_next: [f32; 3],
    t_delta: [f32; 3],
    /// Working-layout index step per axis (signed).
    step: [isize; 3],
}

/// The DDA loop of [`Tracer::trace`]: from free voxel `v`, sets the cache of every voxel it passes to
/// `mark`, and stops on entering a voxel whose flags meet `mask`. Returns the number of voxels marked
/// and the working index of the voxel it stopped at.
///
/// The next axis is the smallest tNext, ties to the higher axis (z, then y, then x). The pick is left to
/// branches: predicted, they keep the compares off the loop-carried chain, which is then one float add
/// per axis. On the AMD Zen 3 host this was measured on, a branch-free SSE pick (shuffles, integer
/// compares, a blend) ran 9.5 cycles per step on its dependency chain alone and the whole pass ~17%
/// slower than this loop, mispredicted minor-axis steps included.
#[inline]
fn walk(cache: &mut [u8], cells: &[u8], v: usize, ray: &Ray, mask: u8, mark: u8) -> (usize, usize) {
    assert!(v < cache.len() && cache.len() == cells.len() && mask & EXIT != 0);
    let [mut tx, mut ty, mut tz] = ray.t_next;
    let [dx, dy, dz] = ray.t_delta;
    let [sx, sy, sz] = ray.step;
    let (marks, flags) = (cache.as_mut_ptr(), cells.as_ptr());
    let mut len = 0usize;
    let mut idx = v;
    // SAFETY: every voxel read or written is `v` or reached from it by unit steps; the working grid's
    // outer layer carries EXIT, which is in the mask, so a walk stops on entering it and never steps
    // beyond it (checked in debug builds).
    unsafe {
        loop {
            *marks.add(idx) = mark;
            len += 1;
            if tx < ty && tx < tz {
                tx += dx;
                idx = idx.wrapping_add_signed(sx);
            } else if ty < tz {
                ty += dy;
                idx = idx.wrapping_add_signed(sy);
            } else {
                tz += dz;
                idx = idx.wrapping_add_signed(sz);
            }
            debug_assert!(idx < cells.len());
            if *flags.add(idx) & mask != 0 {
                return (len, idx);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::super::layout::{for_each_voxel, work_len, UNSET};
    use super::*;
    use lmsc_runtime::grid::GridDims;

    /// The plain DDA the unchecked loop must equal: coordinates per axis, the pick by index.
    fn walk_plain(
        cache: &mut [u8],
        cells: &[u8],
        v: usize,
        ray: &Ray,
        mask: u8,
        mark: u8,
    ) -> (usize, usize) {
        let (mut t, mut idx, mut len) = (ray.t_next, v, 0);
        loop {
            cache[idx] = mark;
            len += 1;
            let a = if t[0] < t[1] && t[0] < t[2] {
                0
            } else if t[1] < t[2] {
                1
            } else {
                2
            };
            t[a] += ray.t_delta[a];
            idx = idx.checked_add_signed(ray.step[a]).unwrap();
            if cells[idx] & mask != 0 {
                return (len, idx);
            }
        }
    }

    /// The unchecked walk and the plain one mark the same voxels and stop at the same cell, ties and
    /// axis-parallel (+inf) rays included; a second walk re-marks exactly the first one's voxels.
    #[test]
    fn walk_matches_plain_walk() {
        let dims = GridDims::new(20, 18, 12);
        let f = GridFrame::for_dims(dims);
        let mut cells = vec![EXIT; work_len(dims)];
        let mut x = 7u64;
        let mut rnd = |m: u64| {
            x = x
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (x >> 33) % m
        };
        for_each_voxel(dims, |_, w| cells[w] = if rnd(100) < 4 { OCC } else { 0 });
        let tracer = Tracer::new(&f);
        // Few distinct direction components, so equal tNext values are common.
        let comps = [0.0f32, 0.2, 0.4, 0.6, 1.0, 1.3];
        let mut walks = 0;
        for _ in 0..4000 {
            let v = work_index(
                dims,
                rnd(dims.x as u64) as usize,
                rnd(dims.y as u64) as usize,
                rnd(dims.z as u64) as usize,
            );
            if cells[v] & OCC != 0 {
                continue;
            }
            let mut ray = Ray {
                t_next: [0.0; 3],
                t_delta: [0.0; 3],
                step: [0; 3],
            };
            for a in 0..3 {
                let dir = comps[rnd(comps.len() as u64) as usize];
                ray.t_next[a] = 0.1 / dir;
                ray.t_delta[a] = 0.2 / dir;
                ray.step[a] = if rnd(2) == 0 {
                    tracer.stride[a]
                } else {
                    -tracer.stride[a]
                };
            }
            let mask = EXIT | OCC;
            let mut c1 = vec![UNSET; cells.len()];
            let mut c2 = c1.clone();
            let r1 = walk(&mut c1, &cells, v, &ray, mask, HIDDEN);
            let r2 = walk_plain(&mut c2, &cells, v, &ray, mask, HIDDEN);
            assert_eq!(r1, r2);
            assert!(c1 == c2);
            assert_eq!(walk(&mut c1, &cells, v, &ray, mask, SEEN), r1);
            let marked = |c: &[u8], m: u8| c.iter().filter(|&&b| b == m).count();
            assert_eq!((marked(&c1, SEEN), marked(&c1, HIDDEN)), (r1.0, 0));
            walks += 1;
        }
        assert!(walks > 3000);
    }
}
