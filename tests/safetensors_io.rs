//! `write_safetensors`: the bytes depend on the contents only, not on `HashMap` order.

use std::collections::HashMap;

use openglue::io::safetensors::{read_safetensors, write_safetensors, OwnedTensor};

fn tensors() -> Vec<(String, OwnedTensor)> {
    vec![
        ("b.weight".into(), OwnedTensor::f32(vec![2, 3], (0..6).map(|v| v as f32 * 0.5))),
        ("a.bias".into(), OwnedTensor::f64(vec![3], [1.0, -2.0, 3.5])),
        ("size".into(), OwnedTensor::i64(vec![2], [640, 480])),
    ]
}

fn metadata() -> HashMap<String, String> {
    // Each map gets its own random hash seed, so with eight keys an order-dependent writer
    // gives different headers for almost every pair of calls.
    (0..8).map(|i| (format!("key{i}"), format!("value {i}"))).collect()
}

#[test]
fn same_contents_give_the_same_bytes() {
    let first = write_safetensors(tensors(), Some(metadata())).unwrap();
    for _ in 0..20 {
        assert_eq!(write_safetensors(tensors(), Some(metadata())).unwrap(), first);
    }
    let n = u64::from_le_bytes(first[..8].try_into().unwrap()) as usize;
    assert_eq!(n % 8, 0, "header padded to 8 bytes");
    let header = std::str::from_utf8(&first[8..8 + n]).unwrap();
    let pos: Vec<usize> = (0..8).map(|i| header.find(&format!("\"key{i}\"")).unwrap()).collect();
    assert!(pos.windows(2).all(|w| w[0] < w[1]), "metadata keys in sorted order: {header}");
}

#[test]
fn sorted_header_reads_back() {
    let bytes = write_safetensors(tensors(), Some(metadata())).unwrap();
    let st = read_safetensors(&bytes, "test").unwrap();
    assert_eq!(st.metadata, metadata());
    let w = &st.tensors["b.weight"];
    assert_eq!(w.shape, vec![2, 3]);
    assert_eq!(w.data, vec![0.0, 0.5, 1.0, 1.5, 2.0, 2.5]);
    assert_eq!(st.tensors["a.bias"].data, vec![1.0, -2.0, 3.5]);
    assert_eq!(st.tensors["size"].data, vec![640.0, 480.0]);
}
