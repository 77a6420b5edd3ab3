//! The baseline beside every speed figure: what a PyTorch user runs. `scripts/bench_peer.py` loads the
//! models' own checkpoint into a plain PyTorch LMSCNet written from the reference spec, exports each
//! scale with `torch.onnx`, and times it in onnxruntime-python on the same grid and thread count. The
//! bench measures it in every round between its own paths, so the machine's drift moves both.

use super::Record;
use anyhow::{bail, ensure, Context, Result};
use lmsc_runtime::formats::npy::write_npy;
use lmsc_runtime::grid::Scale;
use ndarray::Array4;
use std::path::{Path, PathBuf};
use std::process::Command;

/// Exported peer graphs and the input they are timed on, in a directory removed on drop.
pub struct Peer {
    python: PathBuf,
    script: PathBuf,
    dir: PathBuf,
    input: PathBuf,
}

impl Drop for Peer {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.dir);
    }
}

/// The Python with torch and onnxruntime (`LMSC_PYTHON`, which `.cargo/config.toml` points at the
/// project venv) and the script (`LMSC_PEER_SCRIPT`, else the checkout this binary was built from).
fn locate() -> Result<(PathBuf, PathBuf)> {
    let python = std::env::var_os("LMSC_PYTHON")
        .map(PathBuf::from)
        .context("LMSC_PYTHON is not set (run through cargo, or point it at a Python with torch and onnxruntime)")?;
    let script = std::env::var_os("LMSC_PEER_SCRIPT")
        .map(PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("../scripts/bench_peer.py"));
    ensure!(
        python.is_file(),
        "LMSC_PYTHON={} does not exist (run scripts/setup.sh)",
        python.display()
    );
    ensure!(
        script.is_file(),
        "{} is missing (set LMSC_PEER_SCRIPT to the checkout's scripts/bench_peer.py)",
        script.display()
    );
    Ok((python, script))
}

fn run(cmd: &mut Command, what: &str) -> Result<String> {
    let out = cmd
        .output()
        .with_context(|| format!("cannot start {what}"))?;
    if !out.status.success() {
        let err = String::from_utf8_lossy(&out.stderr);
        bail!(
            "{what} failed: {}",
            err.lines()
                .rev()
                .find(|l| !l.trim().is_empty())
                .unwrap_or("no error output")
        );
    }
    Ok(String::from_utf8_lossy(&out.stdout).into_owned())
}

impl Peer {
    /// Exports `checkpoint` at `scales` for input grids like `occ` ([1, X, Y, Z]).
    pub fn prepare(checkpoint: &Path, scales: &[Scale], occ: &Array4<u8>) -> Result<Peer> {
        let (python, script) = locate()?;
        let dir = std::env::temp_dir().join(format!("lmsc-bench-peer-{}", std::process::id()));
        std::fs::create_dir_all(&dir)
            .with_context(|| format!("cannot create {}", dir.display()))?;
        let (_, x, y, z) = occ.dim();
        let input = dir.join("grid.npy");
        let peer = Peer {
            python,
            script,
            dir,
            input,
        };
        let flat: Vec<u8> = occ.iter().copied().collect();
        write_npy(&peer.input, &flat, &[1, x, y, z])?;
        let names: Vec<&str> = scales.iter().map(|s| s.name()).collect();
        run(
            Command::new(&peer.python)
                .arg(&peer.script)
                .arg("export")
                .arg("--checkpoint")
                .arg(checkpoint)
                .arg("--grid")
                .arg(format!("{x}x{y}x{z}"))
                .arg("--scales")
                .arg(names.join(","))
                .arg("--out")
                .arg(&peer.dir),
            "the torch.onnx export of the peer",
        )?;
        Ok(peer)
    }

    /// One timing of the peer at `scale`, in its own Python process.
    pub fn measure(&self, scale: Scale, threads: usize, iters: usize) -> Result<Record> {
        let graph = self.dir.join(format!("peer_{}.onnx", scale.name()));
        let text = run(
            Command::new(&self.python)
                .arg(&self.script)
                .arg("time")
                .arg("--graph")
                .arg(&graph)
                .arg("--input")
                .arg(&self.input)
                .arg("--threads")
                .arg(threads.to_string())
                .arg("--iters")
                .arg(iters.to_string()),
            "timing the peer",
        )?;
        let line = text
            .lines()
            .rev()
            .find(|l| l.starts_with('{'))
            .context("the peer printed no record")?;
        serde_json::from_str(line).with_context(|| format!("unreadable peer record {line:?}"))
    }
}
