//! Per-voxel label histograms for a 71-scan target aggregate and the reference's majority rule
//! (voxelizer.md §7): most frequent raw label, ties to the smallest id, 0 for an empty voxel.
//!
//! The runtime's `LabelVotes` sorts one key per point, which suits a single scan (~10^5 votes); a target
//! gets ~10^7 votes, where that means ~100 MB of keys and several radix passes per frame. Here the
//! histogram is dense and reused across frames: "first label + its count" per voxel plus a side list of
//! the rare votes for a different label.
//!
//! The histogram (12 MB for the official grid) is far larger than a core's L2, and a scan's points land
//! all over it, so votes are first appended to one bucket per slab of [`SLAB`] voxels and counted slab by
//! slab, where each slab's part of the histogram stays in cache. The result does not depend on the order
//! of the votes.

/// Voxels per bucket: 8192 voxels are 48 KB of histogram.
const SLAB_SHIFT: u32 = 13;
pub const SLAB: usize = 1 << SLAB_SHIFT;

/// Histograms over every voxel of one grid; reused across frames (see [`Votes::clear`]).
pub struct Votes {
    first: Vec<u16>,
    first_n: Vec<u32>,
    /// `(voxel << 16) | label` for votes that differ from the voxel's first label.
    extra: Vec<u64>,
    /// Votes not counted yet, `(voxel << 16) | label`, by voxel slab.
    pending: Vec<Vec<u64>>,
}

impl Votes {
    pub fn new(len: usize) -> Self {
        Votes {
            first: vec![0; len],
            first_n: vec![0; len],
            extra: Vec::new(),
            pending: vec![Vec::new(); len.div_ceil(SLAB)],
        }
    }

    pub fn clear(&mut self) {
        self.first.fill(0);
        self.first_n.fill(0);
        self.extra.clear();
        for b in &mut self.pending {
            b.clear();
        }
    }

    /// Records one vote; it is counted by [`Votes::flush`] (which [`Votes::occupied`] and
    /// [`Votes::majority`] call).
    #[inline]
    pub fn push(&mut self, voxel: usize, label: u16) {
        self.pending[voxel >> SLAB_SHIFT].push(((voxel as u64) << 16) | label as u64);
    }

    /// [`Votes::push`] for votes already packed as `(voxel << 16) | label`.
    pub fn push_keys(&mut self, keys: &[u64]) {
        for &key in keys {
            self.pending[(key >> (16 + SLAB_SHIFT)) as usize].push(key);
        }
    }

    /// Counts the pending votes, slab by slab.
    pub fn flush(&mut self) {
        let mut pending = std::mem::take(&mut self.pending);
        for b in &mut pending {
            for &key in b.iter() {
                self.add((key >> 16) as usize, key as u16);
            }
            b.clear();
        }
        self.pending = pending;
    }

    #[inline]
    fn add(&mut self, voxel: usize, label: u16) {
        let n = &mut self.first_n[voxel];
        if *n == 0 {
            self.first[voxel] = label;
            *n = 1;
        } else if self.first[voxel] == label {
            *n = n.saturating_add(1);
        } else {
            self.extra.push(((voxel as u64) << 16) | label as u64);
        }
    }

    /// 1 where the voxel holds at least one point of any label (what the visibility pass calls occupied).
    pub fn occupied(&mut self) -> Vec<u8> {
        let mut out = Vec::new();
        self.occupied_into(&mut out);
        out
    }

    /// [`Votes::occupied`] into a reused buffer.
    pub fn occupied_into(&mut self, out: &mut Vec<u8>) {
        self.flush();
        out.clear();
        out.extend(self.first_n.iter().map(|&n| (n > 0) as u8));
    }

    /// The majority label of every voxel.
    pub fn majority(&mut self) -> Vec<u16> {
        let mut out = Vec::new();
        self.majority_into(&mut out);
        out
    }

    /// [`Votes::majority`] into a reused buffer.
    pub fn majority_into(&mut self, out: &mut Vec<u16>) {
        self.flush();
        out.clear();
        out.extend(
            self.first
                .iter()
                .zip(&self.first_n)
                .map(|(&l, &n)| if n > 0 { l } else { 0 }),
        );
        self.extra.sort_unstable();
        let mut hist: Vec<(u16, u64)> = Vec::new();
        for group in self.extra.chunk_by(|a, b| a >> 16 == b >> 16) {
            let voxel = (group[0] >> 16) as usize;
            hist.clear();
            hist.push((self.first[voxel], self.first_n[voxel] as u64));
            // The group is sorted by label, so each run is one label.
            for run in group.chunk_by(|a, b| a == b) {
                hist.push(((run[0] & 0xFFFF) as u16, run.len() as u64));
            }
            let mut best = (u16::MAX, 0u64);
            for &(label, n) in &hist {
                if n > best.1 || (n == best.1 && label < best.0) {
                    best = (label, n);
                }
            }
            out[voxel] = best.0;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use lmsc_runtime::voxelize::LabelVotes;

    #[test]
    fn majority_breaks_ties_to_smallest_id() {
        let mut v = Votes::new(6);
        // voxel 0: 40 x2, 48 x1 -> 40
        for l in [48, 40, 40] {
            v.push(0, l);
        }
        // voxel 1: tie 0 vs 10 -> 0 (empty in the input grid)
        v.push(1, 10);
        v.push(1, 0);
        // voxel 2: tie 72 vs 70 with first = 72 -> 70
        for l in [72, 70, 72, 70] {
            v.push(2, l);
        }
        v.push(3, 99);
        // voxel 5: 3-way, 81 wins
        for l in [51, 81, 80, 81] {
            v.push(5, l);
        }
        assert_eq!(v.occupied(), vec![1, 1, 1, 1, 0, 1]);
        assert_eq!(v.majority(), vec![40, 0, 70, 99, 0, 81]);
        v.clear();
        assert_eq!(v.majority(), vec![0; 6]);
        assert_eq!(v.occupied(), vec![0; 6]);
    }

    /// Same answers as the runtime's single-scan voter on pseudo-random votes spread over several slabs.
    #[test]
    fn agrees_with_runtime_label_votes() {
        let mut dense = Votes::new(3 * SLAB + 77);
        let mut sorted = LabelVotes::new();
        let mut x = 12345u64;
        for _ in 0..20_000 {
            x = x
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            let voxel = ((x >> 33) % 500) as usize * 49 + 3;
            let label = [0u16, 40, 44, 48, 70, 252][((x >> 20) % 6) as usize];
            dense.push(voxel, label);
            sorted.push(voxel, label);
        }
        let maj = dense.majority();
        let occupied = dense.occupied();
        let mut n = 0;
        for v in sorted.majority() {
            assert_eq!(maj[v.voxel], v.label, "voxel {}", v.voxel);
            assert_eq!(occupied[v.voxel], 1);
            n += 1;
        }
        assert_eq!(occupied.iter().map(|&o| o as usize).sum::<usize>(), n);
        assert!(n > 400);
    }
}
