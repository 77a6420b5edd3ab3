//! Line-of-sight masks (`.occluded`, `.invalid`) by 3D DDA ray traversal, reproducing the SemanticKITTI
//! generator (voxelizer.md §9): shell visiting order, rays shared by every free voxel they cross, the
//! skip rule for voxels already seen, and the traversal quirks (low-side stop at index 0, sensor voxel by
//! truncation, no `t <= 1` limit). Reproducing these is what makes the masks match the released files.
//!
//! Speed comes from a short inner loop, since a frame walks ~10^8 ray steps: all state lives in one byte
//! per voxel (bit 7 = occupied, bit 6 = not yet observed, bits 0-1 = the per-pass ray cache, the rest
//! marks where a walk stops), stored x-fastest then z then y with a one-voxel border. Every way a walk
//! ends (an occupied voxel, leaving the grid, the low-side quirk, the sensor voxel) is a bit of the voxel
//! it steps into, so one load and one test per step decide it. Occupied voxels are never traced: their trace returns
//! themselves and touches nothing else, and they can be neither free-and-visible nor invalid, so skipping
//! them leaves every other result unchanged.

use super::GridFrame;
use lmsc_runtime::grid::GridDims;

const OCC: u8 = 0x80;
const BLOCKED: u8 = 0x40;
/// The border around the grid, and the sensor voxel during its pass: a walk that steps in ends seen.
const EXIT: u8 = 0x20;
/// Index 0 on x, y, z: a walk that steps in going down ends seen (the reference's low-side quirk).
const LOW: [u8; 3] = [0x10, 0x08, 0x04];
const CACHE: u8 = 0x03;
const UNSET: u8 = 0;
const SEEN: u8 = 1;
const HIDDEN: u8 = 2;

/// Index of voxel (i, j, k) in the tracer's working layout (x fastest, then z, then y, with a one-voxel
/// border on every side).
#[inline]
fn work_index(d: GridDims, i: usize, j: usize, k: usize) -> usize {
    ((j + 1) * (d.z + 2) + k + 1) * (d.x + 2) + i + 1
}

/// `[i, j, k]` of a working index (-1 and the axis length are the border).
#[cfg(test)]
fn work_coords(d: GridDims, w: usize) -> [i32; 3] {
    // u32 division is the cheaper instruction; check_dims keeps indices below 2^31.
    let (w, wx, wz) = (w as u32, (d.x + 2) as u32, (d.z + 2) as u32);
    let row = w / wx;
    [
        (w - row * wx) as i32 - 1,
        (row / wz) as i32 - 1,
        (row % wz) as i32 - 1,
    ]
}

/// Cells in the working layout, border included.
fn work_len(d: GridDims) -> usize {
    (d.x + 2) * (d.y + 2) * (d.z + 2)
}

/// The reference's visiting order (voxelizer.md §9.2) as columns `(i, j)`: shells from the far x-plane
/// and the two side rows inwards; within each column the reference goes up in k. Some columns come twice;
/// the second visit re-reads the shared cache.
///
/// Needs `x >= ceil(y / 2)` to cover every voxel; [`check_dims`] enforces that.
fn for_each_shell_column(dims: GridDims, mut f: impl FnMut(usize, usize)) {
    let (nx, ny) = (dims.x, dims.y);
    for o in 0..nx.min(ny.div_ceil(2)) {
        for j in 0..ny {
            f(nx - 1 - o, j);
        }
        for j in [o, ny - 1 - o] {
            for i in 0..nx - o - 1 {
                f(i, j);
            }
        }
    }
}

/// The visiting order voxel by voxel, as working-layout indices (for tests and tools; the passes walk
/// the columns directly).
pub fn shell_order(dims: GridDims) -> Vec<u32> {
    let mut order = Vec::with_capacity(dims.len() + dims.len() / 2);
    for_each_shell_column(dims, |i, j| {
        for k in 0..dims.z {
            order.push(work_index(dims, i, j, k) as u32);
        }
    });
    order
}

/// Grids the shell order can handle (every voxel visited, indices fit in u32).
pub fn check_dims(dims: GridDims) -> anyhow::Result<()> {
    if dims.is_empty() || dims.x < dims.y.div_ceil(2) || work_len(dims) >= u32::MAX as usize / 2 {
        anyhow::bail!(
            "grid {dims} is not supported by the visibility pass: it needs x >= y/2 (the reference's \
             shell order) and fewer than 2^31 voxels, a one-voxel border included"
        );
    }
    Ok(())
}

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

/// Per-voxel 0/1 masks in file layout.
pub struct Masks {
    /// Occupied, or hidden from the anchor sensor.
    pub occluded: Vec<u8>,
    /// Free and hidden from the anchor and from every future sensor position.
    pub invalid: Vec<u8>,
    pub stats: TraceStats,
}

/// Applies `f` to every (file index, working index) pair.
fn for_each_voxel(d: GridDims, mut f: impl FnMut(usize, usize)) {
    for i in 0..d.x {
        for j in 0..d.y {
            for k in 0..d.z {
                f(d.index(i, j, k), work_index(d, i, j, k));
            }
        }
    }
}

/// Computes `.occluded` and `.invalid` from the target-grid occupancy (one 0/1 byte per voxel, file
/// layout).
///
/// `future` are the future sensor positions in the anchor frame, in time order. The anchor sensor is the
/// origin.
pub fn visibility(frame: &GridFrame, occupied: &[u8], future: &[[f32; 3]]) -> Masks {
    Visibility::new(frame).run(occupied, future)
}

/// [`visibility`] with its working grids kept from frame to frame (a builder thread makes one): no
/// page faults on fresh buffers, and the frame-independent bits (border, index-0 planes) are copied
/// from a template instead of recomputed.
pub struct Visibility {
    frame: GridFrame,
    /// EXIT on the border, LOW on index 0 of each axis.
    template: Vec<u8>,
    cells: Vec<u8>,
    blocked: Vec<u64>,
    tracer: Tracer,
}

impl Visibility {
    pub fn new(frame: &GridFrame) -> Self {
        let d = frame.dims;
        let mut template = vec![EXIT; work_len(d)];
        for i in 0..d.x {
            for j in 0..d.y {
                for k in 0..d.z {
                    let low = [i, j, k]
                        .into_iter()
                        .zip(LOW)
                        .filter(|&(c, _)| c == 0)
                        .fold(0, |m, (_, bit)| m | bit);
                    template[work_index(d, i, j, k)] = low;
                }
            }
        }
        Visibility {
            frame: *frame,
            cells: vec![0; template.len()],
            template,
            blocked: vec![0; d.x * d.y * d.z.div_ceil(64)],
            tracer: Tracer::new(frame),
        }
    }

    /// See [`visibility`].
    pub fn run(&mut self, occupied: &[u8], future: &[[f32; 3]]) -> Masks {
        let mut masks = Masks {
            occluded: Vec::new(),
            invalid: Vec::new(),
            stats: TraceStats::default(),
        };
        self.run_into(occupied, future, &mut masks);
        masks
    }

    /// [`Visibility::run`] into the buffers of `masks` (a frame's 4 MB of masks, reused).
    pub fn run_into(&mut self, occupied: &[u8], future: &[[f32; 3]], masks: &mut Masks) {
        self.tracer.stats = TraceStats::default();
        visibility_in(self, occupied, future, masks)
    }
}

fn visibility_in(vis: &mut Visibility, occupied: &[u8], future: &[[f32; 3]], masks: &mut Masks) {
    let Visibility {
        frame,
        template,
        cells,
        blocked,
        tracer,
    } = vis;
    let d = frame.dims;
    cells.copy_from_slice(template);
    for_each_voxel(d, |f, w| cells[w] |= if occupied[f] != 0 { OCC } else { 0 });
    let dz = d.x + 2;

    // Anchor pass: every visit re-reads the cache, so a duplicate visit sees later rewrites.
    tracer.set_sensor(cells, [0.0; 3]);
    for_each_shell_column(d, |i, j| {
        let base = work_index(d, i, j, 0);
        for k in 0..d.z {
            let v = base + k * dz;
            let c = cells[v];
            if c & OCC != 0 {
                continue;
            }
            let state = if c & CACHE == UNSET {
                tracer.trace(cells, v, [i, j, k])
            } else {
                c & CACHE
            };
            let c = cells[v];
            cells[v] = if state == HIDDEN {
                c | BLOCKED
            } else {
                c & !BLOCKED
            };
        }
    });
    tracer.clear_sensor(cells);
    let occluded = &mut masks.occluded;
    occluded.clear();
    occluded.resize(d.len(), 0);
    for_each_voxel(d, |f, w| {
        occluded[f] = (cells[w] & (OCC | BLOCKED) != 0) as u8
    });

    // Future passes only visit voxels still unobserved, in shell order; everything else is skipped by
    // the reference too (no trace, no cache seeding). They are kept as one bit per voxel, `words` u64
    // per column (column `i * y + j`, bit k), so a pass reads 8 bytes per column instead of a list.
    let words = d.z.div_ceil(64);
    blocked.fill(0);
    let mut left = 0usize;
    for i in 0..d.x {
        for j in 0..d.y {
            for k in 0..d.z {
                if cells[work_index(d, i, j, k)] & BLOCKED != 0 {
                    blocked[(i * d.y + j) * words + k / 64] |= 1 << (k % 64);
                    left += 1;
                }
            }
        }
    }
    for &s in future {
        if left == 0 {
            break;
        }
        tracer.stats.passes += 1;
        for c in cells.iter_mut() {
            *c &= !CACHE;
        }
        tracer.set_sensor(cells, s);
        for_each_shell_column(d, |i, j| {
            let col = (i * d.y + j) * words;
            let base = work_index(d, i, j, 0);
            for (w, bits) in blocked[col..col + words].iter_mut().enumerate() {
                let mut todo = *bits;
                while todo != 0 {
                    let b = todo.trailing_zeros();
                    todo &= todo - 1;
                    let k = w * 64 + b as usize;
                    let v = base + k * dz;
                    tracer.stats.visits += 1;
                    let c = cells[v];
                    let state = if c & CACHE == UNSET {
                        tracer.trace(cells, v, [i, j, k])
                    } else {
                        c & CACHE
                    };
                    if state == SEEN {
                        *bits &= !(1 << b);
                        left -= 1;
                    }
                }
            }
        });
        tracer.clear_sensor(cells);
    }
    let invalid = &mut masks.invalid;
    invalid.clear();
    invalid.resize(d.len(), 0);
    for (f, &bits) in blocked.iter().enumerate() {
        let (col, w) = (f / words, f % words);
        let mut todo = bits;
        while todo != 0 {
            let k = w * 64 + todo.trailing_zeros() as usize;
            todo &= todo - 1;
            invalid[col * d.z + k] = 1;
        }
    }
    masks.stats = tracer.stats;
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

/// One DDA walker; holds the sensor-dependent set-up and a reusable path buffer.
struct Tracer {
    frame: GridFrame,
    n: [i32; 3],
    /// Working-layout strides of x, y, z.
    stride: [isize; 3],
    /// Working index of the sensor voxel while it carries EXIT; `None` when it lies outside the grid
    /// (then it is never reached).
    sensor_idx: Option<usize>,
    /// Voxels of the current walk; a walk is monotone per axis, so it never exceeds x + y + z + 1.
    path: Vec<u32>,
    /// Per axis, per index: the walk set-up toward the current sensor.
    starts: [Vec<AxisStart>; 3],
    stats: TraceStats,
}

impl Tracer {
    fn new(frame: &GridFrame) -> Self {
        let d = frame.dims;
        Tracer {
            frame: *frame,
            n: frame.n(),
            stride: [1, ((d.z + 2) * (d.x + 2)) as isize, (d.x + 2) as isize],
            sensor_idx: None,
            path: vec![0; d.x + d.y + d.z + 4],
            starts: [
                vec![AxisStart::default(); d.x],
                vec![AxisStart::default(); d.y],
                vec![AxisStart::default(); d.z],
            ],
            stats: TraceStats::default(),
        }
    }

    /// Sets up a pass toward `s`: marks its sensor voxel (voxelizer.md §9.1: truncation) as a stop and
    /// fills the per-axis start table.
    fn set_sensor(&mut self, cells: &mut [u8], s: [f32; 3]) {
        self.clear_sensor(cells);
        let e = self.frame.sensor_voxel(s);
        let inside = (0..3).all(|a| e[a] >= 0 && e[a] < self.n[a]);
        if inside {
            let w = work_index(self.frame.dims, e[0] as usize, e[1] as usize, e[2] as usize);
            cells[w] |= EXIT;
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
    fn clear_sensor(&mut self, cells: &mut [u8]) {
        if let Some(w) = self.sensor_idx.take() {
            cells[w] &= !EXIT;
        }
    }

    /// Walks from the centre of free voxel `v` (working index; `p` its coordinates) toward the sensor
    /// and stores the outcome in the cache of every voxel walked (overwriting earlier entries, as the
    /// reference does). Returns SEEN or HIDDEN.
    fn trace(&mut self, cells: &mut [u8], v: usize, p: [usize; 3]) -> u8 {
        let [sx, sy, sz] = [
            self.starts[0][p[0]],
            self.starts[1][p[1]],
            self.starts[2][p[2]],
        ];
        let t_next = [sx.t_next, sy.t_next, sz.t_next];
        let t_delta = [sx.t_delta, sy.t_delta, sz.t_delta];
        let dstep = [sx.step, sy.step, sz.step];
        // What ends the walk besides an occupied voxel: the border and the sensor (EXIT), and index 0
        // of an axis walked downward from above it.
        let stop = EXIT | sx.stop | sy.stop | sz.stop;
        let mask = stop | OCC;
        let (len, end) = walk(cells, &mut self.path, v, t_next, t_delta, dstep, mask);
        // Leaving the grid or reaching the sensor voxel comes before that voxel's occupancy test.
        let state = if end & stop != 0 { SEEN } else { HIDDEN };
        self.stats.traces += 1;
        self.stats.steps += len as u64;
        if state == SEEN {
            for &u in &self.path[..len] {
                let c = &mut cells[u as usize];
                *c = (*c & !CACHE) | SEEN;
            }
        }
        state
    }
}

/// The DDA loop of [`Tracer::trace`]: from free voxel `v`, marks every voxel it passes HIDDEN and
/// records it in `path`, and stops on entering a voxel with a bit of `mask`. Returns the path length and
/// that voxel's cell byte.
///
/// The next axis is the smallest tNext, ties to the higher axis (z, then y, then x). Positive floats and
/// +inf order like their bit patterns as integers, so the pick is three integer compares on one SSE
/// register: lane a wins when it is below its two rivals, or equal to a lower-axis one. The step is a
/// table look-up on the winning lane, and the loser lanes add +0.0, which leaves them bit-identical.
/// Nothing in the loop branches except the stop test, which is taken once per walk.
#[cfg(target_arch = "x86_64")]
#[inline]
fn walk(
    cells: &mut [u8],
    path: &mut [u32],
    v: usize,
    t_next: [f32; 3],
    t_delta: [f32; 3],
    dstep: [isize; 3],
    mask: u8,
) -> (usize, u8) {
    use std::arch::x86_64::*;
    // SAFETY: SSE2 is part of the x86_64 baseline; no pointer is dereferenced by the intrinsics.
    unsafe {
        let mut t = _mm_setr_ps(t_next[0], t_next[1], t_next[2], 0.0);
        let d = _mm_setr_ps(t_delta[0], t_delta[1], t_delta[2], 0.0);
        // "Equal counts as below" for y against x, and for z against x and y.
        let tie_a = _mm_setr_epi32(0, 0, 1, 0);
        let tie_b = _mm_setr_epi32(0, 1, 1, 0);
        let steps: [isize; 8] = [0, dstep[0], dstep[1], 0, dstep[2], 0, 0, 0];
        let mut len = 0usize;
        let mut idx = v;
        let mut c = cells[v];
        loop {
            cells[idx] = (c & !CACHE) | HIDDEN;
            path[len] = idx as u32;
            len += 1;
            let ti = _mm_castps_si128(t);
            // Lanes (y, z, x) and (z, x, y); lane 3 holds 0 and never wins.
            let a = _mm_add_epi32(_mm_shuffle_epi32::<0b11_00_10_01>(ti), tie_a);
            let b = _mm_add_epi32(_mm_shuffle_epi32::<0b11_01_00_10>(ti), tie_b);
            let win = _mm_castsi128_ps(_mm_and_si128(
                _mm_cmplt_epi32(ti, a),
                _mm_cmplt_epi32(ti, b),
            ));
            t = _mm_add_ps(t, _mm_and_ps(win, d));
            idx = idx.wrapping_add_signed(steps[(_mm_movemask_ps(win) & 7) as usize]);
            c = cells[idx];
            if c & mask != 0 {
                return (len, c);
            }
        }
    }
}

/// Portable form of the SSE loop above, same contract and same voxel sequence.
#[cfg_attr(target_arch = "x86_64", allow(dead_code))]
fn walk_portable(
    cells: &mut [u8],
    path: &mut [u32],
    v: usize,
    t_next: [f32; 3],
    t_delta: [f32; 3],
    dstep: [isize; 3],
    mask: u8,
) -> (usize, u8) {
    let [mut tx, mut ty, mut tz] = t_next;
    let [dx, dy, dz] = t_delta;
    let mut len = 0usize;
    let mut idx = v;
    let mut c = cells[v];
    loop {
        cells[idx] = (c & !CACHE) | HIDDEN;
        path[len] = idx as u32;
        len += 1;
        let a = if tx < ty && tx < tz {
            0
        } else if ty < tz {
            1
        } else {
            2
        };
        match a {
            0 => tx += dx,
            1 => ty += dy,
            _ => tz += dz,
        }
        idx = idx.wrapping_add_signed(dstep[a]);
        c = cells[idx];
        if c & mask != 0 {
            return (len, c);
        }
    }
}

#[cfg(not(target_arch = "x86_64"))]
use walk_portable as walk;

#[cfg(test)]
mod tests {
    use super::*;

    fn frame(dims: GridDims) -> GridFrame {
        GridFrame::for_dims(dims)
    }

    #[test]
    fn shell_order_covers_every_voxel() {
        for dims in [
            GridDims::new(16, 16, 4),
            GridDims::new(12, 20, 3),
            GridDims::new(10, 7, 2),
        ] {
            let order = shell_order(dims);
            let mut seen = vec![0u32; work_len(dims)];
            for &v in &order {
                seen[v as usize] += 1;
            }
            for_each_voxel(dims, |_, w| assert!((1..=2).contains(&seen[w]), "{dims}"));
            assert_eq!(
                seen.iter().sum::<u32>() as usize,
                order.len(),
                "border visited"
            );
            for (w, _) in seen.iter().enumerate().filter(|c| *c.1 > 0) {
                let [i, j, k] = work_coords(dims, w);
                assert_eq!(work_index(dims, i as usize, j as usize, k as usize), w);
            }
            // The first voxel visited is the far plane's corner.
            assert_eq!(order[0] as usize, work_index(dims, dims.x - 1, 0, 0));
        }
        assert!(check_dims(GridDims::new(4, 16, 4)).is_err());
    }

    /// The spec's pseudocode (voxelizer.md §9.1-§9.4) written plainly: file layout, per-axis stop
    /// indices, an explicit sensor-voxel compare, occluder ids in the cache.
    fn reference_masks(f: &GridFrame, occ: &[u8], future: &[[f32; 3]]) -> (Vec<u8>, Vec<u8>) {
        const NONE: i64 = -1;
        const UNSET: i64 = -2;
        let d = f.dims;
        let n = f.n();
        let id = |p: [i32; 3]| d.index(p[0] as usize, p[1] as usize, p[2] as usize) as i64;
        let trace = |cache: &mut [i64], v: [i32; 3], s: [f32; 3]| -> i64 {
            let (h, half) = (f.voxel, 0.5 * f.voxel);
            let (mut step, mut t_next, mut t_delta, mut stop) =
                ([0; 3], [0f32; 3], [0f32; 3], [0; 3]);
            for a in 0..3 {
                let dir = s[a] - (f.origin[a] + (v[a] as f32 + 0.5) * h);
                let (sg, ad, st) = if dir < 0.0 {
                    (-1, -dir, 0)
                } else {
                    (1, dir, n[a])
                };
                (step[a], t_next[a], t_delta[a], stop[a]) = (sg, half / ad, h / ad, st);
            }
            let e = f.sensor_voxel(s);
            let mut path = Vec::new();
            let mut p = v;
            let hit = loop {
                if (0..3).any(|a| p[a] < 0 || p[a] >= n[a]) {
                    break NONE;
                }
                if occ[id(p) as usize] != 0 {
                    break id(p);
                }
                path.push(id(p) as usize);
                let a = if t_next[0] < t_next[1] && t_next[0] < t_next[2] {
                    0
                } else if t_next[1] < t_next[2] {
                    1
                } else {
                    2
                };
                p[a] += step[a];
                t_next[a] += t_delta[a];
                if p[a] == stop[a] || p == e {
                    break NONE;
                }
            };
            for u in path {
                cache[u] = hit;
            }
            hit
        };
        let mut order = Vec::new();
        let (nx, ny, nz) = (n[0], n[1], n[2]);
        for o in 0..nx.min((ny + 1) / 2) {
            for j in 0..ny {
                for k in 0..nz {
                    order.push([nx - 1 - o, j, k]);
                }
            }
            for j in [o, ny - 1 - o] {
                for i in 0..nx - o - 1 {
                    for k in 0..nz {
                        order.push([i, j, k]);
                    }
                }
            }
        }
        let mut cache = vec![UNSET; d.len()];
        let mut res = vec![UNSET; d.len()];
        for &v in &order {
            let u = id(v) as usize;
            if cache[u] == UNSET {
                cache[u] = trace(&mut cache, v, [0.0; 3]);
            }
            res[u] = cache[u];
        }
        let occluded = res.iter().map(|&r| (r != NONE) as u8).collect();
        for &s in future {
            cache.fill(UNSET);
            for &v in &order {
                let u = id(v) as usize;
                if res[u] == NONE {
                    continue;
                }
                if cache[u] == UNSET {
                    cache[u] = trace(&mut cache, v, s);
                }
                res[u] = res[u].min(cache[u]);
            }
        }
        let invalid = (0..d.len())
            .map(|u| (res[u] != NONE && res[u] != u as i64) as u8)
            .collect();
        (occluded, invalid)
    }

    /// The fast pass gives the reference's masks bit for bit on random scenes, with future sensors
    /// inside the grid, on voxel corners (tNext ties), below, beside and beyond it.
    #[test]
    fn matches_the_reference_pseudocode() {
        let dims = GridDims::new(24, 24, 16);
        let f = frame(dims);
        let future = [
            [1.0, 0.0, 0.0],
            [2.3, 0.5, -0.3],
            [3.1, -1.9, -1.95],
            [4.0, 0.2, -2.1],
            [5.5, 0.1, 0.2],
            [1.5, 2.6, 0.0],
            [0.1, -0.1, -1.0],
        ];
        let mut x = 99u64;
        for density in [3u64, 8, 20] {
            let occ: Vec<u8> = (0..dims.len())
                .map(|_| {
                    x = x
                        .wrapping_mul(6364136223846793005)
                        .wrapping_add(1442695040888963407);
                    ((x >> 33) % 100 < density) as u8
                })
                .collect();
            let m = visibility(&f, &occ, &future);
            let (occluded, invalid) = reference_masks(&f, &occ, &future);
            assert_eq!(m.occluded, occluded, "density {density}");
            assert_eq!(m.invalid, invalid, "density {density}");
            assert!(m.invalid.contains(&1) && m.occluded.contains(&0));
        }
    }

    /// The SSE walk and the portable one visit the same voxels and stop at the same cell, ties and
    /// axis-parallel (+inf) rays included.
    #[test]
    fn sse_walk_matches_portable_walk() {
        let dims = GridDims::new(20, 18, 12);
        let f = frame(dims);
        let mut base = vec![EXIT; work_len(dims)];
        let mut x = 7u64;
        let mut rnd = |m: u64| {
            x = x
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (x >> 33) % m
        };
        for_each_voxel(dims, |_, w| base[w] = if rnd(100) < 4 { OCC } else { 0 });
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
            if base[v] & OCC != 0 {
                continue;
            }
            let mut t_next = [0f32; 3];
            let mut t_delta = [0f32; 3];
            let mut dstep = [0isize; 3];
            for a in 0..3 {
                let dir = comps[rnd(comps.len() as u64) as usize];
                t_next[a] = 0.1 / dir;
                t_delta[a] = 0.2 / dir;
                dstep[a] = if rnd(2) == 0 {
                    tracer.stride[a]
                } else {
                    -tracer.stride[a]
                };
            }
            let mut c1 = base.clone();
            let mut c2 = base.clone();
            let mut p1 = vec![0u32; tracer.path.len()];
            let mut p2 = p1.clone();
            let r1 = walk(&mut c1, &mut p1, v, t_next, t_delta, dstep, EXIT | OCC);
            let r2 = walk_portable(&mut c2, &mut p2, v, t_next, t_delta, dstep, EXIT | OCC);
            assert_eq!(r1, r2);
            assert_eq!(p1[..r1.0], p2[..r2.0]);
            assert!(c1 == c2);
            walks += 1;
        }
        assert!(walks > 3000);
    }

    /// A wall across the grid at x index 10: behind it is hidden from the anchor (occluded and, with no
    /// other sensor, invalid); in front of it is visible; the wall itself is occluded but never invalid.
    #[test]
    fn wall_hides_what_is_behind_it() {
        let dims = GridDims::new(32, 32, 16);
        let f = frame(dims);
        let mut occ = vec![0u8; dims.len()];
        for j in 0..32 {
            for k in 0..16 {
                occ[dims.index(10, j, k)] = 1;
            }
        }
        let m = visibility(&f, &occ, &[]);
        let sensor_row = (16, 10); // j, k next to the sensor
        assert_eq!(m.occluded[dims.index(20, sensor_row.0, sensor_row.1)], 1);
        assert_eq!(m.invalid[dims.index(20, sensor_row.0, sensor_row.1)], 1);
        assert_eq!(m.occluded[dims.index(5, sensor_row.0, sensor_row.1)], 0);
        assert_eq!(m.invalid[dims.index(5, sensor_row.0, sensor_row.1)], 0);
        assert_eq!(m.occluded[dims.index(10, 3, 3)], 1);
        assert_eq!(m.invalid[dims.index(10, 3, 3)], 0);
        for i in 11..32 {
            for j in 0..32 {
                for k in 0..16 {
                    assert_eq!(
                        m.invalid[dims.index(i, j, k)],
                        1,
                        "({i},{j},{k}) should be hidden"
                    );
                }
            }
        }

        // A sensor behind the wall sees the far side: nothing stays invalid there. (It sits inside a
        // voxel, not on a corner: rays aimed at a corner can miss the sensor voxel and, without a t <= 1
        // limit, walk on into the wall, as in the reference.)
        let m2 = visibility(&f, &occ, &[[5.1, 0.1, 0.1]]);
        assert_eq!(
            m2.occluded[dims.index(20, 16, 10)],
            1,
            "still occluded from the anchor"
        );
        assert_eq!(m2.invalid[dims.index(20, 16, 10)], 0);
        assert!(m2.invalid.iter().all(|&v| v == 0));
    }

    /// A small block casts its shadow on the far side, away from the sensor, and nowhere else.
    #[test]
    fn single_block_shadow_points_away_from_sensor() {
        let dims = GridDims::new(32, 32, 16);
        let f = frame(dims);
        let mut occ = vec![0u8; dims.len()];
        // A 2x2x2 block ahead of the sensor at sensor height (sensor voxel is (0, 16, 10)).
        for (i, j, k) in [(8, 15, 9), (8, 16, 9), (8, 15, 10), (8, 16, 10)] {
            occ[dims.index(i, j, k)] = 1;
            occ[dims.index(i + 1, j, k)] = 1;
        }
        let m = visibility(&f, &occ, &[]);
        let hidden: Vec<usize> = (0..dims.len()).filter(|&v| m.invalid[v] == 1).collect();
        assert!(!hidden.is_empty());
        for v in hidden {
            let i = v / (dims.y * dims.z);
            // Shared rays may clip the block's side, so its own x layers can be hidden, nothing nearer.
            assert!(
                i >= 8,
                "shadow voxel at x index {i} is in front of the block"
            );
        }
        assert_eq!(m.invalid[dims.index(20, 16, 10)], 1);
        assert_eq!(m.invalid[dims.index(20, 4, 10)], 0);
    }
}
