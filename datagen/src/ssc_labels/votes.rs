//! Per-voxel label histograms for a 71-scan target aggregate and the reference's majority rule
//! (voxelizer.md §7): most frequent raw label, ties to the smallest id, 0 for an empty voxel.
//!
//! The runtime's `LabelVotes` sorts one key per point, which suits a single scan (~10^5 votes); a target
//! gets ~10^7 votes, where that means ~100 MB of keys and several radix passes per frame. Here the
//! histogram is dense and reused across frames: one u32 per voxel holding "first label << 16 | its
//! count" plus a side list of the rare other votes, so each point costs one random access, and the common
//! update is branch-free so that the cache misses of successive points overlap.

const COUNT: u32 = 0xFFFF;

/// Starts loading `data[i]` into cache: a load whose value nothing waits for, so the CPU runs on while
/// it is in flight (a prefetch without `unsafe`).
#[inline(always)]
fn prefetch(data: &[u32], i: usize) {
    if let Some(x) = data.get(i) {
        std::hint::black_box(*x);
    }
}

/// Histograms over every voxel of one grid; reused across frames (see [`Votes::clear`]).
pub struct Votes {
    /// `first label << 16 | count` (count 0 = no vote yet).
    first: Vec<u32>,
    /// `(voxel << 16) | label` for votes that differ from the voxel's first label, and for votes of the
    /// first label past a count of 0xFFFF.
    extra: Vec<u64>,
}

impl Votes {
    pub fn new(len: usize) -> Self {
        Votes {
            first: vec![0; len],
            extra: Vec::new(),
        }
    }

    pub fn clear(&mut self) {
        self.first.fill(0);
        self.extra.clear();
    }

    #[inline]
    pub fn add(&mut self, voxel: usize, label: u16) {
        let e = &mut self.first[voxel];
        let n = *e & COUNT;
        let same = (*e >> 16) == label as u32 && n < COUNT;
        let new = if n == 0 {
            ((label as u32) << 16) | 1
        } else {
            *e + same as u32
        };
        *e = new;
        if n != 0 && !same {
            self.extra.push(((voxel as u64) << 16) | label as u64);
        }
    }

    /// [`Votes::add`] for a batch of `(voxel, label)` votes, fetching each voxel's entry a few votes ahead:
    /// the histogram is larger than the L2 cache and the votes of a scan land all over it.
    pub fn add_all(&mut self, votes: &[(u32, u16)]) {
        const AHEAD: usize = 16;
        for (n, &(v, l)) in votes.iter().enumerate() {
            if let Some(&(ahead, _)) = votes.get(n + AHEAD) {
                prefetch(&self.first, ahead as usize);
            }
            self.add(v as usize, l);
        }
    }

    /// 1 where the voxel holds at least one point of any label (what the visibility pass calls occupied).
    pub fn occupied(&self) -> Vec<u8> {
        self.first.iter().map(|&e| (e & COUNT != 0) as u8).collect()
    }

    /// The majority label of every voxel.
    pub fn majority(&mut self) -> Vec<u16> {
        let mut out: Vec<u16> = self.first.iter().map(|&e| (e >> 16) as u16).collect();
        self.extra.sort_unstable();
        let mut hist: Vec<(u16, u64)> = Vec::new();
        for group in self.extra.chunk_by(|a, b| a >> 16 == b >> 16) {
            let voxel = (group[0] >> 16) as usize;
            let e = self.first[voxel];
            hist.clear();
            hist.push(((e >> 16) as u16, (e & COUNT) as u64));
            // The group is sorted by label, so each run is one label; a run of the first label holds the
            // votes past the packed count.
            for run in group.chunk_by(|a, b| a == b) {
                let label = (run[0] & 0xFFFF) as u16;
                if label == hist[0].0 {
                    hist[0].1 += run.len() as u64;
                } else {
                    hist.push((label, run.len() as u64));
                }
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

    /// Past 0xFFFF votes of the first label the packed count spills into the side list and still counts.
    #[test]
    fn counts_past_the_packed_limit() {
        let mut v = Votes::new(2);
        for _ in 0..70_000 {
            v.add(0, 48);
            v.add(1, 40);
        }
        for _ in 0..69_999 {
            v.add(0, 44);
        }
        for _ in 0..70_001 {
            v.add(1, 30);
        }
        assert_eq!(v.majority(), vec![48, 30]);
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
