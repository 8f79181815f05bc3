//! Safe reading of PyTorch checkpoints: the zip format `torch.save` writes since torch 1.6,
//! i.e. plain `.pth` state dicts and PyTorch Lightning `.ckpt` files.
//!
//! # Format
//!
//! The archive holds one top-level folder (`archive/`, or the file stem, or anything else):
//! `<prefix>/data.pkl` is a pickle of the saved object, each tensor storage is a STORED entry
//! `<prefix>/data/<key>`, and `<prefix>/byteorder` says `little` or `big` (absent: little).
//! Inside the pickle, a storage appears as a persistent id `('storage', torch.FloatStorage,
//! key, location, numel)` and a tensor as a call of `torch._utils._rebuild_tensor_v2(storage,
//! offset, size, stride, ...)` (`_rebuild_tensor_v3` with a dtype argument for dtypes without a
//! legacy storage class, such as uint16; `_rebuild_parameter` around it for `nn.Parameter`;
//! `torch._tensor._rebuild_from_type_v2` for tensors carrying Python attributes).
//!
//! # Safety
//!
//! Loading a checkpoint with `torch.load(weights_only=False)` runs arbitrary code. This reader
//! runs none: its unpickler (the crate-internal `pickle` module) interprets opcodes as data only,
//! never imports or calls anything, and recognises tensors by the exact module and name of the
//! rebuild functions. Everything outside the state dict (optimizer states, schedulers,
//! callbacks, loops, OmegaConf hyper-parameters, ...) is parsed into inert placeholders and
//! never materialised. The code is safe Rust with no file system, threads or recursion over the
//! input, and every size is bounded: zip offsets and lengths are checked against the buffer,
//! pickle memory is linear in the pickle's length, tensor sizes are multiplied with overflow
//! checks and must fit inside their storage, and the storage must fit inside its zip entry.
//! Elements are widened to f64, so the output can be larger than the input; the total number of
//! elements materialised is capped at `4 × file length + 2^20`, which any checkpoint whose
//! tensors do not overlap satisfies (each element takes at least one stored byte) while
//! stride-0 or aliased views cannot inflate a small file into a huge allocation.
//!
//! Not supported (clear errors): compressed zip entries, the legacy pre-1.6 tar/raw format,
//! protocol-5 out-of-band buffers, and complex, quantized, sparse or meta tensors in the
//! state dict.

pub(crate) mod pickle;
mod zip;

use std::collections::HashMap;

use crate::core::error::{quoted, quoted_name, Error, Result};
use crate::core::tensor::{StateDict, Tensor};
use crate::io::safetensors::f16_to_f64;

use pickle::{DType, ObjId, Object, Pickle, TensorMeta};

/// Reads the state dict of a torch.save zip checkpoint held in memory. `source` names the file in errors.
/// Lightning checkpoint: the top-level dict's "state_dict" entry. Plain .pth: the top-level dict itself
/// (an OrderedDict or dict of tensors). Keys are returned unchanged (no prefix stripping).
/// Non-tensor entries inside the state dict are skipped. Everything outside the state dict (optimizer states,
/// lr_schedulers, callbacks, loops, hyper_parameters with OmegaConf objects, ...) is parsed but never
/// materialised; unknown globals become inert placeholders.
pub fn read_torch_checkpoint(bytes: &[u8], source: &str) -> Result<StateDict> {
    let err = |m: String| Error::format(source, m);
    if !is_zip(bytes) {
        return Err(err(format!(
            "not a torch zip checkpoint ({} bytes, does not start with a zip header); \
             legacy (torch < 1.6) checkpoints are not supported",
            bytes.len()
        )));
    }
    let archive = zip::read_archive(bytes, source)?;
    let pkl = find_data_pkl(&archive, source)?;
    let prefix = &pkl.name[..pkl.name.len() - "data.pkl".len()];
    let big_endian = match archive.get(&format!("{prefix}byteorder")) {
        None => false,
        Some(e) => match e.data {
            b"little" => false,
            b"big" => true,
            other => {
                return Err(err(format!(
                    "zip entry {}: byte order must be 'little' or 'big', found {}",
                    quoted_name(&e.name),
                    quoted(&String::from_utf8_lossy(other), 32)
                )))
            }
        },
    };
    let context = format!("zip entry {}", quoted_name(&pkl.name));
    let p = pickle::unpickle_in(pkl.data, source, &context)?;

    let Object::Dict(top) = p.get(p.root()) else {
        return Err(err(format!(
            "{context}: the saved object is {}, expected a dict (a state dict or a Lightning checkpoint)",
            p.get(p.root()).a_kind()
        )));
    };
    // Lightning: {"state_dict": {...}, ...}. A plain state dict could hold a tensor named
    // "state_dict", hence the check that the entry is itself a dict.
    let entries = match last_value(&p, top, "state_dict").map(|v| p.get(v)) {
        Some(Object::Dict(inner)) => inner,
        _ => top,
    };

    // Keep the last entry per key object (Python dict semantics for duplicates) before copying
    // any key, so that one memoised key repeated a million times is copied once.
    let mut last: HashMap<ObjId, usize> = HashMap::new();
    for (i, (k, _)) in entries.iter().enumerate() {
        last.insert(*k, i);
    }
    let mut reader = Materialiser {
        p: &p,
        archive: &archive,
        prefix,
        big_endian,
        source,
        storages: HashMap::new(),
        budget: bytes.len().saturating_mul(4).saturating_add(1 << 20),
        input_len: bytes.len(),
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

/// True when the bytes look like a zip archive (for format sniffing).
pub fn is_zip(bytes: &[u8]) -> bool {
    zip::looks_like_zip(bytes)
}

fn find_data_pkl<'a, 'b>(archive: &'b zip::Archive<'a>, source: &str) -> Result<&'b zip::Entry<'a>> {
    let candidates: Vec<&zip::Entry> = archive
        .entries
        .iter()
        .filter(|e| e.name.strip_suffix("/data.pkl").is_some_and(|folder| !folder.is_empty() && !folder.contains('/')))
        .collect();
    match candidates.as_slice() {
        [one] => Ok(one),
        [] => Err(Error::format(
            source,
            format!(
                "zip archive with {} entries has no '<folder>/data.pkl' entry; not a torch.save checkpoint",
                archive.entries.len()
            ),
        )),
        many => Err(Error::format(
            source,
            format!(
                "zip archive has {} top-level data.pkl entries ({}, ...); expected exactly one",
                many.len(),
                many.iter().take(3).map(|e| quoted_name(&e.name)).collect::<Vec<_>>().join(", ")
            ),
        )),
    }
}

/// The value of the last `key` entry of a dict's entries.
fn last_value(p: &Pickle, entries: &[(ObjId, ObjId)], key: &str) -> Option<ObjId> {
    entries.iter().rev().find(|(k, _)| p.as_str(*k) == Some(key)).map(|&(_, v)| v)
}

struct Materialiser<'p, 'a> {
    p: &'p Pickle,
    archive: &'p zip::Archive<'a>,
    prefix: &'p str,
    big_endian: bool,
    source: &'p str,
    /// Storage bytes by storage object, so that the entry is looked up and checked once.
    storages: HashMap<ObjId, &'a [u8]>,
    /// Elements (plus dimensions) that may still be materialised.
    budget: usize,
    input_len: usize,
}

impl<'p, 'a> Materialiser<'p, 'a> {
    fn err(&self, m: String) -> Error {
        Error::format(self.source, m)
    }

    /// The bytes of storage `id`, checked to hold its declared number of elements.
    fn storage_bytes(&mut self, id: ObjId, key: &str) -> Result<&'a [u8]> {
        if let Some(&b) = self.storages.get(&id) {
            return Ok(b);
        }
        let Object::Storage(s) = self.p.get(id) else {
            return Err(self.err(format!("state dict entry {}: its storage is not a storage", quoted_name(key))));
        };
        let skey = self.p.as_str(s.key).unwrap_or("");
        let name = format!("{}data/{skey}", self.prefix);
        let entry = self.archive.get(&name).ok_or_else(|| {
            self.err(format!(
                "state dict entry {}: zip entry {} for storage {} is missing",
                quoted_name(key),
                quoted_name(&name),
                quoted_name(skey)
            ))
        })?;
        let name = quoted_name(&name);
        let need = s.numel.checked_mul(s.dtype.size() as u64).ok_or_else(|| {
            self.err(format!(
                "zip entry {name}: storage of {} {} elements overflows a 64-bit byte count",
                s.numel,
                s.dtype.name()
            ))
        })?;
        if (entry.data.len() as u64) < need {
            return Err(self.err(format!(
                "zip entry {name}: expected {need} bytes of storage ({} {} elements), found {}",
                s.numel,
                s.dtype.name(),
                entry.data.len()
            )));
        }
        let data = &entry.data[..need as usize];
        self.storages.insert(id, data);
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
