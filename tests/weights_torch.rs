//! Tests of the safe torch checkpoint reader through its public API (`openglue::io::torch`).
//!
//! Fixtures come from `scripts/make_torch_io_fixtures.py` (torch 2.15, Lightning 2.6.6); the
//! corrupt and hostile inputs are built here, with a small zip writer and a pickle assembler.
//! The unpickler's own tests (Python's pickles, object counts) are unit tests in
//! src/io/torch/pickle.rs.

mod common;
use common::torch::{assert_matches_expected, expect_err, read};

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use openglue::io::torch::{is_zip, read_torch_checkpoint};
use proptest::prelude::*;

fn fixture_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/weights/torch_io")
}

fn checkpoint_fixtures() -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(fixture_dir())
        .expect("fixtures/weights/torch_io exists (run scripts/make_torch_io_fixtures.py)")
        .map(|e| e.unwrap().path())
        .filter(|p| matches!(p.extension().and_then(|e| e.to_str()), Some("pth" | "ckpt")))
        .collect();
    v.sort();
    v
}

// ---------------------------------------------------------------------------------------------
// Generated fixtures
// ---------------------------------------------------------------------------------------------

fn check_against_json(path: &Path) -> usize {
    let bytes = read(path);
    assert!(is_zip(&bytes));
    let name = path.file_name().unwrap().to_string_lossy().to_string();
    let sd = read_torch_checkpoint(&bytes, &name).unwrap_or_else(|e| panic!("{name}: {e}"));
    assert_eq!(sd.source, name);
    assert_matches_expected(&sd, &read(&path.with_extension("json")), &name)
}

#[test]
fn every_fixture_matches_its_expected_values_exactly() {
    let files = checkpoint_fixtures();
    assert!(files.len() >= 9, "expected the generated fixtures, found {files:?}");
    for f in &files {
        let n = check_against_json(f);
        assert!(n > 0, "{}: no tensors", f.display());
    }
}

#[test]
fn plain_state_dict_details() {
    let bytes = read(&fixture_dir().join("plain_default.pth"));
    let sd = read_torch_checkpoint(&bytes, "plain_default.pth").unwrap();
    // Non-tensor entries (nested dicts, ints, strings, lists) are skipped, keys unchanged.
    for skipped in ["nested", "an_int", "a_str", "a_list"] {
        assert!(!sd.contains(skipped), "{skipped} should be skipped");
    }
    assert_eq!(sd.expect("scalar", &[]).unwrap().data, vec![2.75]);
    assert_eq!(sd.expect("empty", &[0, 3]).unwrap().data, Vec::<f64>::new());
    assert_eq!(sd.get("bool").unwrap().data, vec![1.0, 0.0, 1.0, 1.0]);
    assert_eq!(sd.get("u16").unwrap().data, vec![0.0, 1.0, 65535.0, 4000.0]);
    let f16 = &sd.get("f16").unwrap().data;
    assert_eq!(f16[4], 65504.0);
    assert_eq!(f16[5], 2f64.powi(-24)); // 6e-8 rounds to the smallest subnormal
    assert!(f16[1] == 0.0 && f16[1].is_sign_negative());
    assert_eq!(f16[7], f64::INFINITY);
    // Views of one storage.
    let a = &sd.get("shared_a").unwrap().data;
    let b = &sd.get("shared_b").unwrap().data;
    assert_eq!(a.len(), 3);
    assert_eq!(b.len(), 6);
    let t = sd.expect("transposed", &[4, 3]).unwrap();
    let e = sd.expect("expanded", &[2, 3]).unwrap();
    assert_eq!(e.data[..3], e.data[3..]);
    assert_eq!(t.data.len(), 12);
}

#[test]
fn lightning_checkpoints_return_the_state_dict_only() {
    for name in ["lightning_like.ckpt", "lightning_trainer.ckpt"] {
        let bytes = read(&fixture_dir().join(name));
        let sd = read_torch_checkpoint(&bytes, name).unwrap();
        assert!(!sd.tensors.is_empty());
        for k in sd.tensors.keys() {
            assert!(
                !k.starts_with("optimizer") && !k.contains("exp_avg") && !k.starts_with("best"),
                "{name}: {k} is not a model tensor"
            );
        }
    }
    let sd = read_torch_checkpoint(&read(&fixture_dir().join("lightning_like.ckpt")), "x").unwrap();
    assert!(sd.tensors.keys().all(|k| k.starts_with("superglue.")), "prefix kept: {:?}", sd.tensors.keys());
    let sd = read_torch_checkpoint(&read(&fixture_dir().join("lightning_trainer.ckpt")), "x").unwrap();
    assert_eq!(sd.expect("bin_score", &[]).unwrap().data, vec![1.0]);
    sd.expect("net.0.weight", &[4, 3]).unwrap();
}

/// Trainer-written checkpoints of the real matcher, made elsewhere in the project, if present.
#[test]
fn project_checkpoints_read_without_error() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/weights");
    let Ok(rd) = std::fs::read_dir(&dir) else {
        return;
    };
    for p in rd.map(|e| e.unwrap().path()) {
        if matches!(p.extension().and_then(|e| e.to_str()), Some("ckpt" | "pth")) {
            let bytes = read(&p);
            let sd = read_torch_checkpoint(&bytes, &p.display().to_string()).unwrap_or_else(|e| panic!("{e}"));
            assert!(!sd.tensors.is_empty(), "{}: no tensors", p.display());
        }
    }
}

/// `fixtures/weights/lightning_expected.safetensors` is the matcher checkpoint's state dict
/// without the `superglue.` prefix (scripts/make_matcher_fixtures.py); `state_dict.pth` holds
/// the same tensors. Both are committed fixtures, so a missing file fails the test.
#[test]
fn project_checkpoint_matches_its_safetensors_export() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/weights");
    let (ckpt, st) = (dir.join("lightning.ckpt"), dir.join("lightning_expected.safetensors"));
    let st_bytes = read(&st);
    let expected = safetensors::SafeTensors::deserialize(&st_bytes).unwrap();
    let sources = vec![("superglue.", read(&ckpt)), ("", read(&dir.join("state_dict.pth")))];
    for (prefix, bytes) in sources {
        let sd = read_torch_checkpoint(&bytes, "project").unwrap();
        assert_eq!(sd.tensors.len(), expected.len());
        for (name, view) in expected.tensors() {
            let t = sd.expect(&format!("{prefix}{name}"), view.shape()).unwrap();
            let want: Vec<f64> = match view.dtype() {
                safetensors::Dtype::F32 => {
                    view.data().chunks_exact(4).map(|c| f32::from_le_bytes(c.try_into().unwrap()) as f64).collect()
                }
                safetensors::Dtype::I64 => {
                    view.data().chunks_exact(8).map(|c| i64::from_le_bytes(c.try_into().unwrap()) as f64).collect()
                }
                safetensors::Dtype::F64 => {
                    view.data().chunks_exact(8).map(|c| f64::from_le_bytes(c.try_into().unwrap())).collect()
                }
                other => panic!("{name}: unexpected dtype {other:?}"),
            };
            assert_eq!(t.data.len(), want.len(), "{name}");
            for (i, (a, b)) in t.data.iter().zip(&want).enumerate() {
                assert!(a.to_bits() == b.to_bits() || (a.is_nan() && b.is_nan()), "{prefix}{name}[{i}]: {a} vs {b}");
            }
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Builders for hand-made archives and pickles
// ---------------------------------------------------------------------------------------------

/// A STORED zip (no CRCs: the reader does not check them). With `zip64`, every central entry
/// uses the zip64 extra field and the archive ends with zip64 records.
fn build_zip(entries: &[(&str, &[u8])], zip64: bool) -> Vec<u8> {
    let mut out = Vec::new();
    let mut central = Vec::new();
    for (name, data) in entries {
        let offset = out.len() as u64;
        out.extend(0x0403_4b50u32.to_le_bytes());
        out.extend([20, 0, 0, 0, 0, 0, 0, 0, 0, 0]); // version, flags, method, time, date
        out.extend(0u32.to_le_bytes()); // crc
        out.extend((data.len() as u32).to_le_bytes());
        out.extend((data.len() as u32).to_le_bytes());
        out.extend((name.len() as u16).to_le_bytes());
        out.extend(0u16.to_le_bytes());
        out.extend(name.as_bytes());
        out.extend(*data);

        central.extend(0x0201_4b50u32.to_le_bytes());
        central.extend([45, 0, 45, 0, 0, 0, 0, 0, 0, 0, 0, 0]); // made by, needed, flags, method, time, date
        central.extend(0u32.to_le_bytes());
        let (c32, o32) = if zip64 { (u32::MAX, u32::MAX) } else { (data.len() as u32, offset as u32) };
        central.extend(c32.to_le_bytes());
        central.extend(c32.to_le_bytes());
        central.extend((name.len() as u16).to_le_bytes());
        central.extend((if zip64 { 28u16 } else { 0 }).to_le_bytes());
        central.extend([0u8; 10]); // comment length, disk, internal and external attributes
        central.extend(o32.to_le_bytes());
        central.extend(name.as_bytes());
        if zip64 {
            central.extend(1u16.to_le_bytes());
            central.extend(24u16.to_le_bytes());
            central.extend((data.len() as u64).to_le_bytes());
            central.extend((data.len() as u64).to_le_bytes());
            central.extend(offset.to_le_bytes());
        }
    }
    let cd_offset = out.len() as u64;
    out.extend(&central);
    let n = entries.len() as u64;
    if zip64 {
        let rec = out.len() as u64;
        out.extend(0x0606_4b50u32.to_le_bytes());
        out.extend(44u64.to_le_bytes());
        out.extend([45, 0, 45, 0]);
        out.extend([0u8; 8]); // disks
        out.extend(n.to_le_bytes());
        out.extend(n.to_le_bytes());
        out.extend((central.len() as u64).to_le_bytes());
        out.extend(cd_offset.to_le_bytes());
        out.extend(0x0706_4b50u32.to_le_bytes());
        out.extend(0u32.to_le_bytes());
        out.extend(rec.to_le_bytes());
        out.extend(1u32.to_le_bytes());
    }
    out.extend(0x0605_4b50u32.to_le_bytes());
    out.extend([0, 0, 0, 0]);
    let (n16, s32, o32) =
        if zip64 { (u16::MAX, u32::MAX, u32::MAX) } else { (n as u16, central.len() as u32, cd_offset as u32) };
    out.extend(n16.to_le_bytes());
    out.extend(n16.to_le_bytes());
    out.extend(s32.to_le_bytes());
    out.extend(o32.to_le_bytes());
    out.extend(0u16.to_le_bytes());
    out
}

/// A pickle assembler for hand-made (and hostile) pickles.
#[derive(Default)]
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
        if let Ok(v32) = i32::try_from(v) {
            let mut p = self.op(b'J');
            p.0.extend(v32.to_le_bytes());
            p
        } else {
            let mut p = self.op(0x8a).op(8);
            p.0.extend(v.to_le_bytes());
            p
        }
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
    /// `torch._utils._rebuild_tensor_v2(storage(key, FloatStorage, numel), offset, size, stride, False, {})`
    fn tensor(self, key: &str, numel: i64, offset: i64, size: &[i64], stride: &[i64]) -> P {
        self.tensor_typed("FloatStorage", key, numel, offset, size, stride)
    }
    fn tensor_typed(self, st: &str, key: &str, numel: i64, offset: i64, size: &[i64], stride: &[i64]) -> P {
        self.global("torch._utils", "_rebuild_tensor_v2")
            .mark()
            .mark()
            .s("storage")
            .global("torch", st)
            .s(key)
            .s("cpu")
            .int(numel)
            .op(b't')
            .op(b'Q')
            .int(offset)
            .ints(size)
            .ints(stride)
            .op(0x89)
            .op(b'}')
            .op(b't')
            .op(b'R')
    }
    fn stop(self) -> Vec<u8> {
        self.op(b'.').0
    }
}

fn checkpoint(pkl: &[u8], storages: &[(&str, Vec<u8>)]) -> Vec<u8> {
    checkpoint_with("archive", pkl, storages, false)
}

fn checkpoint_with(prefix: &str, pkl: &[u8], storages: &[(&str, Vec<u8>)], zip64: bool) -> Vec<u8> {
    let names: Vec<String> = storages.iter().map(|(k, _)| format!("{prefix}/data/{k}")).collect();
    let pkl_name = format!("{prefix}/data.pkl");
    let bo_name = format!("{prefix}/byteorder");
    let mut entries: Vec<(&str, &[u8])> = vec![(&pkl_name, pkl), (&bo_name, b"little")];
    for (n, (_, d)) in names.iter().zip(storages) {
        entries.push((n, d));
    }
    build_zip(&entries, zip64)
}

fn f32_bytes(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

/// `{"w": tensor}` over a 6-element float storage.
fn simple(size: &[i64], stride: &[i64], offset: i64, numel: i64, stored: usize) -> Vec<u8> {
    let pkl = P::new().op(b'}').mark().s("w").tensor("0", numel, offset, size, stride).op(b'u').stop();
    let data = f32_bytes(&[1.0, 2.0, 3.0, 4.0, 5.0, 6.0]);
    checkpoint(&pkl, &[("0", data[..stored.min(24)].to_vec())])
}

// ---------------------------------------------------------------------------------------------
// Hand-made archives: supported variations
// ---------------------------------------------------------------------------------------------

#[test]
fn hand_made_views_and_zip64() {
    let sd = read_torch_checkpoint(&simple(&[2, 3], &[3, 1], 0, 6, 24), "t").unwrap();
    assert_eq!(sd.get("w").unwrap().data, vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0]);
    let sd = read_torch_checkpoint(&simple(&[3, 2], &[1, 3], 0, 6, 24), "t").unwrap();
    assert_eq!(sd.get("w").unwrap().data, vec![1.0, 4.0, 2.0, 5.0, 3.0, 6.0]);
    let sd = read_torch_checkpoint(&simple(&[2], &[2], 1, 6, 24), "t").unwrap();
    assert_eq!(sd.get("w").unwrap().data, vec![2.0, 4.0]);
    let sd = read_torch_checkpoint(&simple(&[], &[], 5, 6, 24), "t").unwrap();
    assert_eq!(sd.get("w").unwrap().shape, Vec::<usize>::new());
    assert_eq!(sd.get("w").unwrap().data, vec![6.0]);
    // Zero-size dims need no data, even past the end of the storage.
    let sd = read_torch_checkpoint(&simple(&[0, 9], &[9, 1], 100, 6, 24), "t").unwrap();
    assert_eq!(sd.get("w").unwrap().shape, vec![0, 9]);

    // zip64 extra fields and end records, and an arbitrary folder name.
    let pkl = P::new().op(b'}').mark().s("w").tensor("k", 6, 0, &[6], &[1]).op(b'u').stop();
    let z = checkpoint_with("some_model", &pkl, &[("k", f32_bytes(&[1.0, 2.0, 3.0, 4.0, 5.0, 6.0]))], true);
    let sd = read_torch_checkpoint(&z, "t").unwrap();
    assert_eq!(sd.get("w").unwrap().data, vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0]);

    // Lightning shape: the "state_dict" entry wins; invalid tensors elsewhere are harmless.
    let pkl = P::new()
        .op(b'}')
        .mark()
        .s("optimizer_states")
        .global("torch._utils", "_rebuild_qtensor")
        .op(b')')
        .op(b'R')
        .s("state_dict")
        .op(b'}')
        .mark()
        .s("a.b")
        .tensor("0", 6, 0, &[2], &[1])
        .op(b'u')
        .op(b'u')
        .stop();
    let sd = read_torch_checkpoint(&checkpoint(&pkl, &[("0", f32_bytes(&[7.0; 6]))]), "t").unwrap();
    assert_eq!(sd.get("a.b").unwrap().data, vec![7.0, 7.0]);
    assert_eq!(sd.tensors.len(), 1);
}

#[test]
fn memoised_dict_is_seen_filled() {
    // EMPTY_DICT, BINPUT 0, SETITEMS, then the top-level refers to it by BINGET.
    let pkl = P::new()
        .op(b'}')
        .put(0)
        .mark()
        .s("w")
        .tensor("0", 6, 0, &[1], &[1])
        .op(b'u')
        .op(b'0')
        .op(b'}')
        .s("state_dict")
        .get(0)
        .op(b's')
        .stop();
    let sd = read_torch_checkpoint(&checkpoint(&pkl, &[("0", f32_bytes(&[3.5; 6]))]), "t").unwrap();
    assert_eq!(sd.get("w").unwrap().data, vec![3.5]);
}

#[test]
fn the_state_dict_entry_is_state_dict_or_else_model_state_dict() {
    let data = || vec![("0", f32_bytes(&[1.0, 2.0, 3.0, 4.0, 5.0, 6.0]))];
    let inner =
        |p: P, name: &str, offset: i64| p.s(name).op(b'}').mark().s("w").tensor("0", 6, offset, &[1], &[1]).op(b'u');
    // pytorch-superpoint: {'n_iter', 'model_state_dict', 'optimizer_state_dict'}.
    let p = inner(P::new().op(b'}').mark().s("n_iter").int(3), "model_state_dict", 1);
    let pkl = inner(p, "optimizer_state_dict", 2).op(b'u').stop();
    let sd = read_torch_checkpoint(&checkpoint(&pkl, &data()), "t").unwrap();
    assert_eq!(sd.get("w").unwrap().data, vec![2.0]);
    // Both: 'state_dict' wins, wherever it is.
    let p = inner(P::new().op(b'}').mark(), "model_state_dict", 1);
    let pkl = inner(p, "state_dict", 4).op(b'u').stop();
    let sd = read_torch_checkpoint(&checkpoint(&pkl, &data()), "t").unwrap();
    assert_eq!(sd.get("w").unwrap().data, vec![5.0]);
    // A tensor named 'model_state_dict' in a plain state dict is just a tensor.
    let pkl = P::new().op(b'}').mark().s("model_state_dict").tensor("0", 6, 0, &[1], &[1]).op(b'u').stop();
    let sd = read_torch_checkpoint(&checkpoint(&pkl, &data()), "t").unwrap();
    assert_eq!(sd.get("model_state_dict").unwrap().data, vec![1.0]);
}

#[test]
fn duplicate_keys_last_wins() {
    let pkl = P::new()
        .op(b'}')
        .mark()
        .s("w")
        .tensor("0", 6, 0, &[1], &[1])
        .s("w")
        .tensor("0", 6, 1, &[1], &[1])
        .op(b'u')
        .stop();
    let data = f32_bytes(&[1.0, 2.0, 3.0, 4.0, 5.0, 6.0]);
    let sd = read_torch_checkpoint(&checkpoint(&pkl, &[("0", data)]), "t").unwrap();
    assert_eq!(sd.get("w").unwrap().data, vec![2.0]);
}

// ---------------------------------------------------------------------------------------------
// Bad input: errors, never panics
// ---------------------------------------------------------------------------------------------

#[test]
fn not_a_checkpoint() {
    expect_err(b"", "not a torch zip checkpoint");
    expect_err(b"hello world", "not a torch zip checkpoint");
    // Legacy (torch < 1.6) files start with a pickled magic number.
    expect_err(&[0x80, 0x02, 0x8a, 0x0a, 0x6c, 0xfc, 0x9c, 0x46], "legacy");
    expect_err(b"PK\x03\x04 only a header", "end-of-central-directory");
    expect_err(&build_zip(&[("a/b.txt", b"x")], false), "no '<folder>/data.pkl'");
    let two = build_zip(&[("a/data.pkl", b"N."), ("b/data.pkl", b"N.")], false);
    expect_err(&two, "2 top-level data.pkl");
    expect_err(&checkpoint(b"\x80\x02N.", &[]), "the saved object is a None, expected a dict");
    let bo = build_zip(&[("a/data.pkl", b"}."), ("a/byteorder", b"middle")], false);
    expect_err(&bo, "byte order must be 'little' or 'big'");
    assert!(!is_zip(b"") && !is_zip(b"PK") && is_zip(b"PK\x03\x04"));
}

#[test]
fn deflated_entry_is_rejected_by_name() {
    let mut bytes = read(&fixture_dir().join("plain_default.pth"));
    // Patch the method field of data.pkl's central directory entry.
    let needle = b"plain_default/data.pkl";
    let cd = (0..bytes.len() - 4)
        .find(|&i| {
            bytes[i..i + 4] == [0x50, 0x4b, 0x01, 0x02] && bytes.get(i + 46..).is_some_and(|r| r.starts_with(needle))
        })
        .unwrap();
    bytes[cd + 10] = 8;
    let m = expect_err(&bytes, "zip entry \"plain_default/data.pkl\" is compressed (deflate)");
    assert!(m.contains("STORED"));
}

#[test]
fn truncated_files_are_errors() {
    for path in checkpoint_fixtures() {
        let bytes = read(&path);
        let step = if bytes.len() < 9000 { 1 } else { 7 };
        for cut in (0..bytes.len()).step_by(step) {
            let r = read_torch_checkpoint(&bytes[..cut], "cut");
            assert!(r.is_err(), "{} cut at {cut} of {} loaded", path.display(), bytes.len());
        }
    }
}

#[test]
fn byte_flips_never_panic() {
    let mut seed = 0x9E37_79B9_7F4A_7C15u64;
    let mut next = move || {
        seed ^= seed << 13;
        seed ^= seed >> 7;
        seed ^= seed << 17;
        seed
    };
    let mut errors = 0;
    let mut total = 0;
    for path in checkpoint_fixtures() {
        let orig = read(&path);
        for _ in 0..400 {
            let mut b = orig.clone();
            for _ in 0..1 + next() % 4 {
                let i = (next() % b.len() as u64) as usize;
                b[i] ^= 1 << (next() % 8);
            }
            total += 1;
            if read_torch_checkpoint(&b, "flip").is_err() {
                errors += 1;
            }
        }
    }
    // Flips inside tensor data load (with other values); structural ones must be caught.
    assert!(errors > 0 && errors < total, "{errors} errors out of {total}");
}

#[test]
fn storage_problems() {
    // The zip entry is shorter than the storage's declared size.
    let m = expect_err(&simple(&[6], &[1], 0, 6, 10), "expected 24 bytes of storage");
    assert!(m.contains("zip entry \"archive/data/0\"") && m.contains("found 10"), "{m}");
    // The view reaches past the storage.
    expect_err(&simple(&[7], &[1], 0, 6, 24), "reaches element 6, but its storage holds 6");
    expect_err(&simple(&[2, 3], &[4, 1], 0, 6, 24), "reaches element 6");
    expect_err(&simple(&[1], &[1], 6, 6, 24), "reaches element 6");
    // Missing storage entry.
    let pkl = P::new().op(b'}').mark().s("w").tensor("9", 1, 0, &[1], &[1]).op(b'u').stop();
    expect_err(&checkpoint(&pkl, &[]), "zip entry \"archive/data/9\" for storage \"9\" is missing");
    // Negative sizes, strides, offsets and numel are rejected.
    expect_err(&simple(&[-1], &[1], 0, 6, 24), "size[0] is -1");
    expect_err(&simple(&[2], &[-1], 0, 6, 24), "stride[0] is -1");
    expect_err(&simple(&[2], &[1], -3, 6, 24), "storage offset is -3");
    expect_err(&simple(&[2], &[1], 0, -6, 24), "numel is -6");
    expect_err(&simple(&[2, 3], &[1], 0, 6, 24), "size has 2 dimensions but stride has 1");
    // Unknown storage class.
    let pkl =
        P::new().op(b'}').mark().s("w").tensor_typed("ComplexFloatStorage", "0", 1, 0, &[1], &[1]).op(b'u').stop();
    expect_err(&checkpoint(&pkl, &[("0", vec![0; 8])]), "unsupported storage type torch.ComplexFloatStorage");
}

#[test]
fn absurd_sizes() {
    // Product overflows 64 bits.
    expect_err(&simple(&[1 << 40, 1 << 40], &[0, 0], 0, 6, 24), "more elements than fit in 64 bits");
    // Fits in 64 bits, but stride 0 would inflate a tiny file into terabytes.
    expect_err(&simple(&[1 << 40], &[0], 0, 6, 24), "exceeds what a");
    // Huge numel declared for the storage.
    expect_err(&simple(&[1], &[1], 0, i64::MAX, 24), "overflows a 64-bit byte count");
    expect_err(&simple(&[1], &[1], 0, 1 << 40, 24), "expected 4398046511104 bytes of storage");
    // Too many dimensions.
    let dims = vec![1i64; 65];
    expect_err(&simple(&dims, &dims, 0, 6, 24), "65 dimensions");
    // Strides whose extent overflows.
    expect_err(&simple(&[4, 2], &[i64::MAX, 1], 0, 6, 24), "strides [9223372036854775807, 1] overflow 64 bits");
}

#[test]
fn pickle_errors_say_which_opcode_and_where() {
    let m = expect_err(&checkpoint(b"\x80\x02}\xff.", &[]), "pickle opcode 0xff (unknown opcode) at byte offset 3");
    assert!(m.starts_with("zip entry \"archive/data.pkl\": "), "{m}");
    expect_err(&checkpoint(b"\x80\x02}", &[]), "without a STOP opcode");
    expect_err(&checkpoint(b"\x80\x06}.", &[]), "unsupported pickle protocol 6");
    expect_err(&checkpoint(b"\x80\x05\x97.", &[]), "out-of-band buffers");
    expect_err(&checkpoint(b"\x80\x02h\x05.", &[]), "memo entry 5 is not defined");
    expect_err(&checkpoint(b"\x80\x02X\xff\xff\xff\x7f.", &[]), "needs 2147483647 bytes but only 1 remain");
    expect_err(&checkpoint(b"\x80\x04\x8d\xff\xff\xff\xff\xff\xff\xff\xff.", &[]), "bytes but only 1 remain");
    expect_err(&checkpoint(b"\x80\x02T\xff\xff\xff\xff.", &[]), "negative length");
    expect_err(&checkpoint(b"\x80\x02a.", &[]), "stack is empty");
    expect_err(&checkpoint(b"\x80\x02(u.", &[]), "stack");
    expect_err(&checkpoint(b"\x80\x02}(Nu.", &[]), "odd number of items");
    expect_err(&checkpoint(b"\x80\x02NNa.", &[]), "append target is a None");
    expect_err(&checkpoint(b"\x80\x02Kx\x8c\x01a\x93.", &[]), "module and name must be str");
    expect_err(&checkpoint(b"cmod\nname", &[]), "not terminated by a newline");
    expect_err(&checkpoint(b"X\x02\x00\x00\x00\xff\xfe.", &[]), "not valid UTF-8");
    expect_err(&checkpoint(b"}(X\x01\x00\x00\x00aPstr\nu.", &[]), "PERSID");
}

#[test]
fn unsupported_tensors_in_the_state_dict_are_errors() {
    let pkl =
        P::new().op(b'}').mark().s("q").global("torch._utils", "_rebuild_qtensor").op(b')').op(b'R').op(b'u').stop();
    expect_err(
        &checkpoint(&pkl, &[]),
        "state dict entry \"q\": torch._utils._rebuild_qtensor: unsupported tensor rebuild",
    );
    let pkl = P::new()
        .op(b'}')
        .mark()
        .s("t")
        .global("torch._utils", "_rebuild_tensor_v2")
        .ints(&[1, 2])
        .op(b'R')
        .op(b'u')
        .stop();
    expect_err(&checkpoint(&pkl, &[]), "2 arguments, expected 6 or 7");
    let pkl = P::new()
        .op(b'}')
        .mark()
        .s("t")
        .global("torch._utils", "_rebuild_parameter")
        .mark()
        .s("not a tensor")
        .op(0x88)
        .op(b'}')
        .op(b't')
        .op(b'R')
        .op(b'u')
        .stop();
    expect_err(&checkpoint(&pkl, &[]), "data argument is a str, expected a tensor");
    // A non-string key on a tensor.
    let pkl = P::new().op(b'}').mark().int(3).tensor("0", 6, 0, &[1], &[1]).op(b'u').stop();
    expect_err(&checkpoint(&pkl, &[("0", vec![0; 24])]), "under an int key");
}

#[test]
fn deeply_nested_pickles() {
    // Nested MARKs beyond the cap: an error.
    let mut p = P::new().op(b'}');
    for _ in 0..100_000 {
        p = p.mark();
    }
    expect_err(&checkpoint(&p.stop(), &[]), "nested MARKs");
    // A million nested lists as a non-tensor state dict value: parsed without recursion
    // (no native stack overflow), skipped.
    let mut p = P::new().op(b'}').s("deep");
    for _ in 0..1_000_000 {
        p = p.op(b']');
    }
    for _ in 1..1_000_000 {
        p = p.op(b'a');
    }
    let pkl = p.op(b's').s("w").tensor("0", 6, 0, &[1], &[1]).op(b's').stop();
    let sd = read_torch_checkpoint(&checkpoint(&pkl, &[("0", vec![0; 24])]), "t").unwrap();
    assert_eq!(sd.tensors.len(), 1);
    // A self-referencing list: the unit test pickle::tests::self_referencing_list.
}

#[test]
fn memo_reference_bombs() {
    // Billion laughs: level k is a list holding level k-1 ten times, 9 levels deep (10^9
    // leaves if expanded). Memo references cost one index each, so this parses in
    // microseconds with an arena the size of the input (arena size and unpickling time: the
    // unit test pickle::tests::memo_reference_bombs, within 1 s; reading it here, within 1 s).
    let mut p = P::new().op(b']').put(0).mark();
    for _ in 0..10 {
        p = p.s("lol");
    }
    p = p.op(b'e');
    for level in 1..10u8 {
        p = p.op(b']').put(level).mark();
        for _ in 0..10 {
            p = p.get(level - 1);
        }
        p = p.op(b'e');
    }
    let bomb = p.op(b'0').op(b'}').s("laughs").get(9).op(b's').stop();
    let start = Instant::now();
    let sd = read_torch_checkpoint(&checkpoint(&bomb, &[]), "t").unwrap();
    assert!(sd.tensors.is_empty());
    assert!(start.elapsed() < Duration::from_secs(1));

    // One memoised 1M-element tensor under 100 000 keys would materialise 10^11 f64s:
    // the expansion budget stops it.
    let mut p = P::new().op(b'}').mark().s("k0").tensor("0", 1 << 20, 0, &[1 << 20], &[1]).put(1);
    for i in 1..100_000 {
        p = p.s(&format!("k{i}")).get(1);
    }
    let pkl = p.op(b'u').stop();
    let storage = vec![0u8; 4 << 20];
    let start = Instant::now();
    expect_err(&checkpoint(&pkl, &[("0", storage)]), "exceeds what a");
    assert!(start.elapsed() < Duration::from_secs(5));
    // A multi-megabyte global name referenced by a million REDUCEs: the unit test
    // pickle::tests::memo_reference_bombs.

    // A 60 000-byte storage key, memoised, named by the persistent ids of 100 000 tensors:
    // building and hashing its zip entry name once per persistent id copies and hashes 6 GB
    // (about 1.5 s on the development machine, and unbounded for larger files); once per key
    // object it takes about 0.1 s.
    let long = "7".repeat(60_000);
    let mut p = P::new().s(&long).put(0).op(b'0').s("storage").put(1).op(b'0');
    p = p.global("torch", "FloatStorage").put(2).op(b'0').s("cpu").put(3).op(b'0');
    p = p.global("torch._utils", "_rebuild_tensor").put(4).op(b'0').op(b'}').mark();
    let n = 100_000;
    for i in 0..n {
        p = p.s(&format!("k{i}")).get(4).mark().mark().get(1).get(2).get(0).get(3).op(b'K').op(6);
        p = p.op(b't').op(b'Q').op(b'K').op((i % 6) as u8).op(b')').op(b')').op(b't').op(b'R');
    }
    let pkl = p.op(b'u').stop();
    let z = checkpoint(&pkl, &[(&long, f32_bytes(&[1.0, 2.0, 3.0, 4.0, 5.0, 6.0]))]);
    let start = Instant::now();
    let sd = read_torch_checkpoint(&z, "t").unwrap();
    assert_eq!(sd.tensors.len(), n);
    assert_eq!(sd.get("k99999").unwrap().data, vec![4.0]);
    assert!(start.elapsed() < Duration::from_secs(1), "{:?}", start.elapsed());
}

// ---------------------------------------------------------------------------------------------
// Property tests: arbitrary bytes and mutations never panic
// ---------------------------------------------------------------------------------------------

fn small_valid() -> Vec<u8> {
    read(&fixture_dir().join("plain_proto4.pth"))
}

/// data.pkl of the Lightning-like checkpoint (dicts, OmegaConf objects, optimizer state). torch
/// writes it first, followed by a data descriptor.
fn valid_pickle() -> Vec<u8> {
    let bytes = read(&fixture_dir().join("lightning_like.ckpt"));
    let name_len = u16::from_le_bytes([bytes[26], bytes[27]]) as usize;
    let extra_len = u16::from_le_bytes([bytes[28], bytes[29]]) as usize;
    let start = 30 + name_len + extra_len;
    let end = start + bytes[start..].windows(4).position(|w| w == b"PK\x07\x08").unwrap();
    let pkl = bytes[start..end].to_vec();
    assert_eq!(pkl.last(), Some(&b'.'));
    pkl
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 400, ..ProptestConfig::default() })]

    #[test]
    fn arbitrary_bytes_never_panic(data in proptest::collection::vec(any::<u8>(), 0..2048)) {
        // The unpickler alone: pickle::tests::arbitrary_bytes_never_panic.
        let _ = read_torch_checkpoint(&data, "fuzz");
        let mut z = b"PK\x03\x04".to_vec();
        z.extend(&data);
        let _ = read_torch_checkpoint(&z, "fuzz");
    }

    #[test]
    fn arbitrary_pickles_in_a_valid_archive_never_panic(data in proptest::collection::vec(any::<u8>(), 0..1024)) {
        let mut pkl = vec![0x80, 0x02, b'}'];
        pkl.extend(&data);
        let _ = read_torch_checkpoint(&checkpoint(&pkl, &[("0", vec![0; 64])]), "fuzz");
    }

    #[test]
    fn mutated_files_never_panic(
        edits in proptest::collection::vec((any::<proptest::sample::Index>(), any::<u8>()), 1..12),
        cut in proptest::option::of(any::<proptest::sample::Index>()),
    ) {
        let mut b = small_valid();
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
    fn mutated_pickles_never_panic(
        edits in proptest::collection::vec((any::<proptest::sample::Index>(), any::<u8>()), 1..8),
    ) {
        let mut pkl = valid_pickle();
        for (i, v) in &edits {
            let at = i.index(pkl.len());
            pkl[at] = *v;
        }
        // The unpickler alone: pickle::tests::mutated_pickles_never_panic.
        let _ = read_torch_checkpoint(&checkpoint(&pkl, &[("0", vec![0; 64])]), "fuzz");
    }
}
