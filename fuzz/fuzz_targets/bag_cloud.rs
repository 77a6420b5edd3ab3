#![no_main]
//! `lmsc_cli::fuzzing::bag_cloud`: see cli/src/fuzzing.rs.
libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    lmsc_cli::fuzzing::bag_cloud(data).expect("the fuzz scratch folder");
});
