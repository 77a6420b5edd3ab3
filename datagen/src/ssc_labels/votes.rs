//! Per-voxel label histograms for a 71-scan target aggregate and the reference's majority rule
//! (voxelizer.md §7): most frequent raw label, ties to the smallest id, 0 for an empty voxel.
//!
//! The runtime's `LabelVotes` sorts one key per point, which suits a single scan (~10^5 votes); a target
//! gets ~10^7 votes, where that means ~100 MB of keys and several radix passes per frame. Here the
//! histogram is dense and reused across frames: "first label + its count" per voxel plus a side list of
//! the rare votes for a different label, so each point costs one random access.

/// Histograms over every voxel of one grid; reused across frames (see [`Votes::clear`]).
pub struct Votes {
    first: Vec<u16>,
    first_n: Vec<u32>,
    /// `(voxel << 16) | label` for votes that differ from the voxel's first label.
    extra: Vec<u64>,
}

impl Votes {
    pub fn new(len: usize) -> Self {
        Votes {
            first: vec![0; len],
            first_n: vec![0; len],
            extra: Vec::new(),
        }
    }

    pub fn clear(&mut self) {
        self.first.fill(0);
        self.first_n.fill(0);
        self.extra.clear();
    }

    #[inline]
    pub fn add(&mut self, voxel: usize, label: u16) {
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
    pub fn occupied(&self) -> Vec<u8> {
        self.first_n.iter().map(|&n| (n > 0) as u8).collect()
    }

    /// The majority label of every voxel.
    pub fn majority(&mut self) -> Vec<u16> {
        let mut out: Vec<u16> = self
            .first
            .iter()
            .zip(&self.first_n)
            .map(|(&l, &n)| if n > 0 { l } else { 0 })
            .collect();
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
        out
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
            v.add(0, l);
        }
        // voxel 1: tie 0 vs 10 -> 0 (empty in the input grid)
        v.add(1, 10);
        v.add(1, 0);
        // voxel 2: tie 72 vs 70 with first = 72 -> 70
        for l in [72, 70, 72, 70] {
            v.add(2, l);
        }
        v.add(3, 99);
        // voxel 5: 3-way, 81 wins
        for l in [51, 81, 80, 81] {
            v.add(5, l);
        }
        assert_eq!(v.occupied(), vec![1, 1, 1, 1, 0, 1]);
        assert_eq!(v.majority(), vec![40, 0, 70, 99, 0, 81]);
        v.clear();
        assert_eq!(v.majority(), vec![0; 6]);
        assert_eq!(v.occupied(), vec![0; 6]);
    }

    /// Same answers as the runtime's single-scan voter on pseudo-random votes.
    #[test]
    fn agrees_with_runtime_label_votes() {
        let mut dense = Votes::new(500);
        let mut sorted = LabelVotes::new();
        let mut x = 12345u64;
        for _ in 0..20_000 {
            x = x
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            let voxel = ((x >> 33) % 500) as usize;
            let label = [0u16, 40, 44, 48, 70, 252][((x >> 20) % 6) as usize];
            dense.add(voxel, label);
            sorted.push(voxel, label);
        }
        let maj = dense.majority();
        for v in sorted.majority() {
            assert_eq!(maj[v.voxel], v.label, "voxel {}", v.voxel);
        }
    }
}
