#![no_main]
//! See `openglue_fuzz::checks::safetensors_weights`.

libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    openglue_fuzz::checks::safetensors_weights(data);
});
