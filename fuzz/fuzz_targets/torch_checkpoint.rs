#![no_main]
//! See `openglue_fuzz::checks::torch_checkpoint`.

libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    openglue_fuzz::checks::torch_checkpoint(data);
});
