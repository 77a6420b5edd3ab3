#![no_main]
//! `lmsc_runtime::fuzzing::velodyne`: see runtime/src/fuzzing.rs.
libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    lmsc_runtime::fuzzing::velodyne(data).expect("the fuzz scratch folder");
});
