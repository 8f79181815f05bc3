#![no_main]
//! See `openglue_fuzz::checks::pairs_file`.

libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    openglue_fuzz::checks::pairs_file(data);
});
