//! `include/lmsc.h` is generated from `src/lib.rs` by cbindgen and committed; this fails when the two
//! drift apart. `LMSC_BLESS=1 cargo test -p lmsc-capi --test header` rewrites the header.

use std::path::Path;

#[test]
fn committed_header_is_current() {
    let crate_dir = Path::new(env!("CARGO_MANIFEST_DIR"));
    let config = cbindgen::Config::from_file(crate_dir.join("cbindgen.toml")).unwrap();
    let mut generated = Vec::new();
    cbindgen::Builder::new()
        .with_crate(crate_dir)
        .with_config(config)
        .generate()
        .expect("cbindgen could not generate the header")
        .write(&mut generated);
    let generated = String::from_utf8(generated).unwrap();
    let path = crate_dir.join("include/lmsc.h");
    if std::env::var_os("LMSC_BLESS").is_some() {
        std::fs::write(&path, &generated).unwrap();
    }
    let committed = std::fs::read_to_string(&path).unwrap_or_default();
    assert!(
        committed == generated,
        "{} is stale: run LMSC_BLESS=1 cargo test -p lmsc-capi --test header and commit it",
        path.display()
    );
    for name in [
        "lmsc_engine_open",
        "lmsc_complete_points",
        "lmsc_complete_grid",
        "lmsc_last_error",
        "LMSC_ABI_VERSION",
        "typedef struct LmscEngine LmscEngine",
    ] {
        assert!(generated.contains(name), "the header lacks {name}");
    }
}
