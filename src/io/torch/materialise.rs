//! From an unpickled checkpoint to a [`StateDict`]: choosing the state dict inside the saved
//! object, and turning its tensor descriptions into `f64` tensors. Shared by both `torch.save`
//! formats, which differ only in where the storage bytes are ([`StorageBytes`]).

use std::collections::HashMap;

use crate::core::error::{quoted_name, Error, Result};
use crate::core::tensor::{StateDict, Tensor};
use crate::io::safetensors::f16_to_f64;

use super::pickle::{DType, ObjId, Object, Pickle, Storage, TensorMeta};

/// The top-level entries of a checkpoint dict that hold the model's state dict, in the order
/// they are tried: PyTorch Lightning, kornia and HardNet write `state_dict`; pytorch-superpoint
/// writes `model_state_dict` (next to `optimizer_state_dict`).
pub(crate) const STATE_DICT_ENTRIES: [&str; 2] = ["state_dict", "model_state_dict"];

/// Where a checkpoint format keeps the bytes of its storages.
pub(crate) trait StorageBytes<'a> {
    /// The bytes of storage `s` (the object `id` of `p`), holding at least `s.numel` elements
    /// of `s.dtype`. `entry` names the state-dict entry that needs them, for errors.
    fn bytes(&mut self, p: &Pickle, id: ObjId, s: &Storage, entry: &str) -> Result<&'a [u8]>;
}

/// Reads the state dict of the checkpoint whose saved object is `p`'s root.
///
/// The root must be a dict. Its first [`STATE_DICT_ENTRIES`] entry whose value is a dict is the
/// state dict; without one the root itself is (a plain state dict could hold a tensor named
/// `state_dict`, hence the check that the value is a dict). Tensor entries are materialised
/// with their keys unchanged; other entries are skipped. Storage elements are little-endian
/// unless `big_endian`. `input_len` is the checkpoint's length, which bounds the number of
/// elements materialised; `context` is the pickle's place in the file, for errors.
pub(crate) fn read_state_dict<'a>(
    p: &Pickle,
    storages: &mut dyn StorageBytes<'a>,
    big_endian: bool,
    input_len: usize,
    source: &str,
    context: &str,
) -> Result<StateDict> {
    let err = |m: String| Error::format(source, m);
    let root = p.get(p.root());
    let Object::Dict(top) = root else {
        let hint = match root {
            Object::Opaque { .. } => {
                "; a whole pickled object such as an nn.Module cannot be read, save its state_dict()"
            }
            _ => "",
        };
        return Err(err(format!(
            "{context}: the saved object is {}, expected a dict (a state dict, or a checkpoint dict with a \
             'state_dict' or 'model_state_dict' entry){hint}",
            root.a_kind()
        )));
    };
    let entries = STATE_DICT_ENTRIES
        .iter()
        .find_map(|name| match last_value(p, top, name).map(|v| p.get(v)) {
            Some(Object::Dict(inner)) => Some(inner),
            _ => None,
        })
        .unwrap_or(top);

    // Keep the last entry per key object (Python dict semantics for duplicates) before copying
    // any key, so that one memoised key repeated a million times is copied once.
    let mut last: HashMap<ObjId, usize> = HashMap::new();
    for (i, (k, _)) in entries.iter().enumerate() {
        last.insert(*k, i);
    }
    let mut reader = Materialiser {
        p,
        storages,
        big_endian,
        source,
        cache: HashMap::new(),
        budget: input_len.saturating_mul(4).saturating_add(1 << 20),
        input_len,
    };
    let mut out = StateDict::new(source);
    for (i, &(k, v)) in entries.iter().enumerate() {
        if last.get(&k) != Some(&i) {
            continue;
        }
        let value = p.get(v);
        if !matches!(value, Object::Tensor(_) | Object::Invalid(_)) {
            // A later non-tensor value replaces an earlier tensor under an equal key.
            if let Some(key) = p.as_str(k) {
                out.tensors.remove(key);
            }
            continue;
        }
        let Some(key) = p.as_str(k) else {
            return Err(err(format!(
                "{context}: state dict entry #{i} holds a tensor under {} key, expected a str",
                p.get(k).a_kind()
            )));
        };
        let tensor = match value {
            Object::Tensor(meta) => reader.tensor(key, meta)?,
            Object::Invalid(why) => {
                return Err(err(format!("{context}: state dict entry {}: {why}", quoted_name(key))));
            }
            _ => continue,
        };
        out.tensors.insert(key.to_string(), tensor);
    }
    Ok(out)
}

/// The value of the last `key` entry of a dict's entries.
fn last_value(p: &Pickle, entries: &[(ObjId, ObjId)], key: &str) -> Option<ObjId> {
    entries.iter().rev().find(|(k, _)| p.as_str(*k) == Some(key)).map(|&(_, v)| v)
}

struct Materialiser<'p, 'a> {
    p: &'p Pickle,
    storages: &'p mut dyn StorageBytes<'a>,
    big_endian: bool,
    source: &'p str,
    /// Storage bytes by storage object, so that each storage is looked up and checked once.
    cache: HashMap<ObjId, &'a [u8]>,
    /// Elements (plus dimensions) that may still be materialised.
    budget: usize,
    input_len: usize,
}

impl<'p, 'a> Materialiser<'p, 'a> {
    fn err(&self, m: String) -> Error {
        Error::format(self.source, m)
    }

    fn storage_bytes(&mut self, id: ObjId, key: &str) -> Result<&'a [u8]> {
        if let Some(&b) = self.cache.get(&id) {
            return Ok(b);
        }
        let Object::Storage(s) = self.p.get(id) else {
            return Err(self.err(format!("state dict entry {}: its storage is not a storage", quoted_name(key))));
        };
        let data = self.storages.bytes(self.p, id, s, key)?;
        self.cache.insert(id, data);
        Ok(data)
    }

    fn tensor(&mut self, key: &str, meta: &TensorMeta) -> Result<Tensor> {
        let p = self.p;
        let what = format!("state dict entry {}", quoted_name(key));
        // TensorMeta guarantees tuples of non-negative ints of equal length.
        let (Some(size), Some(stride)) = (p.int_tuple(meta.size), p.int_tuple(meta.stride)) else {
            return Err(self.err(format!("{what}: size or stride is not a tuple of ints")));
        };
        let size: Vec<u64> = size.into_iter().map(|v| v as u64).collect();
        let stride: Vec<u64> = stride.into_iter().map(|v| v as u64).collect();
        let mut numel: u64 = 1;
        for &d in &size {
            numel = numel
                .checked_mul(d)
                .ok_or_else(|| self.err(format!("{what}: size {size:?} has more elements than fit in 64 bits")))?;
        }
        let cost = numel.saturating_add(size.len() as u64 + 1);
        if cost > self.budget as u64 {
            return Err(self.err(format!(
                "{what}: size {size:?} ({numel} elements) exceeds what a {}-byte file may expand to \
                 (at most {} more elements)",
                self.input_len, self.budget
            )));
        }
        self.budget -= cost as usize;

        let data = self.storage_bytes(meta.storage, key)?;
        let el = meta.dtype.size();
        let capacity = (data.len() / el) as u64;
        if numel > 0 {
            // Highest element index the view touches; all terms are checked, so the gather
            // below cannot overflow or index outside `data`.
            let mut last = meta.offset;
            for (&d, &s) in size.iter().zip(&stride) {
                last = (d - 1)
                    .checked_mul(s)
                    .and_then(|x| last.checked_add(x))
                    .ok_or_else(|| self.err(format!("{what}: strides {stride:?} overflow 64 bits")))?;
            }
            if last >= capacity {
                return Err(self.err(format!(
                    "{what}: size {size:?}, stride {stride:?} at offset {} reaches element {last}, \
                     but its storage holds {capacity} {} elements",
                    meta.offset,
                    meta.dtype.name()
                )));
            }
        }
        let shape: Vec<usize> = size.iter().map(|&d| d as usize).collect();
        let values = gather(data, meta.dtype, self.big_endian, meta.offset, &size, &stride, numel as usize);
        Ok(Tensor::new(shape, values))
    }
}

/// Reads `numel` elements of a strided view in row-major order. The caller has checked that
/// every index is inside `data`.
fn gather(data: &[u8], dtype: DType, big: bool, offset: u64, size: &[u64], stride: &[u64], numel: usize) -> Vec<f64> {
    fn run<const N: usize>(
        data: &[u8],
        big: bool,
        offset: u64,
        size: &[u64],
        stride: &[u64],
        numel: usize,
        f: impl Fn([u8; N]) -> f64,
    ) -> Vec<f64> {
        let read = |i: u64| {
            let at = i as usize * N;
            let mut b = [0u8; N];
            b.copy_from_slice(&data[at..at + N]);
            if big {
                b.reverse();
            }
            f(b)
        };
        let mut out = Vec::with_capacity(numel);
        if numel == 0 {
            return out;
        }
        let contiguous = {
            let mut expect = 1u64;
            let mut ok = true;
            for (&d, &s) in size.iter().zip(stride).rev() {
                if d != 1 && s != expect {
                    ok = false;
                }
                expect = expect.saturating_mul(d);
            }
            ok
        };
        if contiguous {
            out.extend((0..numel as u64).map(|i| read(offset + i)));
            return out;
        }
        // Odometer over the multi-index, keeping the storage index incrementally.
        let nd = size.len();
        let mut idx = vec![0u64; nd];
        let mut pos = offset;
        for _ in 0..numel {
            out.push(read(pos));
            for d in (0..nd).rev() {
                idx[d] += 1;
                if idx[d] < size[d] {
                    pos += stride[d];
                    break;
                }
                pos -= stride[d] * (size[d] - 1);
                idx[d] = 0;
            }
        }
        out
    }
    match dtype {
        DType::F64 => run::<8>(data, big, offset, size, stride, numel, f64::from_le_bytes),
        DType::F32 => run::<4>(data, big, offset, size, stride, numel, |b| f32::from_le_bytes(b) as f64),
        DType::F16 => run::<2>(data, big, offset, size, stride, numel, |b| f16_to_f64(u16::from_le_bytes(b))),
        DType::BF16 => run::<2>(data, big, offset, size, stride, numel, |b| {
            f32::from_bits((u16::from_le_bytes(b) as u32) << 16) as f64
        }),
        DType::F8E4M3FN => run::<1>(data, big, offset, size, stride, numel, |b| f8e4m3fn_to_f64(b[0])),
        DType::F8E5M2 => run::<1>(data, big, offset, size, stride, numel, |b| f16_to_f64((b[0] as u16) << 8)),
        DType::I64 => run::<8>(data, big, offset, size, stride, numel, |b| i64::from_le_bytes(b) as f64),
        DType::I32 => run::<4>(data, big, offset, size, stride, numel, |b| i32::from_le_bytes(b) as f64),
        DType::I16 => run::<2>(data, big, offset, size, stride, numel, |b| i16::from_le_bytes(b) as f64),
        DType::I8 => run::<1>(data, big, offset, size, stride, numel, |b| b[0] as i8 as f64),
        DType::U64 => run::<8>(data, big, offset, size, stride, numel, |b| u64::from_le_bytes(b) as f64),
        DType::U32 => run::<4>(data, big, offset, size, stride, numel, |b| u32::from_le_bytes(b) as f64),
        DType::U16 => run::<2>(data, big, offset, size, stride, numel, |b| u16::from_le_bytes(b) as f64),
        DType::U8 => run::<1>(data, big, offset, size, stride, numel, |b| b[0] as f64),
        DType::Bool => run::<1>(data, big, offset, size, stride, numel, |b| (b[0] != 0) as u8 as f64),
    }
}

/// float8 e4m3fn (bias 7, no infinities, S.1111.111 is NaN) to f64 (exact).
fn f8e4m3fn_to_f64(b: u8) -> f64 {
    let sign = if b & 0x80 != 0 { -1.0 } else { 1.0 };
    let exp = ((b >> 3) & 0x0f) as i32;
    let man = (b & 0x07) as f64;
    match exp {
        0 => sign * man * pow2(-9),
        15 if man == 7.0 => f64::NAN,
        e => sign * (1.0 + man / 8.0) * pow2(e - 7),
    }
}

/// 2^e for a normal-range exponent, built exactly from its bits.
fn pow2(e: i32) -> f64 {
    f64::from_bits(((e + 1023) as u64) << 52)
}
