//! Line-of-sight masks (`.occluded`, `.invalid`) by 3D DDA ray traversal, reproducing the SemanticKITTI
//! generator (voxelizer.md §9): shell visiting order, rays shared by every free voxel they cross, the
//! skip rule for voxels already seen, and the traversal quirks (low-side stop at index 0, sensor voxel by
//! truncation, no `t <= 1` limit). Reproducing these is what makes the masks match the released files.
//!
//! Speed comes from a short inner loop, since a frame walks ~10^8 ray steps. The grids are stored
//! x-fastest then z then y with a one-voxel border: one byte of flags per voxel (bit 7 = occupied, bit 6 =
//! not yet observed, the rest marks where a walk stops) and one byte of per-pass ray cache, apart so a
//! walk's cache writes are plain stores. Every way a walk ends (an occupied voxel, leaving the grid, the
//! low-side quirk, the sensor voxel) is a flag of the voxel it steps into, so one test per step decides
//! it. Occupied voxels are never traced: their trace returns themselves and touches nothing else, and
//! they can be neither free-and-visible nor invalid, so skipping them leaves every other result
//! unchanged.

use super::GridFrame;
use lmsc_runtime::grid::GridDims;

const OCC: u8 = 0x80;
const BLOCKED: u8 = 0x40;
/// The border around the grid, and the sensor voxel during its pass: a walk that steps in ends seen.
const EXIT: u8 = 0x20;
/// Index 0 on x, y, z: a walk that steps in going down ends seen (the reference's low-side quirk).
const LOW: [u8; 3] = [0x10, 0x08, 0x04];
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
    grids: Grids,
    blocked: Vec<u64>,
    tracer: Tracer,
}

/// One frame's working grids, both in the working layout.
struct Grids {
    /// OCC, BLOCKED, EXIT and LOW flags.
    cells: Vec<u8>,
    /// The per-pass ray cache: UNSET, SEEN or HIDDEN.
    cache: Vec<u8>,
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
        let n = template.len();
        Visibility {
            frame: *frame,
            grids: Grids {
                cells: vec![0; n],
                cache: vec![UNSET; n],
            },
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
        grids: g,
        blocked,
        tracer,
    } = vis;
    let d = frame.dims;
    g.cells.copy_from_slice(template);
    for_each_voxel(d, |f, w| {
        g.cells[w] |= if occupied[f] != 0 { OCC } else { 0 }
    });
    let dz = d.x + 2;

    // Anchor pass: every visit re-reads the cache, so a duplicate visit sees later rewrites.
    g.cache.fill(UNSET);
    tracer.set_sensor(g, [0.0; 3]);
    for_each_shell_column(d, |i, j| {
        let base = work_index(d, i, j, 0);
        for k in 0..d.z {
            let v = base + k * dz;
            if g.cells[v] & OCC != 0 {
                continue;
            }
            let state = match g.cache[v] {
                UNSET => tracer.trace(g, v, [i, j, k]),
                cached => cached,
            };
            let c = &mut g.cells[v];
            *c = if state == HIDDEN {
                *c | BLOCKED
            } else {
                *c & !BLOCKED
            };
        }
    });
    tracer.clear_sensor(g);
    let occluded = &mut masks.occluded;
    occluded.clear();
    occluded.resize(d.len(), 0);
    for_each_voxel(d, |f, w| {
        occluded[f] = (g.cells[w] & (OCC | BLOCKED) != 0) as u8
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
                if g.cells[work_index(d, i, j, k)] & BLOCKED != 0 {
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
        g.cache.fill(UNSET);
        tracer.set_sensor(g, s);
        // Counted here rather than in the tracer's stats, which `trace` may change, so the count
        // stays in a register instead of a memory increment per visit.
        let mut visits = 0u64;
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
                    visits += 1;
                    let state = match g.cache[v] {
                        UNSET => tracer.trace(g, v, [i, j, k]),
                        cached => cached,
                    };
                    if state == SEEN {
                        *bits &= !(1 << b);
                        left -= 1;
                    }
                }
            }
        });
        tracer.stats.visits += visits;
        tracer.clear_sensor(g);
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

/// One DDA walker; holds the sensor-dependent set-up.
struct Tracer {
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
    fn set_sensor(&mut self, g: &mut Grids, s: [f32; 3]) {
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
    fn clear_sensor(&mut self, g: &mut Grids) {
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
    fn trace(&mut self, g: &mut Grids, v: usize, p: [usize; 3]) -> u8 {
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
        let f = frame(dims);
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
