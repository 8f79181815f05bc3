#![no_main]
//! See `openglue_fuzz::checks::batch_jsonl`.

libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    openglue_fuzz::checks::batch_jsonl(data);
});
