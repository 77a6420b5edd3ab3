//! Labelled voxelization: each voxel's majority raw label from its points' votes (ties to the smaller
//! id), sorted keys instead of per-voxel maps, and the single-label shortcut most voxels take.

use super::VoxelizeStats;

/// Majority label of one voxel's histogram: the most points wins, ties go to the smaller label id,
/// whatever order the entries come in. `None` for an empty histogram.
pub fn majority_label(hist: impl IntoIterator<Item = (u16, u32)>) -> Option<u16> {
    let mut best: Option<(u16, u32)> = None;
    for (label, count) in hist {
        best = match best {
            Some((bl, bc)) if bc > count || (bc == count && bl <= label) => Some((bl, bc)),
            _ if count == 0 => best,
            _ => Some((label, count)),
        };
    }
    best.map(|(l, _)| l)
}

/// One occupied voxel's vote result.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct VoxelVote {
    pub voxel: usize,
    pub label: u16,
    /// Points that fell in the voxel, all labels together.
    pub points: u32,
}

/// Collects (voxel, raw label) votes and resolves each voxel's majority label.
///
/// Votes are packed into sortable u64 keys instead of a per-voxel map: one scan touches ~10-20k of the 2M
/// voxels, so sorting ~60k keys beats any dense or hashed histogram.
#[derive(Clone, Debug, Default)]
pub struct LabelVotes {
    keys: Vec<u64>,
    /// OR of all keys: how many voxel and label bits are really used.
    used: u64,
}

impl LabelVotes {
    pub fn new() -> Self {
        Self::default()
    }

    pub fn with_capacity(n: usize) -> Self {
        LabelVotes {
            keys: Vec::with_capacity(n),
            used: 0,
        }
    }

    #[inline]
    pub fn push(&mut self, voxel: usize, label: u16) {
        let key = ((voxel as u64) << 16) | label as u64;
        self.used |= key;
        self.keys.push(key);
    }

    pub fn len(&self) -> usize {
        self.keys.len()
    }

    pub fn is_empty(&self) -> bool {
        self.keys.is_empty()
    }

    /// Majority label of every voxel that got a vote, in ascending voxel order (ties to the smaller id).
    pub fn majority(self) -> Vec<VoxelVote> {
        let bits = |v: u64| 64 - v.leading_zeros();
        let label_bits = bits(self.used & 0xFFFF);
        let voxel_bits = bits(self.used >> 16);
        if label_bits + voxel_bits <= 32 {
            // Real scans: 21 voxel bits + 9 label bits (ids < 512) fit a u32, which halves the memory the
            // sort moves.
            let mut keys: Vec<u32> = self
                .keys
                .iter()
                .map(|&k| (((k >> 16) << label_bits) | (k & 0xFFFF)) as u32)
                .collect();
            radix_sort(&mut keys);
            resolve_runs(&keys, label_bits, |l| l as u16)
        } else {
            let mut keys = self.keys;
            radix_sort(&mut keys);
            resolve_runs(&keys, 16, |l| l as u16)
        }
    }
}

/// Walks sorted `voxel << label_bits | label` keys and picks each voxel's most frequent label; labels
/// ascend within a voxel, so a strict `>` keeps the smaller id on ties.
fn resolve_runs<K: Copy + Into<u64>>(
    keys: &[K],
    label_bits: u32,
    decode: impl Fn(u64) -> u16,
) -> Vec<VoxelVote> {
    let mask = (1u64 << label_bits) - 1;
    let mut out = Vec::new();
    let mut i = 0;
    while i < keys.len() {
        let voxel = keys[i].into() >> label_bits;
        let (mut best, mut best_n, mut total) = (0u64, 0u32, 0u32);
        while i < keys.len() && keys[i].into() >> label_bits == voxel {
            let key = keys[i].into();
            let mut run = 0u32;
            while i < keys.len() && keys[i].into() == key {
                run += 1;
                i += 1;
            }
            if run > best_n {
                best = key & mask;
                best_n = run;
            }
            total += run;
        }
        out.push(VoxelVote {
            voxel: voxel as usize,
            label: decode(best),
            points: total,
        });
    }
    out
}

/// LSD radix sort on the bits actually used (11-bit digits, all histograms from one read pass, passes
/// where every key shares the digit skipped); several times faster than a comparison sort for the ~60k
/// keys of a scan.
fn radix_sort<K: Copy + Default + Ord + Into<u64>>(keys: &mut Vec<K>) {
    const BITS: u32 = 11;
    const BUCKETS: usize = 1 << BITS;
    if keys.len() < 256 {
        keys.sort_unstable();
        return;
    }
    let used = 64 - keys.iter().fold(0u64, |a, &k| a | k.into()).leading_zeros();
    let digits = used.div_ceil(BITS) as usize;
    let mut hist = vec![0u32; digits * BUCKETS];
    for &k in keys.iter() {
        let k = k.into();
        for (d, h) in hist.chunks_exact_mut(BUCKETS).enumerate() {
            h[((k >> (d as u32 * BITS)) as usize) & (BUCKETS - 1)] += 1;
        }
    }
    let mut tmp = vec![K::default(); keys.len()];
    for (d, h) in hist.chunks_exact_mut(BUCKETS).enumerate() {
        if h.iter().any(|&c| c as usize == keys.len()) {
            continue;
        }
        let mut sum = 0u32;
        for c in h.iter_mut() {
            let n = *c;
            *c = sum;
            sum += n;
        }
        let shift = d as u32 * BITS;
        for &k in keys.iter() {
            let b = ((k.into() >> shift) as usize) & (BUCKETS - 1);
            tmp[h[b] as usize] = k;
            h[b] += 1;
        }
        std::mem::swap(keys, &mut tmp);
    }
}

/// Grid byte states while resolving labelled votes: 0 untouched, `FIRST_CODE..MIXED` "every point so far
/// has this label code", `MIXED` "several labels". Final values are 0/1, below every code.
pub(super) const FIRST_CODE: u8 = 2;
pub(super) const MIXED: u8 = 255;

/// Small dense codes for the raw labels of one scan (a scan holds a few dozen distinct ids).
pub(super) struct LabelCodes {
    direct: [u8; 512],
    wide: Vec<(u16, u8)>,
    labels: Vec<u16>,
}

impl LabelCodes {
    pub(super) fn new() -> Self {
        LabelCodes {
            direct: [0; 512],
            wide: Vec::new(),
            labels: Vec::new(),
        }
    }

    /// The code of `label`, assigning one on first sight; `None` once codes run out.
    #[inline]
    pub(super) fn code(&mut self, label: u16) -> Option<u8> {
        let slot = match self.direct.get(label as usize) {
            Some(&c) if c != 0 => return Some(c),
            Some(_) => None,
            None => match self.wide.iter().find(|(l, _)| *l == label) {
                Some(&(_, c)) => return Some(c),
                None => Some(()),
            },
        };
        let code = FIRST_CODE as usize + self.labels.len();
        if code >= MIXED as usize {
            return None;
        }
        let code = code as u8;
        self.labels.push(label);
        match slot {
            None => self.direct[label as usize] = code,
            Some(()) => self.wide.push((label, code)),
        }
        Some(code)
    }

    pub(super) fn label(&self, code: u8) -> u16 {
        code.checked_sub(FIRST_CODE)
            .and_then(|i| self.labels.get(i as usize))
            .copied()
            .unwrap_or(0)
    }
}

/// What the first labelled pass collected: every kept `(voxel, raw label)` and each voxel it touched once.
pub(super) struct Kept<'a> {
    pub(super) kept: &'a [(u32, u16)],
    pub(super) touched: &'a [u32],
}

/// Turns the per-voxel states left by the first pass into "majority label non-zero": mixed voxels are
/// voted on, single-label voxels read their label's code. Without codes (more than 253 labels in a scan)
/// every point votes.
pub(super) fn resolve_labelled(
    lists: Kept<'_>,
    codes: &LabelCodes,
    out_of_codes: bool,
    grid: &mut [u8],
    stats: &mut VoxelizeStats,
) {
    let mut votes = LabelVotes::new();
    for &(v, l) in lists.kept {
        if out_of_codes || grid[v as usize] == MIXED {
            votes.push(v as usize, l);
        }
    }
    if out_of_codes {
        for &(v, _) in lists.kept {
            grid[v as usize] = 0;
        }
    }
    for vote in votes.majority() {
        let occupied = vote.label != 0;
        grid[vote.voxel] = occupied as u8;
        stats.occupied += occupied as usize;
        stats.majority_unlabeled += !occupied as usize;
    }
    if out_of_codes {
        return;
    }
    for &v in lists.touched {
        let st = grid[v as usize];
        // Every MIXED voxel was voted on above, so only codes remain.
        if (FIRST_CODE..MIXED).contains(&st) {
            let occupied = codes.label(st) != 0;
            grid[v as usize] = occupied as u8;
            stats.occupied += occupied as usize;
            stats.majority_unlabeled += !occupied as usize;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn majority_rule() {
        assert_eq!(majority_label([(10, 2), (0, 3)]), Some(0));
        assert_eq!(majority_label([(40, 2), (10, 2)]), Some(10));
        assert_eq!(majority_label([(0, 2), (10, 2)]), Some(0));
        assert_eq!(majority_label([(40, 1), (10, 0)]), Some(40));
        assert_eq!(majority_label(std::iter::empty()), None);

        let mut v = LabelVotes::new();
        for (vox, lab) in [
            (5, 40),
            (5, 10),
            (5, 40),
            (2, 0),
            (2, 10),
            (9, 7),
            (5, 10),
            (5, 10),
        ] {
            v.push(vox, lab);
        }
        let got = v.majority();
        assert_eq!(
            got,
            vec![
                VoxelVote {
                    voxel: 2,
                    label: 0,
                    points: 2
                },
                VoxelVote {
                    voxel: 5,
                    label: 10,
                    points: 5
                },
                VoxelVote {
                    voxel: 9,
                    label: 7,
                    points: 1
                },
            ]
        );
    }

    /// `LabelVotes` against a brute-force histogram per voxel, on both the compact (<= 256 labels) and the
    /// wide (> 256 labels) path.
    #[test]
    fn votes_match_brute_force() {
        // (labels, voxel spacing): the second needs more than 32 key bits, exercising the u64 path.
        for (n_labels, spacing) in [(5u64, 677usize), (300, 677_000_000)] {
            let mut s = 1u64 + n_labels;
            let mut next = move || {
                s = s
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                s >> 33
            };
            let mut votes = LabelVotes::new();
            let mut hist =
                std::collections::BTreeMap::<usize, std::collections::BTreeMap<u16, u32>>::new();
            for _ in 0..20_000 {
                let voxel = (next() % 3000) as usize * spacing;
                let label = (next() % n_labels) as u16 * 3;
                votes.push(voxel, label);
                *hist.entry(voxel).or_default().entry(label).or_default() += 1;
            }
            let got = votes.majority();
            assert_eq!(got.len(), hist.len());
            for (g, (voxel, h)) in got.iter().zip(&hist) {
                assert_eq!(g.voxel, *voxel);
                assert_eq!(
                    Some(g.label),
                    majority_label(h.iter().map(|(&l, &c)| (l, c)))
                );
                assert_eq!(g.points, h.values().sum::<u32>());
            }
        }
    }

    #[test]
    fn radix_matches_sort() {
        let mut s = 99u64;
        let mut keys: Vec<u64> = (0..5000)
            .map(|_| {
                s = s
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                s >> 27
            })
            .collect();
        let mut want = keys.clone();
        want.sort_unstable();
        radix_sort(&mut keys);
        assert_eq!(keys, want);
    }
}
