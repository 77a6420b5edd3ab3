//! `tuning.json` in a models directory: per CPU and graph, whether [`Kernels::Auto`](super::Kernels)
//! runs the int8 trunk, and whether the float path runs the encoder blocks as Winograd convolutions
//! or leaves them to ORT, as `lmsc-runtime bench --tune` measured it.
//!
//! Whether int8 pays depends on the CPU (VNNI / AMX or not) and on the graph (how many layers it keeps in
//! float): on Zen 3 it took 0.78-0.94x the float time on one model and 0.94-1.02x on the next, whose
//! measured float layers cover most of the trunk. So it is measured where it runs, keyed by the CPU model,
//! ISA and the graph's sha256; with no entry, `auto` runs float, which is never the wrong answer.

use crate::error::{ensure, invalid, Context, Result};
use crate::fsutil::write_atomic;
use crate::grid::Scale;
use serde::{Deserialize, Serialize};
use std::path::Path;

pub const TUNING_NAME: &str = "tuning.json";

/// The CPU's model name with its family and model numbers (`/proc/cpuinfo`), else the architecture.
///
/// Why the numbers: cloud VMs report a bare "AMD EPYC" for a Zen 1 (family 23 model 1) and a Zen 3
/// (family 25) alike, which differ ~2x in speed, so a tuning measured on one must not steer the other.
pub fn cpu_model() -> String {
    std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|t| cpu_model_from(&t))
        .unwrap_or_else(|| std::env::consts::ARCH.to_string())
}

/// [`cpu_model`] from the text of a `/proc/cpuinfo` (its first processor's lines).
pub fn cpu_model_from(cpuinfo: &str) -> Option<String> {
    let field = |key: &str| {
        cpuinfo
            .lines()
            .take_while(|l| !l.trim().is_empty())
            .find_map(|l| {
                let (k, v) = l.split_once(':')?;
                (k.trim() == key).then(|| v.trim().to_string())
            })
    };
    let name = field("model name")?;
    Some(match (field("cpu family"), field("model")) {
        (Some(f), Some(m)) => format!("{name} (family {f} model {m})"),
        _ => name,
    })
}
const FORMAT: u32 = 1;

/// `auto` takes the int8 trunk only where it took at most this share of the float path's time in every
/// round measured: below the few % a shared machine drifts between alternated runs.
pub const INT8_WINS_BELOW: f64 = 0.95;

#[derive(Clone, Debug, Default, Serialize, Deserialize, PartialEq)]
pub struct Tuning {
    pub format: u32,
    pub entries: Vec<Entry>,
}

/// One graph on one host.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct Entry {
    /// `/proc/cpuinfo`'s model name.
    pub cpu: String,
    /// The native kernels' ISA there (`avx2+fma`, `avx512`).
    pub isa: String,
    pub threads: usize,
    /// The graph's scale (`1_4`), for the reader.
    pub scale: String,
    pub graph_sha256: String,
    /// The int8 path's time over the float path's, lowest and highest over the rounds.
    pub int8_over_float: [f64; 2],
    pub rounds: usize,
    /// What `auto` runs: the int8 trunk (`int8_over_float[1] <= INT8_WINS_BELOW`) or float.
    pub int8: bool,
    /// The float path's time with the native Winograd encoder blocks over its time with ORT running
    /// them (`LMSC_ENCODER=ort`), lowest and highest over the rounds; absent in older files.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub winograd_over_ort: Option<[f64; 2]>,
    /// Whether the float path leaves the encoder blocks to ORT on this host: only where ORT was
    /// faster in every round (`winograd_over_ort[0] > 1`).
    #[serde(default)]
    pub encoder_ort: bool,
}

impl Entry {
    pub fn new(
        cpu: String,
        isa: String,
        threads: usize,
        scale: Scale,
        graph_sha256: String,
        ratios: &[f64],
    ) -> Entry {
        let lo = ratios.iter().copied().fold(f64::INFINITY, f64::min);
        let hi = ratios.iter().copied().fold(0.0, f64::max);
        Entry {
            cpu,
            isa,
            threads,
            scale: scale.name().to_string(),
            graph_sha256,
            int8_over_float: [lo, hi],
            rounds: ratios.len(),
            int8: !ratios.is_empty() && hi <= INT8_WINS_BELOW,
            winograd_over_ort: None,
            encoder_ort: false,
        }
    }

    /// Adds the Winograd-against-ORT encoder rounds (time ratios).
    pub fn with_encoder(mut self, ratios: &[f64]) -> Entry {
        if ratios.is_empty() {
            return self;
        }
        let lo = ratios.iter().copied().fold(f64::INFINITY, f64::min);
        let hi = ratios.iter().copied().fold(0.0, f64::max);
        self.winograd_over_ort = Some([lo, hi]);
        self.encoder_ort = lo > 1.0;
        self
    }
}

/// Refuses a tuning file above the configured cap before it is read or parsed.
fn check_len(len: u64, path: &Path) -> Result<()> {
    let max = crate::limits::limits()?.max_tuning_bytes;
    ensure!(
        len <= max,
        invalid!(
            "{} is {len} bytes, more than the {max} a tuning file may take (LMSC_MAX_TUNING_BYTES); \
             delete it or rerun `lmsc-runtime bench --tune`",
            path.display()
        )
    );
    Ok(())
}

impl Tuning {
    /// The tuning of the models directory `dir`; empty when it has none.
    pub fn read(dir: &Path) -> Result<Tuning> {
        let path = dir.join(TUNING_NAME);
        match std::fs::metadata(&path) {
            Ok(m) => check_len(m.len(), &path)?,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Tuning::default()),
            Err(_) => {}
        }
        let bytes = match std::fs::read(&path) {
            Ok(t) => t,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Tuning::default()),
            Err(e) => return Err(e).with_context(|| format!("cannot read {}", path.display())),
        };
        Tuning::parse(&bytes, &path)
    }

    /// [`Tuning::read`] on the file's bytes in memory; `path` labels them in errors.
    pub fn parse(bytes: &[u8], path: &Path) -> Result<Tuning> {
        check_len(bytes.len() as u64, path)?;
        let t: Tuning = serde_json::from_slice(bytes).with_context(|| {
            format!(
                "{} is not a tuning file; delete it or rerun `lmsc-runtime bench --tune`",
                path.display()
            )
        })?;
        ensure!(
            t.format == FORMAT,
            invalid!(
                "{} has format {}, this runtime reads {FORMAT}; rerun `lmsc-runtime bench --tune`",
                path.display(),
                t.format
            )
        );
        Ok(t)
    }

    pub fn write(&self, dir: &Path) -> Result<()> {
        let text = serde_json::to_string_pretty(self)?;
        write_atomic(&dir.join(TUNING_NAME), format!("{text}\n").as_bytes())
    }

    /// Adds `e`, replacing an entry for the same host, thread count and graph.
    pub fn record(&mut self, e: Entry) {
        self.format = FORMAT;
        self.entries.retain(|o| {
            !(o.cpu == e.cpu
                && o.isa == e.isa
                && o.threads == e.threads
                && o.graph_sha256 == e.graph_sha256)
        });
        self.entries.push(e);
    }

    /// What this host measured for this graph: the entry measured with `threads` if there is one,
    /// else any for the host; `None` when the host never measured this graph.
    pub fn entry_for(
        &self,
        cpu: &str,
        isa: &str,
        threads: usize,
        graph_sha256: &str,
    ) -> Option<&Entry> {
        let mine = |e: &&Entry| e.cpu == cpu && e.isa == isa && e.graph_sha256 == graph_sha256;
        let found: Vec<&Entry> = self.entries.iter().filter(mine).collect();
        found
            .iter()
            .find(|e| e.threads == threads)
            .or(found.first())
            .copied()
    }

    /// Whether `auto` runs the int8 trunk for this graph on this host ([`Tuning::entry_for`]).
    pub fn int8_for(
        &self,
        cpu: &str,
        isa: &str,
        threads: usize,
        graph_sha256: &str,
    ) -> Option<bool> {
        self.entry_for(cpu, isa, threads, graph_sha256)
            .map(|e| e.int8)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn entry(threads: usize, sha: &str, ratios: &[f64]) -> Entry {
        Entry::new(
            "cpu".into(),
            "avx2+fma".into(),
            threads,
            Scale::S1_4,
            sha.into(),
            ratios,
        )
    }

    #[test]
    fn the_cpu_key_tells_apart_processors_that_share_a_model_name() {
        let zen1 = "processor\t: 0\nvendor_id\t: AuthenticAMD\ncpu family\t: 23\nmodel\t\t: 1\nmodel name\t: AMD EPYC\n\nprocessor\t: 1\ncpu family\t: 99\n";
        let zen3 = zen1.replace(": 23", ": 25");
        assert_eq!(
            cpu_model_from(zen1).unwrap(),
            "AMD EPYC (family 23 model 1)"
        );
        assert_ne!(cpu_model_from(zen1), cpu_model_from(&zen3));
        // No numbers (e.g. an ARM cpuinfo with a model name): the name alone; nothing: None.
        assert_eq!(
            cpu_model_from("model name\t: Some CPU\n").unwrap(),
            "Some CPU"
        );
        assert_eq!(cpu_model_from("processor\t: 0\n"), None);
    }

    #[test]
    fn int8_only_where_it_won_every_round_on_this_host_and_graph() {
        assert!(entry(2, "a", &[0.80, 0.90]).int8);
        assert!(!entry(2, "a", &[0.80, 0.97]).int8, "one round lost");
        assert!(!entry(2, "a", &[]).int8);
        let mut t = Tuning::default();
        t.record(entry(2, "a", &[0.8, 0.9]));
        t.record(entry(4, "a", &[0.99, 1.0]));
        assert_eq!(t.int8_for("cpu", "avx2+fma", 2, "a"), Some(true));
        assert_eq!(t.int8_for("cpu", "avx2+fma", 4, "a"), Some(false));
        // Another thread count: the host's first entry.
        assert_eq!(t.int8_for("cpu", "avx2+fma", 8, "a"), Some(true));
        // Another graph, CPU or ISA: never measured.
        assert_eq!(t.int8_for("cpu", "avx2+fma", 2, "b"), None);
        assert_eq!(t.int8_for("other", "avx2+fma", 2, "a"), None);
        assert_eq!(t.int8_for("cpu", "avx512", 2, "a"), None);
        // Measuring again replaces.
        t.record(entry(2, "a", &[1.0, 1.1]));
        assert_eq!(t.entries.len(), 2);
        assert_eq!(t.int8_for("cpu", "avx2+fma", 2, "a"), Some(false));
    }

    #[test]
    fn ort_runs_the_encoder_only_where_it_won_every_round() {
        assert!(!entry(2, "a", &[1.0]).encoder_ort, "not measured: Winograd");
        assert!(!entry(2, "a", &[1.0]).with_encoder(&[0.8, 1.1]).encoder_ort);
        assert!(entry(2, "a", &[1.0]).with_encoder(&[1.05, 1.2]).encoder_ort);
        // Files written before the field read as Winograd.
        let old = r#"{"cpu":"c","isa":"avx2+fma","threads":2,"scale":"1_4","graph_sha256":"a",
            "int8_over_float":[1.0,1.0],"rounds":1,"int8":false}"#;
        let e: Entry = serde_json::from_str(old).unwrap();
        assert!(!e.encoder_ort && e.winograd_over_ort.is_none());
    }

    #[test]
    fn files_round_trip_and_bad_ones_say_what_to_do() {
        let dir = tempfile::tempdir().unwrap();
        assert_eq!(Tuning::read(dir.path()).unwrap(), Tuning::default());
        let mut t = Tuning::default();
        t.record(entry(2, "a", &[0.8, 0.9]));
        t.write(dir.path()).unwrap();
        assert_eq!(Tuning::read(dir.path()).unwrap(), t);
        std::fs::write(dir.path().join(TUNING_NAME), "{").unwrap();
        let err = format!("{:#}", Tuning::read(dir.path()).unwrap_err());
        assert!(err.contains("bench --tune"), "{err}");
    }
}
