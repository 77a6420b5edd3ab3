//! One machine's share of a dataset, for runs that a cluster scheduler fans out (a Kubernetes Indexed
//! Job, a Slurm job array, GNU parallel). Every frame is independent, so the scheduler is the
//! coordinator: each task takes the frames its shard owns, and all write into one output tree.
//!
//! The rule: frame `NAME` of sequence `SEQ` belongs to shard `fnv1a64("SEQ/NAME") % N`. A frame's
//! shard depends on its own name only, so adding frames to a sequence (or sequences to a dataset)
//! moves no existing frame to another shard, and reruns of one shard see the same frames.

use crate::error::{bail, ensure, invalid, Context, Result};
use std::fmt;
use std::str::FromStr;

/// Shard `index` of `count` (0-based, as `JOB_COMPLETION_INDEX` and most job arrays count).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Shard {
    index: usize,
    count: usize,
}

impl Default for Shard {
    fn default() -> Self {
        Shard::ALL
    }
}

impl Shard {
    /// The whole dataset.
    pub const ALL: Shard = Shard { index: 0, count: 1 };

    pub fn new(index: usize, count: usize) -> Result<Shard> {
        ensure!(count >= 1, invalid!("a shard count must be at least 1"));
        ensure!(
            index < count,
            invalid!("shard {index}/{count}: the index counts from 0, so it must be below {count}")
        );
        Ok(Shard { index, count })
    }

    pub fn index(&self) -> usize {
        self.index
    }

    pub fn count(&self) -> usize {
        self.count
    }

    /// Whether this shard takes frame `name` of `sequence` (`""` for inputs outside any sequence).
    pub fn owns(&self, sequence: &str, name: &str) -> bool {
        self.count == 1 || key_hash(sequence, name) % self.count as u64 == self.index as u64
    }

    /// The shard the scheduler assigned through the environment, if any: Kubernetes Indexed Jobs
    /// (`JOB_COMPLETION_INDEX`, with the total in `LMSC_SHARDS`, since the Job does not export it) or
    /// Slurm job arrays (`SLURM_ARRAY_TASK_ID` from `SLURM_ARRAY_TASK_MIN`, `SLURM_ARRAY_TASK_COUNT`).
    pub fn from_env() -> Result<Option<Shard>> {
        Shard::from_vars(|k| std::env::var(k).ok())
    }

    /// [`Shard::from_env`] over any variable lookup (tests pass a map).
    pub fn from_vars(var: impl Fn(&str) -> Option<String>) -> Result<Option<Shard>> {
        let num = |k: &str| -> Result<Option<usize>> {
            var(k)
                .map(|v| {
                    v.trim()
                        .parse::<usize>()
                        .with_context(|| format!("{k}={v:?} is not a non-negative integer"))
                })
                .transpose()
        };
        if let Some(index) = num("JOB_COMPLETION_INDEX")? {
            let count = num("LMSC_SHARDS")?.ok_or_else(|| invalid!("JOB_COMPLETION_INDEX is set but LMSC_SHARDS is not: set it to the Job's completions \
                 (deploy/k8s-*.yaml does), or pass --shard I/N",))?;
            return Shard::new(index, count).map(Some);
        }
        if let Some(id) = num("SLURM_ARRAY_TASK_ID")? {
            let count = num("SLURM_ARRAY_TASK_COUNT")?.ok_or_else(|| {
                invalid!("SLURM_ARRAY_TASK_ID is set but SLURM_ARRAY_TASK_COUNT is not")
            })?;
            let min = num("SLURM_ARRAY_TASK_MIN")?.unwrap_or(0);
            ensure!(
                id >= min,
                invalid!("SLURM_ARRAY_TASK_ID={id} is below SLURM_ARRAY_TASK_MIN={min}")
            );
            ensure!(
                num("SLURM_ARRAY_TASK_STEP")?.unwrap_or(1) == 1,
                invalid!("job arrays with a step (--array=0-9:2) leave holes in the shards; use a step of 1"));
            return Shard::new(id - min, count).map(Some);
        }
        Ok(None)
    }

    /// The flag if given, else the scheduler's environment, else the whole dataset.
    pub fn resolve(flag: Option<Shard>) -> Result<Shard> {
        match flag {
            Some(s) => Ok(s),
            None => Ok(Shard::from_env()?.unwrap_or(Shard::ALL)),
        }
    }
}

impl FromStr for Shard {
    type Err = crate::Error;

    fn from_str(s: &str) -> Result<Shard> {
        let Some((i, n)) = s.split_once('/') else {
            bail!(invalid!(
                "--shard {s:?}: expected I/N, e.g. 0/4 for the first of four shards"
            ));
        };
        let parse = |v: &str| {
            v.trim()
                .parse::<usize>()
                .with_context(|| format!("--shard {s:?}: {v:?} is not a number"))
        };
        Shard::new(parse(i)?, parse(n)?)
    }
}

impl fmt::Display for Shard {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}/{}", self.index, self.count)
    }
}

/// FNV-1a, 64-bit, of `sequence/name`: fixed forever (unlike std's hasher), cheap, well mixed for
/// short keys.
fn key_hash(sequence: &str, name: &str) -> u64 {
    fnv1a(sequence.bytes().chain([b'/']).chain(name.bytes()))
}

fn fnv1a(bytes: impl IntoIterator<Item = u8>) -> u64 {
    bytes.into_iter().fold(0xcbf2_9ce4_8422_2325, |h, b| {
        (h ^ u64::from(b)).wrapping_mul(0x0000_0100_0000_01b3)
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::HashMap;

    fn frames(n: usize) -> Vec<String> {
        (0..n).map(|i| format!("{i:06}")).collect()
    }

    #[test]
    fn every_frame_has_exactly_one_shard_and_the_shares_are_even() {
        let f = frames(3000);
        let shards: Vec<Shard> = (0..4).map(|i| Shard::new(i, 4).unwrap()).collect();
        let mut sizes = [0usize; 4];
        for name in &f {
            let owners: Vec<usize> = (0..4).filter(|&i| shards[i].owns("08", name)).collect();
            assert_eq!(owners.len(), 1, "{name}: {owners:?}");
            sizes[owners[0]] += 1;
        }
        assert!(sizes.iter().all(|&s| (650..=850).contains(&s)), "{sizes:?}");
        assert!(f.iter().all(|n| Shard::ALL.owns("08", n)));
    }

    #[test]
    fn adding_frames_moves_no_existing_frame() {
        let shard_of = |name: &str| (0..5).find(|&i| Shard::new(i, 5).unwrap().owns("00", name));
        let before: Vec<_> = frames(500).iter().map(|n| shard_of(n)).collect();
        let after: Vec<_> = frames(2000).iter().map(|n| shard_of(n)).collect();
        assert_eq!(&after[..500], &before[..]);
        // The rule is fixed: published shard assignments must stay valid, so pin the hash and a few
        // assignments (computed independently).
        assert_eq!(fnv1a(*b"a"), 0xaf63_dc4c_8601_ec8c);
        let fixed: Vec<_> = ["000000", "000005", "004540"]
            .iter()
            .map(|n| shard_of(n))
            .collect();
        assert_eq!(fixed, [Some(4), Some(4), Some(1)]);
    }

    #[test]
    fn flags_and_scheduler_variables() {
        assert_eq!("2/4".parse::<Shard>().unwrap(), Shard::new(2, 4).unwrap());
        for bad in ["4/4", "1/0", "x/2", "3", "-1/2"] {
            assert!(bad.parse::<Shard>().is_err(), "{bad}");
        }
        let env = |pairs: &[(&str, &str)]| {
            let m: HashMap<String, String> = pairs
                .iter()
                .map(|(k, v)| (k.to_string(), v.to_string()))
                .collect();
            Shard::from_vars(move |k| m.get(k).cloned())
        };
        assert_eq!(env(&[]).unwrap(), None);
        assert_eq!(
            env(&[("JOB_COMPLETION_INDEX", "3"), ("LMSC_SHARDS", "8")]).unwrap(),
            Some(Shard::new(3, 8).unwrap())
        );
        let err = env(&[("JOB_COMPLETION_INDEX", "3")]).unwrap_err();
        assert!(err.to_string().contains("LMSC_SHARDS"), "{err}");
        assert_eq!(
            env(&[
                ("SLURM_ARRAY_TASK_ID", "12"),
                ("SLURM_ARRAY_TASK_MIN", "10"),
                ("SLURM_ARRAY_TASK_COUNT", "4")
            ])
            .unwrap(),
            Some(Shard::new(2, 4).unwrap())
        );
        assert!(env(&[
            ("SLURM_ARRAY_TASK_ID", "5"),
            ("SLURM_ARRAY_TASK_COUNT", "4")
        ])
        .is_err());
    }
}
