#![no_main]
//! See `openglue_fuzz::checks::correspondences_csv`.

libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    openglue_fuzz::checks::correspondences_csv(data);
});
