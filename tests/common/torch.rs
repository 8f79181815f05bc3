//! Helpers of the torch reader tests (tests/weights_torch.rs, tests/weights_torch_legacy.rs).
#![allow(dead_code)]

use std::collections::BTreeSet;
use std::path::Path;

use openglue::core::StateDict;
use openglue::io::torch::read_torch_checkpoint;
use openglue::Error;
use serde_json::Value;

pub fn read(path: &Path) -> Vec<u8> {
    std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

/// The message of an `Error::Format` (panics on any other error).
pub fn message(e: &Error) -> String {
    match e {
        Error::Format { message, .. } => message.clone(),
        other => panic!("expected Error::Format, got {other:?}"),
    }
}

/// Reads `bytes` as "test.pth", which must fail with a message containing `needle`; returns it.
pub fn expect_err(bytes: &[u8], needle: &str) -> String {
    match read_torch_checkpoint(bytes, "test.pth") {
        Ok(sd) => panic!("expected an error containing {needle:?}, got {} tensors", sd.tensors.len()),
        Err(e) => {
            let m = message(&e);
            assert!(m.contains(needle), "error {m:?} does not contain {needle:?}");
            assert_eq!(e.to_string(), format!("test.pth: {m}"));
            m
        }
    }
}

/// Asserts that `sd` holds exactly the tensors of an expectation file written by the fixture
/// generators (`{"tensors": {key: {shape, dtype, bits}}}`, values as the hex bit patterns of their
/// f64 widening), bit for bit; returns the tensor count.
pub fn assert_matches_expected(sd: &StateDict, expected_json: &[u8], name: &str) -> usize {
    let exp: Value = serde_json::from_slice(expected_json).unwrap();
    let exp = exp["tensors"].as_object().unwrap();
    let want: BTreeSet<&str> = exp.keys().map(String::as_str).collect();
    let got: BTreeSet<&str> = sd.tensors.keys().map(String::as_str).collect();
    assert_eq!(got, want, "{name}: key sets differ");
    for (key, e) in exp {
        let t = &sd.tensors[key];
        let shape: Vec<usize> = e["shape"].as_array().unwrap().iter().map(|v| v.as_u64().unwrap() as usize).collect();
        assert_eq!(t.shape, shape, "{name}: {key} shape");
        let bits = e["bits"].as_array().unwrap();
        assert_eq!(t.data.len(), bits.len(), "{name}: {key} numel");
        for (i, (v, b)) in t.data.iter().zip(bits).enumerate() {
            let want = f64::from_bits(u64::from_str_radix(b.as_str().unwrap(), 16).unwrap());
            let same = if want.is_nan() { v.is_nan() } else { v.to_bits() == want.to_bits() };
            assert!(same, "{name}: {key}[{i}] = {v:e}, expected {want:e} ({})", e["dtype"]);
        }
    }
    sd.tensors.len()
}
