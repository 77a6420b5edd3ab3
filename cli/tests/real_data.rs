//! `lmsc-runtime eval` on official SemanticKITTI files (sequence 00, frame 0; v1.0).

#[path = "../../runtime/tests/common/mod.rs"]
mod common;

use lmsc_runtime::formats::voxel::{read_occupancy, Release};
use lmsc_runtime::grid::GridDims;

/// A real v1.0 frame read as v1.1 draws one notice naming `--release v1.0` from `eval`; the same frame
/// shifted to v1.1, or read with `--release v1.0`, draws none.
#[test]
fn v1_0_files_read_as_v1_1_are_named_once() {
    use lmsc_runtime::formats::voxel::{read_packed, write_packed};
    let dir = tempfile::tempdir().unwrap();
    let dims = GridDims::SEMANTIC_KITTI;
    let official = common::fixture_file(dir.path(), "000000.voxels.bin");
    let shifted = read_occupancy(&official, dims, Release::V1_0).unwrap();
    let as_stored = read_packed(&official, dims).unwrap();
    let make = |root: &std::path::Path, bin: &[u8]| {
        let vox = root.join("sequences/00/voxels");
        let pred = root.join("sequences/00/predictions");
        std::fs::create_dir_all(&vox).unwrap();
        std::fs::create_dir_all(&pred).unwrap();
        for stem in ["000000", "000005"] {
            write_packed(&vox.join(format!("{stem}.bin")), bin, dims).unwrap();
            // Nothing invalid in layer 0 either way: the .bin alone must decide here.
            write_packed(
                &vox.join(format!("{stem}.invalid")),
                &vec![0u8; dims.len()],
                dims,
            )
            .unwrap();
            std::fs::write(vox.join(format!("{stem}.label")), vec![0u8; 2 * dims.len()]).unwrap();
            std::fs::write(
                pred.join(format!("{stem}.label")),
                vec![0u8; 2 * dims.len()],
            )
            .unwrap();
        }
    };
    let eval = |root: &std::path::Path, release: &str| {
        let o = std::process::Command::new(env!("CARGO_BIN_EXE_lmsc-runtime"))
            .args(["eval", "--data"])
            .arg(root)
            .args(["--sequences", "00", "--release", release])
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        String::from_utf8_lossy(&o.stderr).into_owned()
    };
    let (old, new) = (dir.path().join("v10"), dir.path().join("v11"));
    make(&old, &as_stored);
    make(&new, &shifted);
    let err = eval(&old, "v1.1");
    assert_eq!(err.matches("--release v1.0").count(), 1, "{err}");
    assert!(err.contains("all 2 ground-truth frames"), "{err}");
    assert_eq!(eval(&old, "v1.0"), "");
    assert_eq!(
        eval(&new, "v1.1"),
        "",
        "a v1.1 real frame has voxels in layer 0"
    );
}
