//! The legacy `torch.save` format: what torch 0.1.10 to 1.5 wrote by default, and what later
//! versions write with `torch.save(obj, f, _use_new_zipfile_serialization=False)`. Most
//! published weights of 2017-2020 (SuperPoint, AffNet, OriNet, HardNet) are in it.
//!
//! # Layout
//!
//! Five pickles back to back, then the storages' bytes:
//!
//! 1. the magic number `0x1950a86a20f9469cfc6c` (an 81-bit int);
//! 2. the format version, `1001`;
//! 3. a dict describing the writer (`protocol_version`, `little_endian`, `type_sizes`), which
//!    `torch.load` does not look at, and neither does this reader;
//! 4. the saved object; a storage in it is the persistent id `('storage', storage_type,
//!    root_key, location, numel, view_metadata)`, a tensor the same rebuild calls as in the zip
//!    format (`torch._utils._rebuild_tensor_v2`, or `_rebuild_tensor` without the
//!    `requires_grad` and hooks arguments in files of torch < 0.4);
//! 5. the list of the root keys whose data follows.
//!
//! Then one record per key of that list, in its order: the storage's element count as an
//! 8-byte little-endian integer, then that many elements of the storage's type, little-endian.
//! torch writes the elements little-endian whatever the machine (and the count too, since
//! torch 1.x; before, in the writer's order, little-endian on the machines published files come
//! from), and reads both as little-endian, which is why the writer's `little_endian` flag is
//! not needed. Nothing is read after the last record.
//!
//! # Storages and views
//!
//! A root key is named by one persistent id per tensor on that storage. As in `torch.load`,
//! the first in pickle order fixes the storage's element type and count, and the record must
//! hold exactly that many elements; a later one with another type must cover the same number of
//! bytes (torch would otherwise give its tensors an empty storage), else the file is refused.
//! `view_metadata` is `None` except in files of old torch versions that saved a storage which
//! was a slice of another: `(view_key, offset, numel)` then names elements
//! `offset .. offset + numel` of the root storage, the range its tensors index into. The first
//! persistent id of a view key fixes it, later ones must agree, and the range must lie inside
//! the root. A key used both as a root and as a view key is refused, as is a key list that
//! names a storage twice. A listed key the saved object does not declare (torch.load fails on
//! it) leaves the records from there on unlocated, since their element size is unknown: an
//! error only for a tensor of the state dict that needs one of them, so that an unsupported
//! storage type in, say, an optimizer state does not hide the weights.
//!
//! # Safety
//!
//! As for zip checkpoints (see the parent module): the pickles go through the same data-only
//! unpickler, each starting where the previous one's STOP ended, and the record walk checks
//! every count against the bytes that remain, with overflow-checked arithmetic, before slicing.
//! Storage keys are compared by string once per key object, so a memoised key referenced from
//! a million persistent ids costs one lookup.
//!
//! Not supported (a clear error): the tar archive `torch.save` wrote before torch 0.1.10.

use std::collections::HashMap;

use crate::core::error::{quoted_name, Error, Result};
use crate::core::tensor::StateDict;

use super::materialise::{read_state_dict, StorageBytes};
use super::pickle::{unpickle_in, DType, Format, ObjId, Object, Pickle, Storage};

/// The first pickle of a legacy file.
const MAGIC: i128 = 0x1950_a86a_20f9_469c_fc6c;
/// The second pickle: the only version torch has written.
const VERSION: i64 = 1001;

/// True when `bytes` start with a pickle of the legacy magic number (only that first pickle is
/// read).
pub(crate) fn starts_with_magic(bytes: &[u8]) -> bool {
    matches!(unpickle_in(bytes, "", "", Format::Legacy), Ok(p) if is_magic(p.get(p.root())))
}

fn is_magic(o: &Object) -> bool {
    matches!(o, Object::BigInt(Some(v)) if *v == MAGIC)
}

/// POSIX and GNU tar headers carry "ustar" at byte 257.
fn is_tar(bytes: &[u8]) -> bool {
    bytes.get(257..262) == Some(b"ustar".as_slice())
}

fn message(e: Error) -> String {
    match e {
        Error::Format { message, .. } => message,
        other => other.to_string(),
    }
}

fn describe(o: &Object) -> String {
    match o {
        Object::Int(v) => format!("the int {v}"),
        Object::BigInt(Some(v)) => format!("the int {v:#x}"),
        o => o.a_kind(),
    }
}

/// Reads the state dict of a legacy `torch.save` file (see the module docs); the caller has
/// ruled out a zip archive. `source` names the file in errors.
pub(crate) fn read_legacy_checkpoint(bytes: &[u8], source: &str) -> Result<StateDict> {
    let err = |m: String| Error::format(source, m);
    if is_tar(bytes) {
        return Err(err("a tar archive: the torch.save format of torch < 0.1.10, which is not supported \
             (load it with such an old PyTorch and save its state_dict() again)"
            .to_string()));
    }
    let magic = match unpickle_in(bytes, source, "first pickle", Format::Legacy) {
        Ok(p) if is_magic(p.get(p.root())) => p,
        other => {
            let why = match other {
                Ok(p) => {
                    format!("its first pickle holds {}, not the magic number {MAGIC:#x}", describe(p.get(p.root())))
                }
                Err(e) => message(e),
            };
            return Err(err(format!(
                "not a torch zip checkpoint (no zip header) nor a legacy torch.save file ({why}); {} bytes",
                bytes.len()
            )));
        }
    };
    let mut at = magic.end();
    let mut next = |what: &str| -> Result<(Pickle, String)> {
        let context = format!("legacy torch.save file: {what} (the pickle from byte offset {at})");
        let p = unpickle_in(&bytes[at..], source, &context, Format::Legacy)?;
        at += p.end();
        Ok((p, context))
    };
    let (version, context) = next("format version")?;
    if !matches!(version.get(version.root()), Object::Int(VERSION)) {
        return Err(err(format!(
            "{context}: the format version is {}, expected {VERSION}",
            describe(version.get(version.root()))
        )));
    }
    next("writer description")?;
    let (object, object_context) = next("saved object")?;
    let (keys, keys_context) = next("storage key list")?;
    let records_start = at;

    let decl = Declarations::of(&object, source, &object_context)?;
    let records = read_records(bytes, records_start, &keys, &decl, source, &keys_context)?;
    let mut storages = LegacyStorages { decl, records, source };
    read_state_dict(&object, &mut storages, false, bytes.len(), source, &object_context)
}

/// A root storage as its first persistent id declares it.
struct Root<'p> {
    key: &'p str,
    dtype: DType,
    numel: u64,
    /// `numel * dtype.size()`, checked.
    nbytes: u64,
}

/// A legacy storage view as its first persistent id declares it, checked to lie in its root.
#[derive(PartialEq)]
struct View {
    /// Index into [`Declarations::roots`].
    root: usize,
    dtype: DType,
    offset: u64,
    numel: u64,
}

enum Name {
    Root(usize),
    View(usize),
}

/// The storages the saved object declares, checked for consistency. Strings are hashed once
/// per key object (`*_by_obj`), so a memoised key named by a million persistent ids costs one
/// string lookup.
struct Declarations<'p> {
    roots: Vec<Root<'p>>,
    views: Vec<View>,
    by_name: HashMap<&'p str, Name>,
    root_by_obj: HashMap<ObjId, usize>,
    view_by_obj: HashMap<ObjId, usize>,
}

impl<'p> Declarations<'p> {
    /// Walks the storage persistent ids of `p` in pickle order (the order of their objects).
    fn of(p: &'p Pickle, source: &str, context: &str) -> Result<Declarations<'p>> {
        let err = |m: String| Error::format(source, m);
        let mut d = Declarations {
            roots: Vec::new(),
            views: Vec::new(),
            by_name: HashMap::new(),
            root_by_obj: HashMap::new(),
            view_by_obj: HashMap::new(),
        };
        let both = |key: &str| {
            err(format!("{context}: key {} names both a storage view and a root storage", quoted_name(key)))
        };
        for (_, o) in p.objects() {
            let Object::Storage(s) = o else { continue };
            let nbytes = s.numel.checked_mul(s.dtype.size() as u64).ok_or_else(|| {
                err(format!(
                    "{context}: storage {}: {} {} elements overflow a 64-bit byte count",
                    quoted_name(p.as_str(s.key).unwrap_or_default()),
                    s.numel,
                    s.dtype.name()
                ))
            })?;
            let r = match d.root_by_obj.get(&s.key) {
                Some(&r) => r,
                None => {
                    let key = p.as_str(s.key).unwrap_or_default();
                    let r = match d.by_name.get(key) {
                        Some(Name::Root(r)) => *r,
                        Some(Name::View(_)) => return Err(both(key)),
                        None => {
                            d.roots.push(Root { key, dtype: s.dtype, numel: s.numel, nbytes });
                            d.by_name.insert(key, Name::Root(d.roots.len() - 1));
                            d.roots.len() - 1
                        }
                    };
                    d.root_by_obj.insert(s.key, r);
                    r
                }
            };
            let root = &d.roots[r];
            if root.nbytes != nbytes {
                return Err(err(format!(
                    "{context}: storage {} is declared as {} {} elements ({} bytes) and then as {} {} \
                     elements ({nbytes} bytes); the declarations must cover the same bytes",
                    quoted_name(root.key),
                    root.numel,
                    root.dtype.name(),
                    root.nbytes,
                    s.numel,
                    s.dtype.name()
                )));
            }
            let Some(v) = &s.view else { continue };
            let view = View { root: r, dtype: s.dtype, offset: v.offset, numel: v.numel };
            let i = match d.view_by_obj.get(&v.key) {
                Some(&i) => i,
                None => {
                    let key = p.as_str(v.key).unwrap_or_default();
                    let i = match d.by_name.get(key) {
                        Some(Name::View(i)) => *i,
                        Some(Name::Root(_)) => return Err(both(key)),
                        None => {
                            let el = s.dtype.size() as u64;
                            let end = v.offset.checked_add(v.numel).and_then(|e| e.checked_mul(el));
                            if end.is_none_or(|e| e > root.nbytes) {
                                return Err(err(format!(
                                    "{context}: storage view {}: elements {} to {} of storage {} lie outside \
                                     its {} bytes ({} {} elements)",
                                    quoted_name(key),
                                    v.offset,
                                    v.offset as u128 + v.numel as u128,
                                    quoted_name(root.key),
                                    root.nbytes,
                                    root.nbytes / el,
                                    s.dtype.name()
                                )));
                            }
                            d.views.push(view);
                            d.by_name.insert(key, Name::View(d.views.len() - 1));
                            d.view_by_obj.insert(v.key, d.views.len() - 1);
                            continue;
                        }
                    };
                    d.view_by_obj.insert(v.key, i);
                    i
                }
            };
            let first = &d.views[i];
            if *first != view {
                return Err(err(format!(
                    "{context}: storage view {} is declared as elements {}+{} of storage {} ({}) and then as \
                     elements {}+{} of storage {} ({}); torch would silently use the first",
                    quoted_name(p.as_str(v.key).unwrap_or_default()),
                    first.offset,
                    first.numel,
                    quoted_name(d.roots[first.root].key),
                    first.dtype.name(),
                    view.offset,
                    view.numel,
                    quoted_name(d.roots[r].key),
                    view.dtype.name()
                )));
            }
        }
        Ok(d)
    }
}

/// The storage records after the key list: the bytes of each listed root storage, by index
/// into [`Declarations::roots`].
struct Records<'a> {
    data: Vec<Option<&'a [u8]>>,
    /// Why the records from some point on could not be located: a listed key the saved object
    /// does not declare (its persistent id malformed or of an unsupported storage type) has no
    /// known element size. Only an error if a tensor of the state dict needs one of them.
    stopped: Option<String>,
}

/// Walks the storage records after the key list (which starts at `start`).
fn read_records<'a>(
    bytes: &'a [u8],
    start: usize,
    keys: &Pickle,
    decl: &Declarations<'_>,
    source: &str,
    context: &str,
) -> Result<Records<'a>> {
    let err = |m: String| Error::format(source, m);
    let Object::List(items) = keys.get(keys.root()) else {
        return Err(err(format!(
            "{context}: holds {}, expected a list of storage keys",
            describe(keys.get(keys.root()))
        )));
    };
    let mut records = Records { data: vec![None; decl.roots.len()], stopped: None };
    let mut listed: HashMap<ObjId, ()> = HashMap::new();
    let mut pos = start;
    for (i, &k) in items.iter().enumerate() {
        let Some(key) = keys.as_str(k) else {
            return Err(err(format!("{context}: item #{i} is {}, expected a str", keys.get(k).a_kind())));
        };
        let name = quoted_name(key);
        // The same object listed twice is refused before its string is hashed again.
        let r = match (listed.insert(k, ()), decl.by_name.get(key)) {
            (None, Some(Name::Root(r))) if records.data[*r].is_none() => *r,
            (None, None | Some(Name::View(_))) => {
                records.stopped = Some(format!(
                    "item #{i} {name} of the storage key list is not a root storage the saved object declares \
                     (with a supported storage type), so the records from byte offset {pos} on cannot be located"
                ));
                break;
            }
            _ => return Err(err(format!("{context}: item #{i} lists storage {name} a second time"))),
        };
        let root = &decl.roots[r];
        let what = format!("legacy torch.save file: record #{i} (storage {name}) at byte offset {pos}");
        let Some(head) = bytes.get(pos..).and_then(|rest| rest.get(..8)) else {
            return Err(err(format!(
                "{what}: the file ends within its 8-byte element count ({} bytes; {i} of {} records read)",
                bytes.len(),
                items.len()
            )));
        };
        let mut count = [0u8; 8];
        count.copy_from_slice(head);
        let count = u64::from_le_bytes(count);
        if count != root.numel {
            return Err(err(format!(
                "{what}: holds {count} elements, but the saved object declares {} {} elements",
                root.numel,
                root.dtype.name()
            )));
        }
        let data_start = pos + 8;
        let rest = bytes.len() - data_start;
        if root.nbytes > rest as u64 {
            return Err(err(format!(
                "{what}: needs {} bytes ({count} {} elements) but only {rest} remain in the file",
                root.nbytes,
                root.dtype.name()
            )));
        }
        let end = data_start + root.nbytes as usize;
        records.data[r] = Some(&bytes[data_start..end]);
        pos = end;
    }
    Ok(records)
}

/// A legacy file's storages: the records, and the views into them.
struct LegacyStorages<'p, 'a> {
    decl: Declarations<'p>,
    records: Records<'a>,
    source: &'p str,
}

impl<'a> StorageBytes<'a> for LegacyStorages<'_, 'a> {
    fn bytes(&mut self, p: &Pickle, _id: ObjId, s: &Storage, entry: &str) -> Result<&'a [u8]> {
        let err = |m: String| Error::format(self.source, m);
        let key = || quoted_name(p.as_str(s.key).unwrap_or_default());
        // Declarations::of saw every storage object, so the lookups below always succeed;
        // should one not, it is an error all the same.
        let data = self.decl.root_by_obj.get(&s.key).and_then(|&r| self.records.data.get(r).copied().flatten());
        let Some(data) = data else {
            let why = match &self.records.stopped {
                Some(why) => why.clone(),
                None => "the storage key list after the saved object does not name it".to_string(),
            };
            return Err(err(format!("state dict entry {}: storage {} has no data: {why}", quoted_name(entry), key())));
        };
        let Some(v) = &s.view else { return Ok(data) };
        let range = self.decl.view_by_obj.get(&v.key).and_then(|&i| {
            let view = self.decl.views.get(i)?;
            let el = view.dtype.size() as u64;
            let start = view.offset.checked_mul(el)?;
            let end = view.offset.checked_add(view.numel)?.checked_mul(el)?;
            data.get(usize::try_from(start).ok()?..usize::try_from(end).ok()?)
        });
        range.ok_or_else(|| {
            err(format!(
                "state dict entry {}: storage view {} of storage {} lies outside its data",
                quoted_name(entry),
                quoted_name(p.as_str(v.key).unwrap_or_default()),
                key()
            ))
        })
    }
}
