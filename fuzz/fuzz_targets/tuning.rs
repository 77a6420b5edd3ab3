#![no_main]
//! `lmsc_runtime::fuzzing::tuning`: see runtime/src/fuzzing.rs.
libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    lmsc_runtime::fuzzing::tuning(data).expect("the fuzz scratch folder");
});
