//! Safe reading of PyTorch checkpoints in both `torch.save` formats: the zip format of
//! torch >= 1.6 (plain `.pth` state dicts, PyTorch Lightning `.ckpt` files) and the legacy
//! format of torch 0.1.10 to 1.5 (most published weights of 2017-2020: SuperPoint, kornia's
//! AffNet/OriNet, HardNet, pytorch-superpoint `.pth.tar` checkpoints). [`read_torch_checkpoint`]
//! tells them apart by the bytes.
//!
//! # Zip format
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
//! # Legacy format
//!
//! Not an archive but pickles back to back: a magic number, the format version 1001, a
//! description of the writer, the saved object, and the list of storage keys, followed by
//! each listed storage's raw little-endian elements after an 8-byte element count. Storages
//! are persistent ids `('storage', type, root_key, location, numel, view_metadata)`; tensors
//! are rebuilt by the same functions (by the 4-argument `torch._utils._rebuild_tensor` in files
//! of torch < 0.4), and Python 2 era files pickle OrderedDicts as `OrderedDict([[key, value],
//! ...])`. Views of storages (`view_metadata`) are supported. See the `legacy` submodule.
//!
//! # Which state dict
//!
//! The saved object must be a dict. Its `state_dict` entry (Lightning, kornia, HardNet) or, if
//! there is none holding a dict, its `model_state_dict` entry (pytorch-superpoint) is the state
//! dict; without either, the dict itself is (a plain state dict). The same rule holds for both
//! formats. A whole pickled `nn.Module` is not a dict and is refused.
//!
//! # Safety
//!
//! Loading a checkpoint with `torch.load(weights_only=False)` runs arbitrary code. This reader
//! runs none: its unpickler (the crate-internal `pickle` module) interprets opcodes as data only,
//! never imports or calls anything, and recognises tensors by the exact module and name of the
//! rebuild functions. Everything outside the state dict (optimizer states, schedulers,
//! callbacks, loops, OmegaConf hyper-parameters, ...) is parsed into inert placeholders and
//! never materialised. The code is safe Rust with no file system, threads or recursion over the
//! input, and every size is bounded: zip offsets and lengths and legacy storage records are
//! checked against the buffer, pickle memory is linear in the pickle's length, tensor sizes are
//! multiplied with overflow checks and must fit inside their storage, and the storage must fit
//! inside its zip entry or record. Storage keys are looked up once per key object, so a
//! memoised key named by a million persistent ids costs one lookup.
//! Elements are widened to f64, so the output can be larger than the input; the total number of
//! elements materialised is capped at `4 × file length + 2^20`, which any checkpoint whose
//! tensors do not overlap satisfies (each element takes at least one stored byte) while
//! stride-0 or aliased views cannot inflate a small file into a huge allocation.
//!
//! Not supported (clear errors): compressed zip entries, the tar archive format of
//! torch < 0.1.10, protocol-5 out-of-band buffers, and complex, quantized, sparse or meta
//! tensors in the state dict.

mod legacy;
mod materialise;
pub(crate) mod pickle;
mod zip;

use std::collections::HashMap;

use crate::core::error::{quoted, quoted_name, Error, Result};
use crate::core::tensor::StateDict;

use materialise::{read_state_dict, StorageBytes};
use pickle::{Format, ObjId, Pickle, Storage};

/// Reads the state dict of a `torch.save` checkpoint held in memory, in either format (see the
/// module docs). `source` names the file in errors.
///
/// The saved object must be a dict. Training checkpoints: its `state_dict` entry (Lightning,
/// kornia, HardNet) or else its `model_state_dict` entry (pytorch-superpoint), whichever is
/// first found holding a dict. Plain `.pth`: the top-level dict itself (an OrderedDict or dict
/// of tensors). Keys are returned unchanged (no prefix stripping). Non-tensor entries inside the
/// state dict are skipped. Everything outside the state dict (optimizer states, lr_schedulers,
/// callbacks, loops, hyper_parameters with OmegaConf objects, ...) is parsed but never
/// materialised; unknown globals become inert placeholders.
pub fn read_torch_checkpoint(bytes: &[u8], source: &str) -> Result<StateDict> {
    if is_zip(bytes) {
        read_zip_checkpoint(bytes, source)
    } else {
        legacy::read_legacy_checkpoint(bytes, source)
    }
}

/// True when the bytes look like a zip archive (for format sniffing).
pub fn is_zip(bytes: &[u8]) -> bool {
    zip::looks_like_zip(bytes)
}

/// True when the bytes start like a legacy (torch < 1.6) `torch.save` file: a pickle of its
/// magic number (for format sniffing; the file may still turn out to be corrupt).
pub fn is_legacy_torch(bytes: &[u8]) -> bool {
    legacy::starts_with_magic(bytes)
}

fn read_zip_checkpoint(bytes: &[u8], source: &str) -> Result<StateDict> {
    let err = |m: String| Error::format(source, m);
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
    let p = pickle::unpickle_in(pkl.data, source, &context, Format::Zip)?;
    let mut storages = ZipStorages { archive: &archive, prefix, source, by_key: HashMap::new() };
    read_state_dict(&p, &mut storages, big_endian, bytes.len(), source, &context)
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

/// A zip checkpoint's storages: the STORED entries `<prefix>data/<key>`.
struct ZipStorages<'p, 'a> {
    archive: &'p zip::Archive<'a>,
    prefix: &'p str,
    source: &'p str,
    /// Entry data by key object: a memoised key named by a million persistent ids is looked up
    /// (and its entry name built) once.
    by_key: HashMap<ObjId, Option<&'a [u8]>>,
}

impl<'a> StorageBytes<'a> for ZipStorages<'_, 'a> {
    fn bytes(&mut self, p: &Pickle, _id: ObjId, s: &Storage, entry: &str) -> Result<&'a [u8]> {
        let err = |m: String| Error::format(self.source, m);
        let skey = p.as_str(s.key).unwrap_or("");
        let entry_name = || format!("{}data/{skey}", self.prefix);
        let found = match self.by_key.get(&s.key) {
            Some(&found) => found,
            None => {
                let found = self.archive.get(&entry_name()).map(|e| e.data);
                self.by_key.insert(s.key, found);
                found
            }
        };
        let found = found.ok_or_else(|| {
            err(format!(
                "state dict entry {}: zip entry {} for storage {} is missing",
                quoted_name(entry),
                quoted_name(&entry_name()),
                quoted_name(skey)
            ))
        })?;
        let name = || quoted_name(&entry_name());
        let need = s.numel.checked_mul(s.dtype.size() as u64).ok_or_else(|| {
            err(format!(
                "zip entry {}: storage of {} {} elements overflows a 64-bit byte count",
                name(),
                s.numel,
                s.dtype.name()
            ))
        })?;
        if (found.len() as u64) < need {
            return Err(err(format!(
                "zip entry {}: expected {need} bytes of storage ({} {} elements), found {}",
                name(),
                s.numel,
                s.dtype.name(),
                found.len()
            )));
        }
        Ok(&found[..need as usize])
    }
}
