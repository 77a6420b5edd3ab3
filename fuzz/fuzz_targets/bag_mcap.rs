#![no_main]
//! `lmsc_cli::fuzzing::bag_mcap`: see cli/src/fuzzing.rs.
libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    lmsc_cli::fuzzing::bag_mcap(data).expect("the fuzz scratch folder");
});
