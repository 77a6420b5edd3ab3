//! Line-of-sight masks (`.occluded`, `.invalid`) by 3D DDA ray traversal, reproducing the SemanticKITTI
//! generator (voxelizer.md §9): shell visiting order, rays shared by every free voxel they cross, the
//! skip rule for voxels already seen, and the traversal quirks (low-side stop at index 0, sensor voxel by
//! truncation, no `t <= 1` limit). Reproducing these is what makes the masks match the released files.
//!
//! This file runs the passes (the anchor's, then one per future sensor over what is still unobserved);
//! `layout` is the working grids' layout and the shell order, `tracer` the DDA walk. Occupied voxels are
//! never traced: their trace returns themselves and touches nothing else, and they can be neither
//! free-and-visible nor invalid, so skipping them leaves every other result unchanged.

mod layout;
mod tracer;

pub use layout::{check_dims, shell_order};
pub use tracer::TraceStats;

use super::GridFrame;
use layout::{
    for_each_shell_column, for_each_voxel, work_index, work_len, Grids, BLOCKED, EXIT, HIDDEN, LOW,
    OCC, SEEN, UNSET,
};
use tracer::Tracer;

/// Per-voxel 0/1 masks in file layout.
pub struct Masks {
    /// Occupied, or hidden from the anchor sensor.
    pub occluded: Vec<u8>,
    /// Free and hidden from the anchor and from every future sensor position.
    pub invalid: Vec<u8>,
    pub stats: TraceStats,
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

#[cfg(test)]
mod tests {
    use super::*;
    use lmsc_runtime::grid::GridDims;

    fn frame(dims: GridDims) -> GridFrame {
        GridFrame::for_dims(dims)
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
