//! The bench's tables and the ratios between paths measured in the same rounds.

use super::Record;

/// The p50s of paths `a` and `b` (kernel-name prefixes) at `scale`, one pair per round both ran in: the
/// same scale on two paths, measured in the same rounds, so the ratio survives a noisy machine.
pub(super) fn paired_p50s(records: &[Record], scale: &str, a: &str, b: &str) -> Vec<(f64, f64)> {
    let p50 = |path: &str, round: usize| {
        records.iter().find_map(|r| match r {
            Record::Scale {
                scale: s,
                kernels,
                p50_ms,
                round: n,
                ..
            } if s == scale && kernels.starts_with(path) && *n == round => Some(*p50_ms),
            _ => None,
        })
    };
    let mut rounds: Vec<usize> = records
        .iter()
        .filter_map(|r| match r {
            Record::Scale { round, .. } => Some(*round),
            _ => None,
        })
        .collect();
    rounds.sort_unstable();
    rounds.dedup();
    rounds
        .iter()
        .filter_map(|&n| Some((p50(a, n)?, p50(b, n)?)))
        .collect()
}

pub(super) fn print_tables(records: &[Record]) {
    println!(
        "{:<6}{:>6}{:<16}{:<31}{:>9}{:>10}{:>9}{:>9}{:>8}{:>13}{:>10}",
        "scale",
        "round ",
        "graph",
        "kernels",
        "params",
        "start ms",
        "p50 ms",
        "min ms",
        "FPS",
        "+logits ms",
        "peak MiB"
    );
    for r in records {
        if let Record::Scale {
            scale,
            graph,
            kernels,
            params,
            session_start_ms,
            p50_ms,
            min_ms,
            fps,
            p50_with_logits_ms,
            peak_rss_mib,
            round,
            ..
        } = r
        {
            println!(
                "{scale:<6}{round:>5} {graph:<16}{kernels:<31}{:>9}{session_start_ms:>10.1}{p50_ms:>9.1}{min_ms:>9.1}\
                 {fps:>8.1}{p50_with_logits_ms:>13.1}{:>10}",
                params.map_or("-".to_string(), |p| p.to_string()),
                peak_rss_mib.map_or("-".to_string(), |m| format!("{m:.0}"))
            );
        }
    }
    let compare = |scale: &str, a: &str, b: &str, what: &str| {
        let pairs = paired_p50s(records, scale, a, b);
        if pairs.is_empty() {
            return;
        }
        let best = |f: fn(&(f64, f64)) -> f64| pairs.iter().map(f).fold(f64::INFINITY, f64::min);
        let ratios: Vec<f64> = pairs.iter().map(|(x, y)| x / y).collect();
        let (lo, hi) = ratios
            .iter()
            .fold((f64::INFINITY, 0f64), |(l, h), &r| (l.min(r), h.max(r)));
        println!(
            "{scale}: {what}: best p50 {:.1} vs {:.1} ms; time ratio {lo:.2}-{hi:.2} over {} round(s)",
            best(|p| p.0),
            best(|p| p.1),
            pairs.len()
        );
    };
    let mut seen = Vec::new();
    for r in records {
        if let Record::Scale { scale, .. } = r {
            if seen.contains(scale) {
                continue;
            }
            seen.push(scale.clone());
            compare(
                scale,
                "native (",
                "onnx",
                "native kernels / ONNX Runtime end to end",
            );
            compare(
                scale,
                "native-int8",
                "native (",
                "native int8 trunk / native float",
            );
            compare(
                scale,
                "native (",
                super::ORT_ENCODER,
                "native Winograd encoder blocks / ORT running them",
            );
            for path in ["native (", "native-int8", "onnx"] {
                compare(
                    scale,
                    path,
                    &format!("{}{path}", super::NO_RULE),
                    &format!(
                        "{path}{}: with the observed-voxel rule / without",
                        if path.ends_with('(') { "..)" } else { "" }
                    ),
                );
            }
            for path in ["native (", "native-int8"] {
                compare(
                    scale,
                    path,
                    &format!("{}{path}", super::GATE_OFF),
                    &format!(
                        "{path}{}: gated 1:1 head / ungated",
                        if path.ends_with('(') { "..)" } else { "" }
                    ),
                );
            }
            compare(
                scale,
                "native (",
                "peer",
                "native kernels / the PyTorch user's torch.onnx + ORT",
            );
        }
    }
    let settings: Vec<&Record> = records
        .iter()
        .filter(|r| matches!(r, Record::Setting { .. }))
        .collect();
    if !settings.is_empty() {
        println!("\nONNX Runtime options (labels only):");
        println!(
            "{:<6}{:<56}{:>10}{:>9}{:>9}",
            "scale", "setting", "start ms", "p50 ms", "min ms"
        );
        for r in settings {
            if let Record::Setting {
                scale,
                setting,
                session_start_ms,
                p50_ms,
                min_ms,
            } = r
            {
                println!(
                    "{scale:<6}{setting:<56}{session_start_ms:>10.1}{p50_ms:>9.1}{min_ms:>9.1}"
                );
            }
        }
    }
    for r in records {
        match r {
            Record::Libtorch {
                scale,
                median_ms,
                min_ms,
                ort_p50_ms,
                speedup,
            } => println!(
                "libtorch eager {scale}: median {median_ms:.1} ms, min {min_ms:.1} ms; ORT p50 {ort_p50_ms:.1} ms; \
                 ORT is {speedup:.2}x the speed"
            ),
            Record::Note { text } => println!("{text}"),
            _ => {}
        }
    }
}
