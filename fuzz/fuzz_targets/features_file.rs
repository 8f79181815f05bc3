#![no_main]
//! See `openglue_fuzz::checks::features_file`.

libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    openglue_fuzz::checks::features_file(data);
});
