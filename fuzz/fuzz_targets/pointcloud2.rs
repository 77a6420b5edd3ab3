#![no_main]
//! `lmsc_runtime::fuzzing::pointcloud2`: see runtime/src/fuzzing.rs.
libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    lmsc_runtime::fuzzing::pointcloud2(data).expect("the fuzz scratch folder");
});
