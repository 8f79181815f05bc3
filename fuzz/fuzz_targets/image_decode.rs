#![no_main]
//! See `openglue_fuzz::checks::image_decode`.

libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    openglue_fuzz::checks::image_decode(data);
});
