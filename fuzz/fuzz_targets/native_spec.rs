#![no_main]
//! `lmsc_runtime::fuzzing::native_spec`: see runtime/src/fuzzing.rs.
libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    lmsc_runtime::fuzzing::native_spec(data).expect("the fuzz scratch folder");
});
