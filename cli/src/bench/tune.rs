//! `bench --tune`: what the rounds measured, per graph int8 against float and the float path's
//! Winograd encoder blocks against ORT running them, into `tuning.json`.

use super::report::paired_p50s;
use super::{cpu_model, resolved_threads, BenchArgs, Record};
use anyhow::{Context, Result};
use lmsc_runtime::grid::Scale;

/// Writes what `--tune` measured into `models/tuning.json` and says what `auto` will run.
pub(super) fn write_tuning(args: &BenchArgs, records: &[Record], scales: &[Scale]) -> Result<()> {
    use lmsc_runtime::engine::tuning::{Entry, Tuning, TUNING_NAME};
    let mut tuning = Tuning::read(&args.models)?;
    // Entries for graphs no longer in the directory (a re-export) can never match again.
    let mut current = Vec::new();
    for e in std::fs::read_dir(&args.models)
        .with_context(|| format!("listing {}", args.models.display()))?
    {
        let p = e?.path();
        if p.extension().is_some_and(|x| x == "onnx") {
            let bytes = std::fs::read(&p).with_context(|| format!("reading {}", p.display()))?;
            current.push(lmsc_runtime::manifest::sha256_hex(&bytes));
        }
    }
    tuning.entries.retain(|e| current.contains(&e.graph_sha256));
    let isa = lmsc_runtime::native::simd::Isa::detect().name().to_string();
    for &scale in scales {
        let pairs = paired_p50s(records, scale.name(), "native-int8", "native (");
        let graph = records.iter().find_map(|r| match r {
            Record::Scale {
                scale: s, graph, ..
            } if s == scale.name() => Some(graph.clone()),
            _ => None,
        });
        let (Some(graph), false) = (graph, pairs.is_empty()) else {
            eprintln!("tuning {scale}: not measured (no calibrated int8 trunk against float here)");
            continue;
        };
        let path = args.models.join(&graph);
        let bytes = std::fs::read(&path).with_context(|| format!("reading {}", path.display()))?;
        let ratios: Vec<f64> = pairs.iter().map(|(i, f)| i / f).collect();
        let encoder: Vec<f64> = paired_p50s(records, scale.name(), "native (", super::ORT_ENCODER)
            .iter()
            .map(|(w, o)| w / o)
            .collect();
        let e = Entry::new(
            cpu_model(),
            isa.clone(),
            resolved_threads(args),
            scale,
            lmsc_runtime::manifest::sha256_hex(&bytes),
            &ratios,
        )
        .with_encoder(&encoder);
        eprintln!(
            "tuning {scale}: int8 / float {:.2}-{:.2} over {} round(s): auto runs {}",
            e.int8_over_float[0],
            e.int8_over_float[1],
            e.rounds,
            if e.int8 { "the int8 trunk" } else { "float" }
        );
        match e.winograd_over_ort {
            Some([lo, hi]) => {
                eprintln!(
                "tuning {scale}: Winograd encoder blocks / ORT {lo:.2}-{hi:.2}: float runs them {}",
                if e.encoder_ort { "in ORT" } else { "as Winograd" }
            )
            }
            None => eprintln!(
                "tuning {scale}: encoder blocks not compared (this graph has none, or --in-process)"
            ),
        }
        tuning.record(e);
    }
    tuning.write(&args.models)?;
    eprintln!("wrote {}", args.models.join(TUNING_NAME).display());
    Ok(())
}
