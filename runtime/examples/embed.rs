//! The smallest embedding of LMSC in robot software: only `lmsc-runtime` as a dependency (no CLI,
//! progress-bar or image crates), a scan in, a label grid and its voxel centres out, and the library's
//! typed error matched to decide what to do.
//!
//! ```sh
//! gunzip -c runtime/tests/fixtures/semantickitti/000000.bin.gz > /tmp/000000.bin
//! cargo run --release -p lmsc-runtime --example embed -- models /tmp/000000.bin 4
//! ```
//! Arguments: a models directory, a KITTI velodyne `.bin` scan, and the scale (1, 2, 4 or 8; default 4).

use lmsc_runtime::embed::{check_point_input, complete_grid};
use lmsc_runtime::engine::{Engine, EngineOptions};
use lmsc_runtime::formats::velodyne::read_scan;
use lmsc_runtime::grid::Scale;
use lmsc_runtime::voxelize::voxelize;
use lmsc_runtime::Error;
use std::process::ExitCode;

fn main() -> ExitCode {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let (Some(models), Some(scan)) = (args.first(), args.get(1)) else {
        eprintln!("usage: embed MODELS_DIR SCAN.bin [SCALE: 1|2|4|8]");
        return ExitCode::from(2);
    };
    let scale = match args.get(2).map_or(Ok(Scale::S1_4), |s| s.parse::<Scale>()) {
        Ok(s) => s,
        Err(e) => {
            eprintln!("{e}");
            return ExitCode::from(2);
        }
    };
    match run(models, scan, scale) {
        Ok(()) => ExitCode::SUCCESS,
        // What a robot does differs by kind: a bad scan is skipped, a missing or refused model is a
        // deployment fault, anything else is worth a retry or a report.
        Err(Error::InvalidInput(m)) => {
            eprintln!("skipping this scan: {m}");
            ExitCode::from(3)
        }
        Err(e @ (Error::ModelNotFound(_) | Error::ModelRejected(_))) => {
            eprintln!("the models cannot be used: {e}");
            ExitCode::from(4)
        }
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::FAILURE
        }
    }
}

fn run(models: &str, scan: &str, scale: Scale) -> lmsc_runtime::Result<()> {
    let options = EngineOptions {
        scales: Some(vec![scale]),
        ..EngineOptions::default()
    };
    let engine = Engine::open_with(models, &options)?;
    check_point_input(&engine, scale)?;
    let points = read_scan(std::path::Path::new(scan))?;
    let grid = voxelize(&points, None, engine.grid())?;
    let scene = complete_grid(&engine, &grid.grid, scale)?;
    let centres = scene.voxel_centres(None);
    let mut per_class = [0usize; 256];
    for c in &centres {
        per_class[c.class as usize] += 1;
    }
    let info = engine.info(scale)?;
    println!(
        "{scan}: {} points, {} voxels occupied in the input; completed at {scale}: {} x {} x {} grid, \
         {} non-empty voxels",
        grid.stats.points,
        grid.stats.occupied,
        scene.dims.x,
        scene.dims.y,
        scene.dims.z,
        centres.len()
    );
    for (class, n) in per_class.iter().enumerate().filter(|(_, &n)| n > 0) {
        let name = info.class_names.get(class).map_or("?", String::as_str);
        println!("  {name:>14}: {n}");
    }
    Ok(())
}
