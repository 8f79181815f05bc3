//! Tests of the legacy (torch < 1.6, non-zip) `torch.save` format through the public API
//! (`openglue::io::torch`).
//!
//! Fixtures come from `scripts/make_torch_legacy_fixtures.py` (torch 2.15): files written by
//! `torch.save(..., _use_new_zipfile_serialization=False)` and, in the layout torch < 0.4 wrote
//! under Python 2, files torch 2.15 still reads; the expected values are what `torch.load`
//! returned for each. Corrupt, truncated and hostile files are built here, with a small legacy
//! file writer and a pickle assembler.

mod common;
use common::torch::{assert_matches_expected, expect_err, read};

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use openglue::io::torch::{is_legacy_torch, is_zip, read_torch_checkpoint};
use proptest::prelude::*;
use serde_json::Value;

fn fixture_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/weights/torch_legacy")
}

fn fixture(name: &str) -> Vec<u8> {
    read(&fixture_dir().join(name))
}

/// The legacy files (everything but the .json expectations), sorted.
fn legacy_fixtures() -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(fixture_dir())
        .expect("fixtures/weights/torch_legacy exists (run scripts/make_torch_legacy_fixtures.py)")
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().and_then(|e| e.to_str()) != Some("json"))
        .collect();
    v.sort();
    v
}

// ---------------------------------------------------------------------------------------------
// Generated fixtures
// ---------------------------------------------------------------------------------------------

/// Reads `path` and compares every tensor with what torch.load returned; returns the count.
fn check_against_json(path: &Path) -> usize {
    let bytes = read(path);
    let name = path.file_name().unwrap().to_string_lossy().to_string();
    assert!(!is_zip(&bytes) && is_legacy_torch(&bytes), "{name}: not sniffed as legacy");
    let sd = read_torch_checkpoint(&bytes, &name).unwrap_or_else(|e| panic!("{name}: {e}"));
    assert_eq!(sd.source, name);
    assert_matches_expected(&sd, &read(&fixture_dir().join(format!("{name}.json"))), &name)
}

#[test]
fn every_fixture_matches_torch_load_exactly() {
    let files: Vec<PathBuf> = legacy_fixtures().into_iter().filter(|p| !p.ends_with("whole_module.pth")).collect();
    assert_eq!(files.len(), 7, "expected the generated fixtures, found {files:?}");
    let mut tensors = 0;
    for f in &files {
        let n = check_against_json(f);
        assert!(n > 0, "{}: no tensors", f.display());
        tensors += n;
    }
    assert!(tensors >= 40, "{tensors} tensors in all");
}

#[test]
fn plain_state_dict_details() {
    let sd = read_torch_checkpoint(&fixture("plain.pth"), "plain.pth").unwrap();
    for skipped in ["nested", "an_int", "a_list"] {
        assert!(!sd.contains(skipped), "{skipped} should be skipped");
    }
    assert_eq!(sd.expect("scalar", &[]).unwrap().data, vec![-1.25]);
    assert_eq!(sd.expect("scalar_i64", &[]).unwrap().data, vec![7.0]);
    assert!(sd.expect("empty", &[0, 3]).unwrap().data.is_empty());
    assert_eq!(sd.get("i64").unwrap().data[4], -(2f64.powi(63)));
    assert_eq!(sd.get("u8").unwrap().data, vec![0.0, 255.0, 17.0]);
    assert_eq!(sd.get("bool").unwrap().data, vec![1.0, 0.0, 1.0]);
    let f16 = &sd.get("f16").unwrap().data;
    assert!(f16[1] == 0.0 && f16[1].is_sign_negative() && f16[4] == 65504.0 && f16[7].is_nan());
    // Two tensors on one storage: shared_b starts where shared_a ends, and the JSON check
    // pins both to torch's values.
    assert_eq!(sd.expect("shared_a", &[3]).unwrap().data.len(), 3);
    assert_eq!(sd.expect("shared_b", &[2, 3]).unwrap().data.len(), 6);
    let t = sd.expect("transposed", &[4, 3]).unwrap();
    let e = sd.expect("expanded", &[2, 3]).unwrap();
    assert_eq!(e.data[..3], e.data[3..]);
    assert_eq!(t.data.len(), 12);
}

#[test]
fn the_state_dict_is_chosen_by_entry_name() {
    let module_keys: BTreeSet<&str> = ["0.weight", "0.bias", "2.weight", "2.bias"].into();
    // {'epoch', 'state_dict', 'optimizer', 'arch'}: the optimizer's tensors are not read.
    let sd = read_torch_checkpoint(&fixture("state_dict_extra.pth"), "x").unwrap();
    assert_eq!(sd.tensors.keys().map(String::as_str).collect::<BTreeSet<_>>(), module_keys);
    // {'n_iter', 'model_state_dict', 'optimizer_state_dict', 'loss'} (pytorch-superpoint).
    let sd = read_torch_checkpoint(&fixture("model_state_dict.pth.tar"), "x").unwrap();
    assert_eq!(sd.tensors.keys().map(String::as_str).collect::<BTreeSet<_>>(), module_keys);
    sd.expect("0.weight", &[2, 1, 3, 3]).unwrap();
    // Python 2 style {'epoch', 'state_dict': OrderedDict([[k, v], ...])}.
    let sd = read_torch_checkpoint(&fixture("old_style.pth"), "x").unwrap();
    let keys: BTreeSet<&str> = sd.tensors.keys().map(String::as_str).collect();
    assert_eq!(keys, ["0.weight", "1.running_mean", "1.running_var"].into());
}

#[test]
fn batchnorm_buffers() {
    let sd = read_torch_checkpoint(&fixture("batchnorm.pth"), "bn").unwrap();
    assert_eq!(sd.expect("1.num_batches_tracked", &[]).unwrap().data, vec![3.0]);
    let var = sd.expect("1.running_var", &[3]).unwrap();
    assert!(var.data.iter().all(|&v| v > 0.0 && v != 1.0), "{:?}", var.data);
    sd.expect("1.weight", &[3]).unwrap();
    sd.expect("0.weight", &[3, 1, 3, 3]).unwrap();
}

#[test]
fn storage_views_index_into_their_root() {
    // The root holds 0.5 * i - 3 for i in 0..20; see the generator for the views.
    let sd = read_torch_checkpoint(&fixture("storage_views.pth"), "v").unwrap();
    let root = |i: usize| 0.5 * i as f64 - 3.0;
    assert_eq!(sd.expect("a", &[2, 3]).unwrap().data, (6..12).map(root).collect::<Vec<_>>());
    assert_eq!(sd.expect("b", &[4]).unwrap().data, [10, 12, 14, 16].map(root).to_vec());
    assert_eq!(sd.expect("d", &[]).unwrap().data, vec![root(13)]);
    let c = sd.expect("c", &[3, 2]).unwrap();
    assert_eq!(c.data, [1, 10, 4, 13, 7, 16].map(root).to_vec());
}

#[test]
fn a_whole_pickled_module_is_refused_clearly() {
    let exp: Value = serde_json::from_slice(&fixture("whole_module.pth.json")).unwrap();
    let needle = exp["error"].as_str().unwrap();
    let m = expect_err(&fixture("whole_module.pth"), needle);
    assert!(m.contains("saved object is an opaque object, expected a dict"), "{m}");
}

// ---------------------------------------------------------------------------------------------
// Hand-made legacy files
// ---------------------------------------------------------------------------------------------

/// A pickle assembler for hand-made (and hostile) pickles.
struct P(Vec<u8>);

impl P {
    fn new() -> P {
        P(vec![0x80, 2])
    }
    fn op(mut self, b: u8) -> P {
        self.0.push(b);
        self
    }
    fn raw(mut self, b: &[u8]) -> P {
        self.0.extend_from_slice(b);
        self
    }
    fn mark(self) -> P {
        self.op(b'(')
    }
    fn s(self, s: &str) -> P {
        let mut p = self.op(b'X');
        p.0.extend((s.len() as u32).to_le_bytes());
        p.raw(s.as_bytes())
    }
    fn int(self, v: i64) -> P {
        let mut p = self.op(0x8a).op(8);
        p.0.extend(v.to_le_bytes());
        p
    }
    fn global(self, m: &str, n: &str) -> P {
        self.op(b'c').raw(m.as_bytes()).op(b'\n').raw(n.as_bytes()).op(b'\n')
    }
    fn ints(self, v: &[i64]) -> P {
        let mut p = self.mark();
        for &x in v {
            p = p.int(x);
        }
        p.op(b't')
    }
    fn put(self, i: u8) -> P {
        self.op(b'q').op(i)
    }
    fn get(self, i: u8) -> P {
        self.op(b'h').op(i)
    }
    /// `('storage', torch.<st>, key, 'cpu', numel, view)`, view `None` or `(key, offset, numel)`.
    fn pid(self, st: &str, key: &str, numel: i64, view: Option<(&str, i64, i64)>) -> P {
        let p = self.mark().s("storage").global("torch", st).s(key).s("cpu").int(numel);
        let p = match view {
            None => p.op(b'N'),
            Some((k, off, n)) => p.mark().s(k).int(off).int(n).op(b't'),
        };
        p.op(b't').op(b'Q')
    }
    /// `_rebuild_tensor_v2(pid(st, key, numel, view), offset, size, stride, False, {})`.
    #[allow(clippy::too_many_arguments)]
    fn tensor_on(
        self,
        st: &str,
        key: &str,
        numel: i64,
        view: Option<(&str, i64, i64)>,
        offset: i64,
        size: &[i64],
        stride: &[i64],
    ) -> P {
        self.global("torch._utils", "_rebuild_tensor_v2")
            .mark()
            .pid(st, key, numel, view)
            .int(offset)
            .ints(size)
            .ints(stride)
            .op(0x89)
            .op(b'}')
            .op(b't')
            .op(b'R')
    }
    fn tensor(self, key: &str, numel: i64, offset: i64, size: &[i64], stride: &[i64]) -> P {
        self.tensor_on("FloatStorage", key, numel, None, offset, size, stride)
    }
    fn stop(self) -> Vec<u8> {
        self.op(b'.').0
    }
}

/// The magic number 0x1950a86a20f9469cfc6c pickled with protocol 2, as torch writes it.
const MAGIC: [u8; 15] = [0x80, 2, 0x8a, 10, 0x6c, 0xfc, 0x9c, 0x46, 0xf9, 0x20, 0x6a, 0xa8, 0x50, 0x19, b'.'];

/// A legacy file: the header pickles, `object`, the key list, and one record per
/// `(element count, bytes)`.
fn legacy(object: &[u8], keys: &[&str], records: &[(u64, Vec<u8>)]) -> Vec<u8> {
    legacy_with_version(1001, object, keys, records)
}

fn legacy_with_version(version: i64, object: &[u8], keys: &[&str], records: &[(u64, Vec<u8>)]) -> Vec<u8> {
    let mut out = MAGIC.to_vec();
    out.extend(P::new().int(version).stop());
    out.extend(P::new().op(b'}').mark().s("little_endian").op(0x88).op(b'u').stop());
    out.extend(object);
    let mut list = P::new().op(b']').mark();
    for k in keys {
        list = list.s(k);
    }
    out.extend(list.op(b'e').stop());
    for (count, data) in records {
        out.extend(count.to_le_bytes());
        out.extend(data);
    }
    out
}

fn f32_bytes(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

fn six() -> (u64, Vec<u8>) {
    (6, f32_bytes(&[1.0, 2.0, 3.0, 4.0, 5.0, 6.0]))
}

/// `{"w": tensor}` on storage "1" of 6 floats.
fn one_tensor(offset: i64, size: &[i64], stride: &[i64]) -> Vec<u8> {
    P::new().op(b'}').mark().s("w").tensor("1", 6, offset, size, stride).op(b'u').stop()
}

#[test]
fn hand_made_files_read() {
    let sd = read_torch_checkpoint(&legacy(&one_tensor(1, &[2], &[2]), &["1"], &[six()]), "t").unwrap();
    assert_eq!(sd.expect("w", &[2]).unwrap().data, vec![2.0, 4.0]);
    // Unused bytes after the last record are ignored, as torch.load ignores them.
    let mut f = legacy(&one_tensor(0, &[3], &[1]), &["1"], &[six()]);
    f.extend(b"trailing");
    assert_eq!(read_torch_checkpoint(&f, "t").unwrap().get("w").unwrap().data, vec![1.0, 2.0, 3.0]);
    // The same storage as 3 longs by a later persistent id: the same 24 bytes, reinterpreted.
    let obj = P::new()
        .op(b'}')
        .mark()
        .s("f")
        .tensor("1", 6, 0, &[1], &[1])
        .s("l")
        .tensor_on("LongStorage", "1", 3, None, 2, &[1], &[1])
        .op(b'u')
        .stop();
    let data: Vec<u8> = [10i64, 20, -30].iter().flat_map(|v| v.to_le_bytes()).collect();
    let sd = read_torch_checkpoint(&legacy(&obj, &["1"], &[(6, data)]), "t").unwrap();
    assert_eq!(sd.get("l").unwrap().data, vec![-30.0]);
    // A view: elements 2..6 of the root, the tensor at offset 1 of the view.
    let obj = P::new()
        .op(b'}')
        .mark()
        .s("w")
        .tensor_on("FloatStorage", "1", 6, Some(("1v", 2, 4)), 1, &[3], &[1])
        .op(b'u')
        .stop();
    let sd = read_torch_checkpoint(&legacy(&obj, &["1"], &[six()]), "t").unwrap();
    assert_eq!(sd.get("w").unwrap().data, vec![4.0, 5.0, 6.0]);
    // ... and the view bounds the tensor, not the root.
    let obj = P::new()
        .op(b'}')
        .mark()
        .s("w")
        .tensor_on("FloatStorage", "1", 6, Some(("1v", 2, 2)), 1, &[2], &[1])
        .op(b'u')
        .stop();
    expect_err(&legacy(&obj, &["1"], &[six()]), "reaches element 2, but its storage holds 2 float32 elements");
}

#[test]
fn not_a_legacy_file() {
    for bytes in [b"".as_slice(), b"hello world", b"\x80\x02}q\x00.", b"\x80\x02\x8a\x0a\x6c\xfc"] {
        let m = expect_err(bytes, "not a torch zip checkpoint (no zip header) nor a legacy torch.save file");
        assert!(m.contains(&format!("{} bytes", bytes.len())), "{m}");
    }
    expect_err(b"\x80\x02}q\x00.", "its first pickle holds a dict, not the magic number 0x1950a86a20f9469cfc6c");
    expect_err(b"\x80\x02K\x07.", "its first pickle holds the int 7");
    expect_err(b"\x80\x02\x8a\x0a\x6c\xfc", "LONG1");
    assert!(!is_legacy_torch(b"\x80\x02}q\x00.") && !is_legacy_torch(b"") && is_legacy_torch(&MAGIC));
    // The magic number written with protocol 0 (text) is recognised too.
    assert!(is_legacy_torch(b"L119547037146038801333356L\n."));
    // A tar archive (torch < 0.1.10): "ustar" at byte 257.
    let mut tar = vec![0u8; 1024];
    tar[..8].copy_from_slice(b"storages");
    tar[257..263].copy_from_slice(b"ustar\0");
    let m = expect_err(&tar, "a tar archive: the torch.save format of torch < 0.1.10, which is not supported");
    assert!(m.contains("save its state_dict() again"), "{m}");
}

#[test]
fn header_and_record_errors() {
    let obj = one_tensor(0, &[6], &[1]);
    expect_err(&legacy_with_version(1002, &obj, &["1"], &[six()]), "the format version is the int 1002, expected 1001");
    // A truncated header pickle names the pickle and where it starts.
    let f = legacy(&obj, &["1"], &[six()]);
    let m =
        expect_err(&f[..MAGIC.len() + 5], "legacy torch.save file: format version (the pickle from byte offset 15)");
    assert!(m.contains("without a STOP opcode") || m.contains("remain"), "{m}");
    // The key list is not a list of str.
    let mut bad = MAGIC.to_vec();
    bad.extend(P::new().int(1001).stop());
    bad.extend(P::new().op(b'}').stop());
    bad.extend(&obj);
    bad.extend(P::new().op(b'}').stop());
    expect_err(&bad, "storage key list (the pickle from byte offset");
    expect_err(&bad, "holds a dict, expected a list of storage keys");
    // Record counts and lengths.
    let m =
        expect_err(&legacy(&obj, &["1"], &[(5, six().1)]), "holds 5 elements, but the saved object declares 6 float32");
    assert!(m.contains("record #0 (storage \"1\") at byte offset"), "{m}");
    expect_err(&legacy(&obj, &["1"], &[(6, vec![0; 23])]), "needs 24 bytes (6 float32 elements) but only 23 remain");
    expect_err(&legacy(&obj, &["1"], &[]), "the file ends within its 8-byte element count");
    expect_err(&legacy(&obj, &["1"], &[(u64::MAX, vec![])]), "holds 18446744073709551615 elements");
    // The key list and the saved object disagree.
    expect_err(&legacy(&obj, &[], &[]), "storage \"1\" has no data: the storage key list after the saved object");
    expect_err(&legacy(&obj, &["1", "1"], &[six(), six()]), "item #1 lists storage \"1\" a second time");
    // A listed key the saved object does not declare: the records after it cannot be located,
    // which matters only for the tensors that need them.
    let m = expect_err(&legacy(&obj, &["7", "1"], &[six(), six()]), "storage \"1\" has no data: item #0 \"7\"");
    assert!(m.contains("is not a root storage the saved object declares"), "{m}");
    let sd = read_torch_checkpoint(&legacy(&obj, &["1", "7"], &[six(), six()]), "t").unwrap();
    assert_eq!(sd.get("w").unwrap().data.len(), 6);
}

#[test]
fn storage_declaration_errors() {
    let two = |a: P| a.op(b'u').stop();
    // One key, two sizes.
    let obj = two(P::new().op(b'}').mark().s("a").tensor("1", 6, 0, &[1], &[1]).s("b").tensor("1", 7, 0, &[1], &[1]));
    expect_err(
        &legacy(&obj, &["1"], &[six()]),
        "storage \"1\" is declared as 6 float32 elements (24 bytes) and then as 7 float32 elements (28 bytes)",
    );
    // A view outside its root.
    let obj = two(P::new().op(b'}').mark().s("a").tensor_on("FloatStorage", "1", 6, Some(("v", 4, 5)), 0, &[1], &[1]));
    expect_err(
        &legacy(&obj, &["1"], &[six()]),
        "storage view \"v\": elements 4 to 9 of storage \"1\" lie outside its 24 bytes",
    );
    let obj = two(P::new().op(b'}').mark().s("a").tensor_on(
        "FloatStorage",
        "1",
        6,
        Some(("v", i64::MAX, i64::MAX)),
        0,
        &[1],
        &[1],
    ));
    expect_err(&legacy(&obj, &["1"], &[six()]), "lie outside");
    // One view key, two ranges.
    let obj = two(P::new()
        .op(b'}')
        .mark()
        .s("a")
        .tensor_on("FloatStorage", "1", 6, Some(("v", 0, 2)), 0, &[1], &[1])
        .s("b")
        .tensor_on("FloatStorage", "1", 6, Some(("v", 1, 2)), 0, &[1], &[1]));
    expect_err(&legacy(&obj, &["1"], &[six()]), "storage view \"v\" is declared as elements 0+2 of storage \"1\"");
    // A key naming a root and a view, either way round.
    let obj = two(P::new().op(b'}').mark().s("a").tensor_on("FloatStorage", "1", 6, Some(("1", 0, 2)), 0, &[1], &[1]));
    expect_err(&legacy(&obj, &["1"], &[six()]), "key \"1\" names both a storage view and a root storage");
    let obj = two(P::new()
        .op(b'}')
        .mark()
        .s("a")
        .tensor_on("FloatStorage", "1", 6, Some(("2", 0, 2)), 0, &[1], &[1])
        .s("b")
        .tensor("2", 6, 0, &[1], &[1]));
    expect_err(&legacy(&obj, &["1", "2"], &[six(), six()]), "key \"2\" names both a storage view and a root storage");
    // The zip format's 5-field persistent id is not a legacy one.
    let obj = P::new()
        .op(b'}')
        .mark()
        .s("w")
        .global("torch._utils", "_rebuild_tensor_v2")
        .mark()
        .mark()
        .s("storage")
        .global("torch", "FloatStorage")
        .s("1")
        .s("cpu")
        .int(6)
        .op(b't')
        .op(b'Q')
        .int(0)
        .ints(&[1])
        .ints(&[1])
        .op(0x89)
        .op(b'}')
        .op(b't')
        .op(b'R')
        .op(b'u')
        .stop();
    expect_err(&legacy(&obj, &["1"], &[six()]), "has 5 fields, expected 6 in a legacy checkpoint");
    // Malformed view metadata.
    let obj = P::new()
        .op(b'}')
        .mark()
        .s("w")
        .global("torch._utils", "_rebuild_tensor")
        .mark()
        .mark()
        .s("storage")
        .global("torch", "FloatStorage")
        .s("1")
        .s("cpu")
        .int(6)
        .s("not a view")
        .op(b't')
        .op(b'Q')
        .int(0)
        .ints(&[1])
        .ints(&[1])
        .op(b't')
        .op(b'R')
        .op(b'u')
        .stop();
    expect_err(&legacy(&obj, &["1"], &[six()]), "view metadata is a str, expected None or a (key, offset, size) tuple");
}

#[test]
fn memoised_storage_keys_and_ordered_dict_items_stay_cheap() {
    // A 64 KiB storage key, memoised, named by the persistent ids of 100 000 tensors: hashing
    // it once per persistent id would hash 6.5 GB (over a second, and unbounded for larger
    // files); once per key object it takes about 0.1 s.
    let long = "7".repeat(1 << 16);
    let mut p = P::new().s(&long).put(0).op(b'0').s("storage").put(1).op(b'0');
    p = p.global("torch", "FloatStorage").put(2).op(b'0').s("cpu").put(3).op(b'0');
    p = p.global("torch._utils", "_rebuild_tensor").put(4).op(b'0').op(b'}').mark();
    let n = 100_000;
    for i in 0..n {
        p = p.s(&format!("k{i}")).get(4).mark().mark().get(1).get(2).get(0).get(3).op(b'K').op(6).op(b'N');
        p = p.op(b't').op(b'Q').op(b'K').op((i % 6) as u8).op(b')').op(b')').op(b't').op(b'R');
    }
    let obj = p.op(b'u').stop();
    let f = legacy(&obj, &[&long], &[six()]);
    let start = Instant::now();
    let sd = read_torch_checkpoint(&f, "t").unwrap();
    assert_eq!(sd.tensors.len(), n);
    assert_eq!(sd.get("k99999").unwrap().data, vec![4.0]);
    assert!(start.elapsed() < Duration::from_secs(1), "{:?}", start.elapsed());

    // Python 2 OrderedDict(items) copies its items: a memoised list of 1000 pairs passed to
    // 100 000 calls would copy 10^8 of them; the copy budget (one item per input byte) stops it.
    let mut p = P::new().op(b']').put(0).mark();
    for i in 0..1000 {
        p = p.mark().s(&format!("k{i}")).op(b'N').op(b'l');
    }
    p = p.op(b'e').op(b'0').global("collections", "OrderedDict").put(1).op(b'0').op(b']').mark();
    for _ in 0..100_000 {
        p = p.get(1).get(0).op(0x85).op(b'R');
    }
    let obj = p.op(b'e').stop();
    let start = Instant::now();
    expect_err(&legacy(&obj, &[], &[]), "OrderedDict calls copy more than");
    assert!(start.elapsed() < Duration::from_secs(2), "{:?}", start.elapsed());
}

// ---------------------------------------------------------------------------------------------
// Corrupt fixtures: errors, never panics
// ---------------------------------------------------------------------------------------------

#[test]
fn every_truncation_is_an_error() {
    for name in ["storage_views.pth", "old_style.pth", "plain_proto4.pth", "batchnorm.pth"] {
        let bytes = fixture(name);
        assert!(read_torch_checkpoint(&bytes, name).is_ok());
        for cut in 0..bytes.len() {
            let r = read_torch_checkpoint(&bytes[..cut], "cut");
            assert!(r.is_err(), "{name} cut at {cut} of {} loaded", bytes.len());
        }
    }
}

#[test]
fn every_byte_flip_is_handled() {
    // Each byte of two small files, three ways: no panic, and the structural bytes are caught.
    for name in ["storage_views.pth", "old_style.pth"] {
        let orig = fixture(name);
        let (mut errors, mut total) = (0, 0);
        for i in 0..orig.len() {
            for mask in [0x01u8, 0x80, 0xff] {
                let mut b = orig.clone();
                b[i] ^= mask;
                total += 1;
                if let Err(e) = read_torch_checkpoint(&b, "flip") {
                    assert!(e.to_string().len() < 2000, "{e}");
                    errors += 1;
                }
            }
        }
        // Flips inside tensor data load (with other values); structural ones must be caught.
        assert!(errors > total / 4 && errors < total, "{name}: {errors} errors out of {total}");
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 400, ..ProptestConfig::default() })]

    #[test]
    fn mutated_files_never_panic(
        edits in proptest::collection::vec((any::<proptest::sample::Index>(), any::<u8>()), 1..12),
        cut in proptest::option::of(any::<proptest::sample::Index>()),
    ) {
        let mut b = fixture("plain.pth");
        for (i, v) in &edits {
            let at = i.index(b.len());
            b[at] = *v;
        }
        if let Some(c) = cut {
            b.truncate(c.index(b.len()));
        }
        let _ = read_torch_checkpoint(&b, "fuzz");
    }

    #[test]
    fn arbitrary_bytes_after_the_header_never_panic(data in proptest::collection::vec(any::<u8>(), 0..2048)) {
        let mut b = MAGIC.to_vec();
        b.extend(P::new().int(1001).stop());
        b.extend(P::new().op(b'}').stop());
        b.extend(&data);
        let _ = read_torch_checkpoint(&b, "fuzz");
        // And after a valid object pickle: the key list and records.
        let mut b = MAGIC.to_vec();
        b.extend(P::new().int(1001).stop());
        b.extend(P::new().op(b'}').stop());
        b.extend(one_tensor(0, &[6], &[1]));
        b.extend(&data);
        let _ = read_torch_checkpoint(&b, "fuzz");
    }
}
