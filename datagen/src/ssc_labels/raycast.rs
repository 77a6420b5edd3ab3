//! Line-of-sight masks (`.occluded`, `.invalid`) by 3D DDA ray traversal, reproducing the SemanticKITTI
//! generator (voxelizer.md §9): shell visiting order, rays shared by every free voxel they cross, the
//! skip rule for voxels already seen, and the traversal quirks (low-side stop at index 0, sensor voxel by
//! truncation, no `t <= 1` limit). Reproducing these is what makes the masks match the released files.
//!
//! Speed comes from memory layout, since a frame walks ~10^8 ray steps: all state lives in one byte per
//! voxel (bit 7 = occupied, bit 6 = not yet observed, bits 0-1 = the per-pass ray cache), stored x-fastest
//! then z then y. Rays run mostly along x toward the sensor, so most steps stay in one cache line, and the
//! shell order (z fastest) reads consecutive lines. Occupied voxels are never traced: their trace returns
//! themselves and touches nothing else, and they can be neither free-and-visible nor invalid, so skipping
//! them leaves every other result unchanged.

use super::GridFrame;
use lmsc_runtime::grid::GridDims;

const OCC: u8 = 0x80;
const BLOCKED: u8 = 0x40;
const CACHE: u8 = 0x03;
const UNSET: u8 = 0;
const SEEN: u8 = 1;
const HIDDEN: u8 = 2;

/// Index of voxel (i, j, k) in the tracer's working layout (x fastest, then z, then y).
#[inline]
fn work_index(d: GridDims, i: usize, j: usize, k: usize) -> usize {
    (j * d.z + k) * d.x + i
}

/// The order in which the reference visits voxels, as working-layout indices: shells from the far
/// x-plane and the two side rows inwards (voxelizer.md §9.2). Some voxels appear twice; the second visit
/// re-reads the shared cache.
///
/// Needs `x >= ceil(y / 2)` to cover every voxel; [`check_dims`] enforces that.
pub fn shell_order(dims: GridDims) -> Vec<u32> {
    let (nx, ny, nz) = (dims.x, dims.y, dims.z);
    let shells = nx.min(ny.div_ceil(2));
    let mut order = Vec::with_capacity(dims.len() + dims.len() / 2);
    for o in 0..shells {
        for j in 0..ny {
            for k in 0..nz {
                order.push(work_index(dims, nx - 1 - o, j, k) as u32);
            }
        }
        for j in [o, ny - 1 - o] {
            for i in 0..nx - o - 1 {
                for k in 0..nz {
                    order.push(work_index(dims, i, j, k) as u32);
                }
            }
        }
    }
    order
}

/// Grids the shell order can handle (every voxel visited, indices fit in u32).
pub fn check_dims(dims: GridDims) -> anyhow::Result<()> {
    if dims.is_empty() || dims.x < dims.y.div_ceil(2) || dims.len() >= u32::MAX as usize / 2 {
        anyhow::bail!(
            "grid {dims} is not supported by the visibility pass: it needs x >= y/2 (the reference's \
             shell order) and fewer than 2^31 voxels"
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
/// `order` is [`shell_order`] for `frame.dims` (passed in so worker threads share one copy); `future` are
/// the future sensor positions in the anchor frame, in time order. The anchor sensor is the origin.
pub fn visibility(frame: &GridFrame, occupied: &[u8], future: &[[f32; 3]], order: &[u32]) -> Masks {
    let d = frame.dims;
    let mut cells = vec![0u8; d.len()];
    for_each_voxel(d, |f, w| {
        if occupied[f] != 0 {
            cells[w] = OCC;
        }
    });
    let mut tracer = Tracer::new(frame);

    // Anchor pass: every visit re-reads the cache, so a duplicate visit sees later rewrites.
    tracer.set_sensor([0.0; 3]);
    for &v in order {
        let v = v as usize;
        let c = cells[v];
        if c & OCC != 0 {
            continue;
        }
        let state = if c & CACHE == UNSET {
            tracer.trace(&mut cells, v)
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
    let mut occluded = vec![0u8; d.len()];
    for_each_voxel(d, |f, w| {
        occluded[f] = (cells[w] & (OCC | BLOCKED) != 0) as u8
    });

    // Future passes only visit voxels still unobserved, in shell order; everything else is skipped by
    // the reference too (no trace, no cache seeding), so dropping them from the list changes nothing.
    let mut candidates: Vec<u32> = order
        .iter()
        .copied()
        .filter(|&v| cells[v as usize] & BLOCKED != 0)
        .collect();
    for &s in future {
        if candidates.is_empty() {
            break;
        }
        tracer.stats.passes += 1;
        for c in cells.iter_mut() {
            *c &= !CACHE;
        }
        tracer.set_sensor(s);
        for &v in &candidates {
            let v = v as usize;
            let c = cells[v];
            if c & BLOCKED == 0 {
                continue;
            }
            let state = if c & CACHE == UNSET {
                tracer.trace(&mut cells, v)
            } else {
                c & CACHE
            };
            if state == SEEN {
                cells[v] &= !BLOCKED;
            }
        }
        candidates.retain(|&v| cells[v as usize] & BLOCKED != 0);
    }
    let mut invalid = vec![0u8; d.len()];
    for_each_voxel(d, |f, w| invalid[f] = (cells[w] & BLOCKED != 0) as u8);
    Masks {
        occluded,
        invalid,
        stats: tracer.stats,
    }
}

/// One DDA walker; holds the sensor-dependent set-up and a reusable path buffer.
struct Tracer {
    frame: GridFrame,
    n: [i32; 3],
    /// Working-layout strides of x, y, z.
    stride: [isize; 3],
    sensor: [f32; 3],
    /// Working index of the sensor voxel, or -1 when it lies outside the grid (then it is never reached).
    sensor_idx: isize,
    /// Voxels of the current walk; a walk is monotone per axis, so it never exceeds x + y + z + 1.
    path: Vec<u32>,
    stats: TraceStats,
}

impl Tracer {
    fn new(frame: &GridFrame) -> Self {
        let d = frame.dims;
        Tracer {
            frame: *frame,
            n: frame.n(),
            stride: [1, (d.z * d.x) as isize, d.x as isize],
            sensor: [0.0; 3],
            sensor_idx: -1,
            path: vec![0; d.x + d.y + d.z + 4],
            stats: TraceStats::default(),
        }
    }

    fn set_sensor(&mut self, s: [f32; 3]) {
        self.sensor = s;
        let e = self.frame.sensor_voxel(s);
        let inside = (0..3).all(|a| e[a] >= 0 && e[a] < self.n[a]);
        self.sensor_idx = if inside {
            (0..3).map(|a| e[a] as isize * self.stride[a]).sum()
        } else {
            -1
        };
    }

    /// Walks from the centre of free voxel `v` (working index) toward the sensor and stores the outcome
    /// in the cache of every voxel walked (overwriting earlier entries, as the reference does). Returns
    /// SEEN or HIDDEN.
    fn trace(&mut self, cells: &mut [u8], v: usize) -> u8 {
        let d = self.frame.dims;
        let p0 = [
            (v % d.x) as i32,
            (v / (d.x * d.z)) as i32,
            ((v / d.x) % d.z) as i32,
        ];
        let h = self.frame.voxel;
        let half = 0.5 * h;
        let mut t_next = [0f32; 3];
        let mut t_delta = [0f32; 3];
        // Steps left on each axis before the walk stops (leaves the grid, or the low-side quirk).
        let mut left = [0i32; 3];
        let mut dstep = [0isize; 3];
        for a in 0..3 {
            let c = self.frame.origin[a] + (p0[a] as f32 + 0.5) * h;
            let dir = self.sensor[a] - c;
            if dir < 0.0 {
                t_next[a] = half / -dir;
                t_delta[a] = h / -dir;
                // The reference stops on reaching index 0 (a quirk); a start at 0 leaves the grid at -1.
                left[a] = p0[a].max(1);
                dstep[a] = -self.stride[a];
            } else {
                t_next[a] = half / dir;
                t_delta[a] = h / dir;
                left[a] = self.n[a] - p0[a];
                dstep[a] = self.stride[a];
            }
        }
        let [mut tx, mut ty, mut tz] = t_next;
        let [dx, dy, dz] = t_delta;
        let [mut lx, mut ly, mut lz] = left;
        let [sx, sy, sz] = dstep;
        let sensor_idx = self.sensor_idx;
        let path = &mut self.path;
        let mut len = 0usize;
        let mut idx = v as isize;
        let state = loop {
            if cells[idx as usize] & OCC != 0 {
                break HIDDEN;
            }
            path[len] = idx as u32;
            len += 1;
            // Smallest tNext; ties go to the higher axis (z, then y, then x). Branch-free: the winner
            // changes unpredictably from step to step.
            let bx = tx < ty && tx < tz;
            let by = !bx && ty < tz;
            let bz = !bx && !by;
            tx += if bx { dx } else { 0.0 };
            ty += if by { dy } else { 0.0 };
            tz += if bz { dz } else { 0.0 };
            lx -= bx as i32;
            ly -= by as i32;
            lz -= bz as i32;
            idx += (bx as isize) * sx + (by as isize) * sy + (bz as isize) * sz;
            if (lx == 0) | (ly == 0) | (lz == 0) | (idx == sensor_idx) {
                break SEEN;
            }
        };
        self.stats.traces += 1;
        self.stats.steps += len as u64;
        for &u in &path[..len] {
            let c = &mut cells[u as usize];
            *c = (*c & !CACHE) | state;
        }
        state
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
            let mut seen = vec![0u32; dims.len()];
            for &v in &order {
                seen[v as usize] += 1;
            }
            assert!(seen.iter().all(|c| (1..=2).contains(c)), "{dims}");
            // The first voxel visited is the far plane's corner.
            assert_eq!(order[0] as usize, work_index(dims, dims.x - 1, 0, 0));
        }
        assert!(check_dims(GridDims::new(4, 16, 4)).is_err());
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
        let order = shell_order(dims);
        let m = visibility(&f, &occ, &[], &order);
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
        let m2 = visibility(&f, &occ, &[[5.1, 0.1, 0.1]], &order);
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
        let order = shell_order(dims);
        let m = visibility(&f, &occ, &[], &order);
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
