#![no_main]
//! `lmsc::fuzzing::pointcloud2`: see capi/src/fuzzing.rs.
libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    let _ = lmsc::fuzzing::pointcloud2(data);
});
