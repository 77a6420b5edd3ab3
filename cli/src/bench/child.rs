//! One scale per child process of this executable, so each peak RSS is that scale's alone.

use super::*;

/// How the records name the float path when ORT runs the encoder blocks (`LMSC_ENCODER=ort`, or a
/// host where `--tune` measured ORT faster).
pub(crate) const ORT_ENCODER: &str = "native, ORT encoder";

/// Runs one scale in a fresh child process (with `env` set) and parses its records.
pub(super) fn measure_in_child(
    args: &BenchArgs,
    scale: Scale,
    kernels: Kernels,
    env: &[(&str, &str)],
) -> Result<Vec<Record>> {
    let exe = std::env::current_exe()
        .context("cannot find this executable to measure in a child process")?;
    let mut cmd = Command::new(&exe);
    cmd.envs(env.iter().copied());
    cmd.arg("bench")
        .arg("--child")
        .arg("--json")
        .arg("--models")
        .arg(&args.models)
        .arg("--scales")
        .arg(scale.name())
        .arg("--kernels")
        .arg(kernels.name())
        .arg("--threads")
        .arg(resolved_threads(args).to_string())
        .arg("--iters")
        .arg(args.iters.to_string())
        .arg("--study-iters")
        .arg(args.study_iters.to_string())
        .arg("--density")
        .arg(args.density.to_string())
        .arg("--seed")
        .arg(args.seed.to_string());
    if let Some(input) = &args.input {
        cmd.arg("--input").arg(input);
    }
    if let Some(g) = args.grid {
        cmd.arg("--grid").arg(g.to_string());
    }
    if args.study {
        cmd.arg("--study");
    }
    if let Some(l) = &args.ort_library {
        cmd.arg("--ort-library").arg(l);
    }
    if args.no_observed {
        cmd.arg("--no-observed");
    }
    cmd.arg("--gate").arg(args.gate.name());
    let out = cmd
        .output()
        .with_context(|| format!("cannot start {} for scale {scale}", exe.display()))?;
    if !out.status.success() {
        let err = String::from_utf8_lossy(&out.stderr);
        bail!(
            "measuring scale {scale} failed: {}",
            err.lines()
                .rev()
                .find(|l| !l.trim().is_empty())
                .unwrap_or("no error output")
        );
    }
    parse_records(&String::from_utf8_lossy(&out.stdout))
}

pub(super) fn parse_records(text: &str) -> Result<Vec<Record>> {
    text.lines()
        .filter(|l| l.starts_with('{'))
        .map(|l| serde_json::from_str(l).with_context(|| format!("unreadable bench record {l:?}")))
        .collect()
}
