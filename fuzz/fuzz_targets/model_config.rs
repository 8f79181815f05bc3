#![no_main]
//! See `openglue_fuzz::checks::model_config`.

libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    openglue_fuzz::checks::model_config(data);
});
