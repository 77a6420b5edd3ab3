//! `lmsc-runtime` over a directory, killed with SIGKILL at seeded random moments: in each round a fresh run
//! is killed, the rerun of that partial output is killed again, and a last rerun completes it. After every
//! kill each output file present must be byte-identical to the one an uninterrupted run writes (never half
//! a file); after the last rerun the output must equal the uninterrupted run's exactly.

#[path = "../../runtime/tests/common/mod.rs"]
mod common;

use common::{contract, packed_grid, walk};
use std::fs;
use std::os::unix::process::ExitStatusExt;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

const SEQUENCES: [&str; 2] = ["00", "01"];
const FRAMES_PER_SEQUENCE: usize = 15;
const ROUNDS: usize = 3;

fn dataset(root: &Path) {
    for (s, seq) in SEQUENCES.iter().enumerate() {
        let dir = root.join("sequences").join(seq).join("voxels");
        fs::create_dir_all(&dir).unwrap();
        for f in 0..FRAMES_PER_SEQUENCE {
            let seed = (s * FRAMES_PER_SEQUENCE + f) as u32 + 1;
            fs::write(dir.join(format!("{:06}.bin", f * 5)), packed_grid(seed)).unwrap();
        }
    }
}

fn command(ds: &Path, out: &Path) -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_lmsc-runtime"));
    c.args(["--models"])
        .arg(contract())
        .args([
            "--scale",
            "1_2",
            "--png",
            "--ply",
            "--npy",
            "--quiet",
            "--threads",
            "1",
        ])
        .arg("--input")
        .arg(ds)
        .arg("--out")
        .arg(out)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped());
    c
}

/// Relative path -> contents, for every file below `dir`.
fn files(dir: &Path) -> Vec<(PathBuf, Vec<u8>)> {
    let mut v: Vec<_> = walk(dir)
        .into_iter()
        .map(|p| {
            (
                p.strip_prefix(dir).unwrap().to_path_buf(),
                fs::read(&p).unwrap(),
            )
        })
        .collect();
    v.sort();
    v
}

/// A temporary file of an interrupted atomic write: hidden, so no reader takes it for an output.
fn is_temporary(rel: &Path) -> bool {
    let name = rel.file_name().unwrap().to_string_lossy();
    name.starts_with('.') && name.contains(".tmp.")
}

/// Starts a run into `out` and SIGKILLs it after `delay`; true if it was still running.
fn kill_after(ds: &Path, out: &Path, delay: Duration) -> bool {
    let mut child = command(ds, out).spawn().unwrap();
    std::thread::sleep(delay);
    child.kill().unwrap();
    let status = child.wait().unwrap();
    assert!(status.signal() == Some(9) || status.success(), "{status:?}");
    status.signal() == Some(9)
}

/// Checks that every non-temporary file below `out` equals the reference; returns how many there are and
/// the temporary files.
fn check_whole(out: &Path, reference: &[(PathBuf, Vec<u8>)], when: &str) -> (usize, Vec<PathBuf>) {
    let (mut whole, mut temporary) = (0, vec![]);
    if !out.exists() {
        return (0, temporary);
    }
    for (rel, bytes) in files(out) {
        if is_temporary(&rel) {
            temporary.push(out.join(rel));
            continue;
        }
        let (_, expected) = reference
            .iter()
            .find(|(r, _)| *r == rel)
            .unwrap_or_else(|| panic!("{when}: unexpected file {}", rel.display()));
        assert!(
            bytes == *expected,
            "{when}: {} is not the file an uninterrupted run writes ({} of {} bytes)",
            rel.display(),
            bytes.len(),
            expected.len()
        );
        whole += 1;
    }
    (whole, temporary)
}

#[test]
fn killed_runs_leave_only_whole_files_and_a_rerun_completes_them() {
    let t = tempfile::tempdir().unwrap();
    let ds = t.path().join("ds");
    dataset(&ds);
    let reference_dir = t.path().join("reference");
    let started = Instant::now();
    let o = command(&ds, &reference_dir).output().unwrap();
    let full = started.elapsed();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let reference = files(&reference_dir);
    let frames = SEQUENCES.len() * FRAMES_PER_SEQUENCE;
    assert_eq!(
        reference.len(),
        4 * frames,
        "label, npy, png and ply per frame"
    );

    let mut rng = 0x2545_F491_4F6C_DD1Du64;
    let mut fraction = move || {
        rng ^= rng << 13;
        rng ^= rng >> 7;
        rng ^= rng << 17;
        (rng % 1000) as f64 / 1000.0
    };
    let (mut kills, mut mid_run) = (0, 0);
    let mut temporaries = std::collections::BTreeSet::new();
    for round in 0..ROUNDS {
        let out = t.path().join(format!("out{round}"));
        // The first kill must land mid-run: retry sooner if the run beat it (the machine got faster).
        let mut delay = full.mul_f64(0.05 + 0.65 * fraction());
        while !kill_after(&ds, &out, delay) {
            kills += 1;
            assert!(delay > Duration::from_millis(5), "no kill landed mid-run");
            let _ = fs::remove_dir_all(&out);
            delay /= 2;
        }
        kills += 1;
        mid_run += 1;
        let when = format!("round {round}, first kill after {delay:.0?}");
        let (whole, temp) = check_whole(&out, &reference, &when);
        temporaries.extend(temp);
        eprintln!(
            "{when}: {whole} of {} outputs present, all whole",
            reference.len()
        );
        // Kill the rerun of that partial output too (it may finish first: fewer frames are left).
        let delay = full.mul_f64(0.05 + 0.5 * fraction());
        let killed = kill_after(&ds, &out, delay);
        kills += 1;
        mid_run += killed as usize;
        let when = format!("round {round}, second kill after {delay:.0?}");
        let (whole, temp) = check_whole(&out, &reference, &when);
        temporaries.extend(temp);
        eprintln!(
            "{when} ({}): {whole} of {} outputs present, all whole",
            if killed {
                "mid-run"
            } else {
                "the rerun had finished"
            },
            reference.len()
        );
        let o = command(&ds, &out).output().unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let finished: Vec<_> = files(&out)
            .into_iter()
            .filter(|(rel, _)| !is_temporary(rel))
            .collect();
        assert!(
            finished == reference,
            "round {round}: the rerun did not complete the outputs"
        );
    }
    eprintln!(
        "{kills} SIGKILLs ({mid_run} mid-run, a full run takes {full:.0?}): every present file whole after \
         each, {} hidden temporary files left by killed writes, every rerun completed all {} outputs \
         byte-identical to an uninterrupted run",
        temporaries.len(),
        reference.len()
    );
}
