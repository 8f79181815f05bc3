//! A safe, data-only unpickler for the pickles inside torch checkpoints.
//!
//! It understands the opcodes of pickle protocols 0 to 5 and builds an inert object graph.
//! Nothing is ever called, imported or evaluated: a `GLOBAL` is only a (module, name) pair, and a
//! call (`REDUCE`, `NEWOBJ`, `OBJ`, `INST`) of anything other than the handful of torch tensor
//! rebuild functions and `collections.OrderedDict` becomes an [`Object::Opaque`] placeholder
//! that silently absorbs later `BUILD`/`SETITEMS`/`APPENDS`. The tensor rebuilds are not run
//! either: they are validated and recorded as [`TensorMeta`] (storage, offset, shape, strides),
//! which the caller materialises only for the tensors it wants.
//!
//! # Memory safety against hostile pickles
//!
//! Objects live in an arena (`Vec<Object>`); containers, the stack and the memo hold indices
//! into it. Nothing is ever deep-copied: a memo reference (`GET`) or `DUP` costs one index, so a
//! "billion laughs" pickle that references one list from a million places stays as small as its
//! input. Each opcode consumes at least one input byte and creates at most a few arena objects
//! (GLOBAL: module, name and the global), every container element was first pushed by an
//! opcode, and strings are stored once and referenced by index (a GLOBAL's name, a storage key),
//! so all memory is linear in the input length; the one copy, of the items of a Python 2
//! style `OrderedDict(items)` call, is charged against a budget of one item per input byte.
//! On top of that the arena, stack, memo and MARK depth have absolute caps. Every length
//! field is checked against the remaining input before anything is allocated. No code walks the
//! object graph recursively, so deeply nested (even self-referencing) data cannot overflow the
//! native stack.
//!
//! Mutability follows Python: an `EMPTY_DICT` that is memoised and then filled by `SETITEMS`
//! is seen filled through every later memo reference, because all of them name the same arena
//! slot.

use std::collections::HashMap;

use crate::core::error::{quoted, Error, Result};

/// Index of an object in [`Pickle`]'s arena.
pub type ObjId = usize;

/// Absolute cap on arena objects (besides the input-length bound).
pub const MAX_OBJECTS: usize = 1 << 24;
/// Absolute cap on stack entries.
pub const MAX_STACK: usize = 1 << 24;
/// Absolute cap on memo entries.
pub const MAX_MEMO: usize = 1 << 24;
/// Cap on nested MARKs. Python's own pickler recurses per nesting level and stops near 1000.
pub const MAX_MARK_DEPTH: usize = 4096;
/// Cap on tensor dimensions accepted by the rebuild functions.
pub const MAX_NDIM: usize = 64;
/// How deep `_rebuild_from_type_v2(func, ...)` may nest rebuild functions inside each other.
const MAX_REBUILD_NESTING: usize = 4;

/// Element types of tensor storages, named as [`DType::name`] gives them.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DType {
    F64,
    F32,
    F16,
    BF16,
    F8E4M3FN,
    F8E5M2,
    I64,
    I32,
    I16,
    I8,
    U64,
    U32,
    U16,
    U8,
    Bool,
}

impl DType {
    /// Bytes per element.
    pub fn size(self) -> usize {
        match self {
            DType::F64 | DType::I64 | DType::U64 => 8,
            DType::F32 | DType::I32 | DType::U32 => 4,
            DType::F16 | DType::BF16 | DType::I16 | DType::U16 => 2,
            DType::F8E4M3FN | DType::F8E5M2 | DType::I8 | DType::U8 | DType::Bool => 1,
        }
    }

    /// The `torch.<dtype>` name, for messages.
    pub fn name(self) -> &'static str {
        match self {
            DType::F64 => "float64",
            DType::F32 => "float32",
            DType::F16 => "float16",
            DType::BF16 => "bfloat16",
            DType::F8E4M3FN => "float8_e4m3fn",
            DType::F8E5M2 => "float8_e5m2",
            DType::I64 => "int64",
            DType::I32 => "int32",
            DType::I16 => "int16",
            DType::I8 => "int8",
            DType::U64 => "uint64",
            DType::U32 => "uint32",
            DType::U16 => "uint16",
            DType::U8 => "uint8",
            DType::Bool => "bool",
        }
    }

    /// The element type of a legacy `torch.<X>Storage` class.
    fn from_storage_class(name: &str) -> Option<DType> {
        Some(match name {
            "DoubleStorage" => DType::F64,
            "FloatStorage" => DType::F32,
            "HalfStorage" => DType::F16,
            "BFloat16Storage" => DType::BF16,
            "LongStorage" => DType::I64,
            "IntStorage" => DType::I32,
            "ShortStorage" => DType::I16,
            "CharStorage" => DType::I8,
            "ByteStorage" => DType::U8,
            "BoolStorage" => DType::Bool,
            _ => return None,
        })
    }

    /// A `torch.<dtype>` global, as `_rebuild_tensor_v3` receives it.
    fn from_torch_name(name: &str) -> Option<DType> {
        Some(match name {
            "float64" | "double" => DType::F64,
            "float32" | "float" => DType::F32,
            "float16" | "half" => DType::F16,
            "bfloat16" => DType::BF16,
            "float8_e4m3fn" => DType::F8E4M3FN,
            "float8_e5m2" => DType::F8E5M2,
            "int64" | "long" => DType::I64,
            "int32" | "int" => DType::I32,
            "int16" | "short" => DType::I16,
            "int8" => DType::I8,
            "uint64" => DType::U64,
            "uint32" => DType::U32,
            "uint16" => DType::U16,
            "uint8" => DType::U8,
            "bool" => DType::Bool,
            _ => return None,
        })
    }
}

/// Which `torch.save` format a pickle comes from; the two name storages differently.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Format {
    /// The zip format (torch >= 1.6): `('storage', type, key, location, numel)`.
    Zip,
    /// The legacy format (torch < 1.6): `('storage', type, root_key, location, numel,
    /// view_metadata)`, `view_metadata` being `None` or `(view_key, offset, numel)`; and
    /// `('module', class, source_file, source)` for an `nn.Module` class saved with a whole module,
    /// which stands for the class (an inert global here).
    Legacy,
}

/// A storage named by a storage persistent id (see [`Format`]). In a zip checkpoint its bytes
/// are the zip entry `<prefix>/data/<key>`, `numel * dtype.size()` long; in a legacy file they
/// are the raw record of `key` after the pickles.
#[derive(Debug, Clone, PartialEq)]
pub struct Storage {
    /// An [`Object::Str`]: the storage's name (the root storage's, for a legacy view).
    pub key: ObjId,
    /// Element type of the storage class (`UntypedStorage` counts bytes, as `U8`).
    pub dtype: DType,
    /// Number of elements (of `dtype`) in the (root) storage.
    pub numel: u64,
    /// Legacy files only: the part of the root storage this storage is, when it is a view.
    pub view: Option<StorageView>,
}

/// A legacy storage view: elements `offset .. offset + numel` (of the storage's dtype) of the
/// root storage, itself named `key`.
#[derive(Debug, Clone, PartialEq)]
pub struct StorageView {
    /// An [`Object::Str`]: the view's own name.
    pub key: ObjId,
    /// First element of the root storage in the view.
    pub offset: u64,
    /// Elements in the view.
    pub numel: u64,
}

/// A tensor as the rebuild functions describe it; validated but not materialised.
/// `size` and `stride` are tuples of non-negative ints of equal length (at most [`MAX_NDIM`]),
/// referenced rather than copied so that a memoised shape used a million times costs nothing.
#[derive(Debug, Clone, PartialEq)]
pub struct TensorMeta {
    /// An [`Object::Storage`].
    pub storage: ObjId,
    /// Element type of the tensor (the storage's, or `_rebuild_tensor_v3`'s dtype argument).
    pub dtype: DType,
    /// Offset into the storage, in elements of `dtype`.
    pub offset: u64,
    /// An [`Object::Tuple`] of [`Object::Int`] sizes.
    pub size: ObjId,
    /// An [`Object::Tuple`] of [`Object::Int`] strides, in elements.
    pub stride: ObjId,
}

/// An object of the unpickled graph.
#[derive(Debug, Clone, PartialEq)]
pub enum Object {
    /// Python's `None`.
    None,
    /// `True` or `False`.
    Bool(bool),
    /// An integer in the i64 range.
    Int(i64),
    /// An integer outside the i64 range, with its value when that fits in an i128 (the legacy
    /// format's magic number does; larger values are not kept).
    BigInt(Option<i128>),
    /// A Python float.
    Float(f64),
    /// A `str` (or a protocol-0/1 string that is valid UTF-8).
    Str(String),
    /// `bytes`, `bytearray`, or a protocol-0/1 string that is not valid UTF-8.
    Bytes(Vec<u8>),
    /// A list's elements.
    List(Vec<ObjId>),
    /// A tuple's elements.
    Tuple(Vec<ObjId>),
    /// `dict` and `collections.OrderedDict`, entries in insertion order (duplicates kept; the
    /// last one wins, as in Python).
    Dict(Vec<(ObjId, ObjId)>),
    /// A set's elements, in pickle order.
    Set(Vec<ObjId>),
    /// A frozenset's elements, in pickle order.
    FrozenSet(Vec<ObjId>),
    /// A global reference, never resolved.
    Global {
        /// An [`Object::Str`]: the module (Python 2 names mapped as Python's `fix_imports` does).
        module: ObjId,
        /// An [`Object::Str`]: the name inside the module.
        name: ObjId,
    },
    /// The inert result of calling or instantiating `class` (a [`Object::Global`] or any other
    /// object), or of an extension code / non-storage persistent id when `class` is `None`.
    Opaque {
        /// What was called or instantiated.
        class: Option<ObjId>,
    },
    /// A storage persistent id.
    Storage(Storage),
    /// A tensor rebuild call, validated.
    Tensor(TensorMeta),
    /// Something meant to be a storage or tensor whose description is malformed or
    /// unsupported. It only becomes an error if the caller asks for that tensor.
    Invalid(String),
}

impl Object {
    /// [`Object::kind`] with its indefinite article ("an int", "a dict"), for messages.
    pub fn a_kind(&self) -> String {
        let kind = self.kind();
        let article = if kind.starts_with(['a', 'e', 'i', 'o', 'u']) { "an" } else { "a" };
        format!("{article} {kind}")
    }

    /// A short name of the kind of object, for messages.
    pub fn kind(&self) -> &'static str {
        match self {
            Object::None => "None",
            Object::Bool(_) => "bool",
            Object::Int(_) => "int",
            Object::BigInt(_) => "big int",
            Object::Float(_) => "float",
            Object::Str(_) => "str",
            Object::Bytes(_) => "bytes",
            Object::List(_) => "list",
            Object::Tuple(_) => "tuple",
            Object::Dict(_) => "dict",
            Object::Set(_) => "set",
            Object::FrozenSet(_) => "frozenset",
            Object::Global { .. } => "global",
            Object::Opaque { .. } => "opaque object",
            Object::Storage(_) => "storage",
            Object::Tensor(_) => "tensor",
            Object::Invalid(_) => "invalid tensor",
        }
    }
}

/// The result of unpickling: an arena of objects and the root.
#[derive(Debug, Clone)]
pub struct Pickle {
    objects: Vec<Object>,
    root: ObjId,
    end: usize,
}

impl Pickle {
    /// The unpickled object (what STOP popped).
    pub fn root(&self) -> ObjId {
        self.root
    }

    /// How many bytes of the input the pickle took, up to and including its STOP opcode: where
    /// the next pickle of a legacy file starts.
    pub fn end(&self) -> usize {
        self.end
    }

    /// Every object with its id, in creation order (the order of the opcodes that made them).
    pub fn objects(&self) -> impl Iterator<Item = (ObjId, &Object)> {
        self.objects.iter().enumerate()
    }

    /// The object `id`. Ids come from this pickle, so they are always in range.
    pub fn get(&self, id: ObjId) -> &Object {
        &self.objects[id]
    }

    /// The string `id`, if it is one.
    pub fn as_str(&self, id: ObjId) -> Option<&str> {
        match self.get(id) {
            Object::Str(s) => Some(s),
            _ => None,
        }
    }

    /// The ints of a tuple, if `id` is a tuple of ints.
    pub fn int_tuple(&self, id: ObjId) -> Option<Vec<i64>> {
        match self.get(id) {
            Object::Tuple(items) => items
                .iter()
                .map(|&i| match self.get(i) {
                    Object::Int(v) => Some(*v),
                    _ => None,
                })
                .collect(),
            _ => None,
        }
    }
}

/// Unpickles the pickle at the start of `data` (bytes after its STOP are not read), whose
/// persistent ids follow `format`. `source` names the file and `context` the place in it (a
/// zip entry, a pickle of a legacy file) in errors, which read
/// `"<source>: <context>: pickle opcode 0x.. (NAME) at byte offset N: ..."`.
pub fn unpickle_in(data: &[u8], source: &str, context: &str, format: Format) -> Result<Pickle> {
    let mut m = Machine {
        data,
        pos: 0,
        objects: Vec::new(),
        stack: Vec::new(),
        marks: Vec::new(),
        memo: HashMap::new(),
        max_objects: MAX_OBJECTS.min(data.len().saturating_mul(2).saturating_add(64)),
        format,
        copy_budget: data.len(),
    };
    loop {
        let at = m.pos;
        let Some(&op) = data.get(at) else {
            return Err(Error::format(
                source,
                format!("{context}: pickle ends at byte offset {at} without a STOP opcode"),
            ));
        };
        m.pos += 1;
        match m.step(op) {
            Ok(Some(root)) => return Ok(Pickle { objects: m.objects, root, end: m.pos }),
            Ok(None) => {}
            Err(msg) => {
                return Err(Error::format(
                    source,
                    format!("{context}: pickle opcode 0x{op:02x} ({}) at byte offset {at}: {msg}", op_name(op)),
                ))
            }
        }
    }
}

fn op_name(op: u8) -> &'static str {
    match op {
        0x80 => "PROTO",
        0x95 => "FRAME",
        b'.' => "STOP",
        b'(' => "MARK",
        b'0' => "POP",
        b'1' => "POP_MARK",
        b'2' => "DUP",
        b'N' => "NONE",
        0x88 => "NEWTRUE",
        0x89 => "NEWFALSE",
        b'I' => "INT",
        b'J' => "BININT",
        b'K' => "BININT1",
        b'M' => "BININT2",
        b'L' => "LONG",
        0x8a => "LONG1",
        0x8b => "LONG4",
        b'F' => "FLOAT",
        b'G' => "BINFLOAT",
        b'S' => "STRING",
        b'T' => "BINSTRING",
        b'U' => "SHORT_BINSTRING",
        b'V' => "UNICODE",
        b'X' => "BINUNICODE",
        0x8c => "SHORT_BINUNICODE",
        0x8d => "BINUNICODE8",
        b'B' => "BINBYTES",
        b'C' => "SHORT_BINBYTES",
        0x8e => "BINBYTES8",
        0x96 => "BYTEARRAY8",
        0x97 => "NEXT_BUFFER",
        0x98 => "READONLY_BUFFER",
        b']' => "EMPTY_LIST",
        b'a' => "APPEND",
        b'e' => "APPENDS",
        b'l' => "LIST",
        b')' => "EMPTY_TUPLE",
        b't' => "TUPLE",
        0x85 => "TUPLE1",
        0x86 => "TUPLE2",
        0x87 => "TUPLE3",
        b'}' => "EMPTY_DICT",
        b'd' => "DICT",
        b's' => "SETITEM",
        b'u' => "SETITEMS",
        0x8f => "EMPTY_SET",
        0x90 => "ADDITEMS",
        0x91 => "FROZENSET",
        b'g' => "GET",
        b'h' => "BINGET",
        b'j' => "LONG_BINGET",
        b'p' => "PUT",
        b'q' => "BINPUT",
        b'r' => "LONG_BINPUT",
        0x94 => "MEMOIZE",
        b'c' => "GLOBAL",
        0x93 => "STACK_GLOBAL",
        b'R' => "REDUCE",
        b'b' => "BUILD",
        0x81 => "NEWOBJ",
        0x92 => "NEWOBJ_EX",
        b'o' => "OBJ",
        b'i' => "INST",
        b'P' => "PERSID",
        b'Q' => "BINPERSID",
        0x82 => "EXT1",
        0x83 => "EXT2",
        0x84 => "EXT4",
        _ => "unknown opcode",
    }
}

type Step = std::result::Result<Option<ObjId>, String>;
type R<T> = std::result::Result<T, String>;

struct Machine<'a> {
    data: &'a [u8],
    pos: usize,
    objects: Vec<Object>,
    stack: Vec<ObjId>,
    /// Stack heights at each open MARK; items below the last one are out of reach, as in
    /// Python, where MARK starts a fresh stack.
    marks: Vec<usize>,
    memo: HashMap<u64, ObjId>,
    max_objects: usize,
    format: Format,
    /// Dict entries that `OrderedDict(items)` calls may still copy. A memoised items list
    /// passed to a million calls would otherwise copy it a million times.
    copy_budget: usize,
}

/// What a REDUCE/NEWOBJ produces: a fresh object or an existing one (`_rebuild_parameter`
/// returns its tensor argument unchanged).
enum Made {
    New(Object),
    Existing(ObjId),
}

impl<'a> Machine<'a> {
    // ----- input -----

    fn remaining(&self) -> usize {
        self.data.len() - self.pos
    }

    fn take(&mut self, n: u64) -> R<&'a [u8]> {
        let rem = self.remaining();
        if n > rem as u64 {
            return Err(format!("argument needs {n} bytes but only {rem} remain in the pickle"));
        }
        let s = &self.data[self.pos..self.pos + n as usize];
        self.pos += n as usize;
        Ok(s)
    }

    fn fixed<const N: usize>(&mut self) -> R<[u8; N]> {
        let s = self.take(N as u64)?;
        let mut a = [0u8; N];
        a.copy_from_slice(s);
        Ok(a)
    }

    fn u8(&mut self) -> R<u8> {
        Ok(self.fixed::<1>()?[0])
    }

    fn u16(&mut self) -> R<u16> {
        Ok(u16::from_le_bytes(self.fixed()?))
    }

    fn u32(&mut self) -> R<u32> {
        Ok(u32::from_le_bytes(self.fixed()?))
    }

    fn i32(&mut self) -> R<i32> {
        Ok(i32::from_le_bytes(self.fixed()?))
    }

    fn u64(&mut self) -> R<u64> {
        Ok(u64::from_le_bytes(self.fixed()?))
    }

    /// The text argument up to (not including) the next newline.
    fn line(&mut self) -> R<&'a [u8]> {
        let rest = &self.data[self.pos..];
        let n = rest
            .iter()
            .position(|&b| b == b'\n')
            .ok_or_else(|| "text argument is not terminated by a newline before the end of the pickle".to_string())?;
        self.pos += n + 1;
        Ok(&rest[..n])
    }

    fn signed_len(&mut self) -> R<u64> {
        let n = self.i32()?;
        if n < 0 {
            return Err(format!("negative length {n}"));
        }
        Ok(n as u64)
    }

    // ----- stack, arena, memo -----

    fn alloc(&mut self, o: Object) -> R<ObjId> {
        if self.objects.len() >= self.max_objects {
            return Err(format!(
                "more than {} objects (limit for a pickle of {} bytes)",
                self.max_objects,
                self.data.len()
            ));
        }
        self.objects.push(o);
        Ok(self.objects.len() - 1)
    }

    fn push(&mut self, id: ObjId) -> R<()> {
        if self.stack.len() >= MAX_STACK {
            return Err(format!("stack holds more than {MAX_STACK} entries"));
        }
        self.stack.push(id);
        Ok(())
    }

    fn push_new(&mut self, o: Object) -> R<()> {
        let id = self.alloc(o)?;
        self.push(id)
    }

    fn base(&self) -> usize {
        self.marks.last().copied().unwrap_or(0)
    }

    fn pop(&mut self) -> R<ObjId> {
        if self.stack.len() <= self.base() {
            return Err(if self.marks.is_empty() {
                "stack is empty".to_string()
            } else {
                "no object on the stack above the last MARK".to_string()
            });
        }
        Ok(self.stack.pop().unwrap_or_default())
    }

    fn top(&self) -> R<ObjId> {
        if self.stack.len() <= self.base() {
            return Err("no object on the stack (above the last MARK, if any)".to_string());
        }
        Ok(self.stack[self.stack.len() - 1])
    }

    fn pop_mark(&mut self) -> R<Vec<ObjId>> {
        let m = self.marks.pop().ok_or_else(|| "no MARK on the stack".to_string())?;
        Ok(self.stack.split_off(m))
    }

    fn memo_put(&mut self, idx: u64) -> R<()> {
        let top = self.top()?;
        if self.memo.len() >= MAX_MEMO && !self.memo.contains_key(&idx) {
            return Err(format!("memo holds more than {MAX_MEMO} entries"));
        }
        self.memo.insert(idx, top);
        Ok(())
    }

    fn memo_get(&mut self, idx: u64) -> R<()> {
        let id = *self.memo.get(&idx).ok_or_else(|| format!("memo entry {idx} is not defined"))?;
        self.push(id)
    }

    fn kind(&self, id: ObjId) -> &'static str {
        self.objects[id].kind()
    }

    // ----- opcodes -----

    fn step(&mut self, op: u8) -> Step {
        match op {
            0x80 => {
                let p = self.u8()?;
                if p > 5 {
                    return Err(format!("unsupported pickle protocol {p} (0 to 5 are known)"));
                }
            }
            0x95 => {
                // Frames only group opcodes for buffered reading; the contents parse the same.
                let n = self.u64()?;
                if n > self.remaining() as u64 {
                    return Err(format!("frame of {n} bytes but only {} remain", self.remaining()));
                }
            }
            b'.' => return Ok(Some(self.pop()?)),
            b'(' => {
                if self.marks.len() >= MAX_MARK_DEPTH {
                    return Err(format!("more than {MAX_MARK_DEPTH} nested MARKs"));
                }
                self.marks.push(self.stack.len());
            }
            b'0' => {
                if self.stack.len() > self.base() {
                    self.stack.pop();
                } else if self.marks.pop().is_none() {
                    return Err("stack is empty".to_string());
                }
            }
            b'1' => {
                self.pop_mark()?;
            }
            b'2' => {
                let t = self.top()?;
                self.push(t)?;
            }
            b'N' => self.push_new(Object::None)?,
            0x88 => self.push_new(Object::Bool(true))?,
            0x89 => self.push_new(Object::Bool(false))?,
            b'I' => {
                let line = self.line()?;
                let o = match trim(line) {
                    b"00" => Object::Bool(false),
                    b"01" => Object::Bool(true),
                    t => parse_int(t)?,
                };
                self.push_new(o)?;
            }
            b'J' => {
                let v = self.i32()?;
                self.push_new(Object::Int(v as i64))?;
            }
            b'K' => {
                let v = self.u8()?;
                self.push_new(Object::Int(v as i64))?;
            }
            b'M' => {
                let v = self.u16()?;
                self.push_new(Object::Int(v as i64))?;
            }
            b'L' => {
                let line = trim(self.line()?);
                let digits = line.strip_suffix(b"L").unwrap_or(line);
                let o = parse_int(digits)?;
                self.push_new(o)?;
            }
            0x8a => {
                let n = self.u8()? as u64;
                let b = self.take(n)?;
                self.push_new(int_from_le(b))?;
            }
            0x8b => {
                let n = self.signed_len()?;
                let b = self.take(n)?;
                self.push_new(int_from_le(b))?;
            }
            b'F' => {
                let line = self.line()?;
                let t = std::str::from_utf8(trim(line)).map_err(|_| "float text is not ASCII".to_string())?;
                let v: f64 = t.parse().map_err(|_| format!("{} is not a float", quoted(t, 40)))?;
                self.push_new(Object::Float(v))?;
            }
            b'G' => {
                let v = f64::from_be_bytes(self.fixed()?);
                self.push_new(Object::Float(v))?;
            }
            b'S' => {
                let line = self.line()?;
                let raw = unquote(line)?;
                let bytes = escape_decode(raw);
                self.push_new(str_or_bytes(bytes))?;
            }
            b'T' => {
                let n = self.signed_len()?;
                let b = self.take(n)?.to_vec();
                self.push_new(str_or_bytes(b))?;
            }
            b'U' => {
                let n = self.u8()? as u64;
                let b = self.take(n)?.to_vec();
                self.push_new(str_or_bytes(b))?;
            }
            b'V' => {
                let line = self.line()?;
                let s = raw_unicode_escape_decode(line)?;
                self.push_new(Object::Str(s))?;
            }
            b'X' => {
                let n = self.u32()? as u64;
                self.unicode(n)?;
            }
            0x8c => {
                let n = self.u8()? as u64;
                self.unicode(n)?;
            }
            0x8d => {
                let n = self.u64()?;
                self.unicode(n)?;
            }
            b'B' => {
                let n = self.u32()? as u64;
                self.bytes(n)?;
            }
            b'C' => {
                let n = self.u8()? as u64;
                self.bytes(n)?;
            }
            0x8e | 0x96 => {
                let n = self.u64()?;
                self.bytes(n)?;
            }
            0x97 | 0x98 => {
                return Err(
                    "out-of-band buffers (protocol 5) are not supported; torch.save never writes them".to_string()
                )
            }
            b']' => self.push_new(Object::List(Vec::new()))?,
            b')' => self.push_new(Object::Tuple(Vec::new()))?,
            b'}' => self.push_new(Object::Dict(Vec::new()))?,
            0x8f => self.push_new(Object::Set(Vec::new()))?,
            b'a' => {
                let v = self.pop()?;
                let target = self.top()?;
                self.append(target, vec![v])?;
            }
            b'e' => {
                let items = self.pop_mark()?;
                let target = self.top()?;
                self.append(target, items)?;
            }
            b'l' => {
                let items = self.pop_mark()?;
                self.push_new(Object::List(items))?;
            }
            b't' => {
                let items = self.pop_mark()?;
                self.push_new(Object::Tuple(items))?;
            }
            0x85..=0x87 => {
                let n = (op - 0x84) as usize;
                if self.stack.len() < self.base() + n {
                    return Err(format!("needs {n} objects on the stack"));
                }
                let items = self.stack.split_off(self.stack.len() - n);
                self.push_new(Object::Tuple(items))?;
            }
            b'd' => {
                let items = self.pop_mark()?;
                let pairs = pairs(items)?;
                self.push_new(Object::Dict(pairs))?;
            }
            b's' => {
                let v = self.pop()?;
                let k = self.pop()?;
                let target = self.top()?;
                self.set_items(target, vec![(k, v)])?;
            }
            b'u' => {
                let items = self.pop_mark()?;
                let target = self.top()?;
                let pairs = pairs(items)?;
                self.set_items(target, pairs)?;
            }
            0x90 => {
                let items = self.pop_mark()?;
                let target = self.top()?;
                match &mut self.objects[target] {
                    Object::Set(v) => v.extend(items),
                    Object::Opaque { .. } => {}
                    o => return Err(format!("ADDITEMS target is {}, expected a set", o.a_kind())),
                }
            }
            0x91 => {
                let items = self.pop_mark()?;
                self.push_new(Object::FrozenSet(items))?;
            }
            b'g' => {
                let idx = parse_index(self.line()?)?;
                self.memo_get(idx)?;
            }
            b'h' => {
                let idx = self.u8()? as u64;
                self.memo_get(idx)?;
            }
            b'j' => {
                let idx = self.u32()? as u64;
                self.memo_get(idx)?;
            }
            b'p' => {
                let idx = parse_index(self.line()?)?;
                self.memo_put(idx)?;
            }
            b'q' => {
                let idx = self.u8()? as u64;
                self.memo_put(idx)?;
            }
            b'r' => {
                let idx = self.u32()? as u64;
                self.memo_put(idx)?;
            }
            0x94 => {
                let idx = self.memo.len() as u64;
                self.memo_put(idx)?;
            }
            b'c' => {
                let module = utf8(self.line()?, "module name")?;
                let name = utf8(self.line()?, "global name")?;
                let module = self.alloc(Object::Str(module))?;
                let name = self.alloc(Object::Str(name))?;
                self.push_global(module, name)?;
            }
            0x93 => {
                let name = self.pop()?;
                let module = self.pop()?;
                if !matches!((&self.objects[module], &self.objects[name]), (Object::Str(_), Object::Str(_))) {
                    return Err(format!(
                        "module and name must be str, found {} and {}",
                        self.kind(module),
                        self.kind(name)
                    ));
                }
                self.push_global(module, name)?;
            }
            b'R' => {
                let args = self.pop()?;
                let callable = self.pop()?;
                let made = self.call(callable, args, 0)?;
                self.push_made(made)?;
            }
            b'b' => {
                // Setting attributes changes nothing the reader looks at (OrderedDict `_metadata`,
                // OmegaConf internals, tensor Python attributes), so the state is dropped.
                self.pop()?;
                self.top()?;
            }
            0x81 => {
                let _args = self.pop()?;
                let cls = self.pop()?;
                let o = self.instantiate(cls);
                self.push_new(o)?;
            }
            0x92 => {
                let _kwargs = self.pop()?;
                let _args = self.pop()?;
                let cls = self.pop()?;
                let o = self.instantiate(cls);
                self.push_new(o)?;
            }
            b'o' => {
                let items = self.pop_mark()?;
                let cls = *items.first().ok_or_else(|| "no class between MARK and OBJ".to_string())?;
                let o = self.instantiate(cls);
                self.push_new(o)?;
            }
            b'i' => {
                let module = utf8(self.line()?, "module name")?;
                let name = utf8(self.line()?, "class name")?;
                self.pop_mark()?;
                let module = self.alloc(Object::Str(module))?;
                let name = self.alloc(Object::Str(name))?;
                self.push_global(module, name)?;
                let cls = self.pop()?;
                let o = self.instantiate(cls);
                self.push_new(o)?;
            }
            b'P' => {
                self.line()?;
                self.push_new(Object::Invalid(
                    "persistent id given as text (PERSID); torch writes those only with pickle_protocol=0 \
                     and cannot load them either"
                        .to_string(),
                ))?;
            }
            b'Q' => {
                let pid = self.pop()?;
                let made = self.persistent(pid);
                self.push_made(made)?;
            }
            0x82 => {
                self.u8()?;
                self.push_new(Object::Opaque { class: None })?;
            }
            0x83 => {
                self.u16()?;
                self.push_new(Object::Opaque { class: None })?;
            }
            0x84 => {
                self.i32()?;
                self.push_new(Object::Opaque { class: None })?;
            }
            _ => return Err("unknown opcode".to_string()),
        }
        Ok(None)
    }

    fn unicode(&mut self, n: u64) -> R<()> {
        let b = self.take(n)?;
        let s = std::str::from_utf8(b).map_err(|e| format!("string is not valid UTF-8 ({e})"))?;
        self.push_new(Object::Str(s.to_string()))
    }

    fn bytes(&mut self, n: u64) -> R<()> {
        let b = self.take(n)?.to_vec();
        self.push_new(Object::Bytes(b))
    }

    fn push_made(&mut self, made: Made) -> R<()> {
        match made {
            Made::New(o) => self.push_new(o),
            Made::Existing(id) => self.push(id),
        }
    }

    fn append(&mut self, target: ObjId, items: Vec<ObjId>) -> R<()> {
        match &mut self.objects[target] {
            Object::List(v) => v.extend(items),
            Object::Opaque { .. } => {}
            o => return Err(format!("append target is {}, expected a list", o.a_kind())),
        }
        Ok(())
    }

    fn set_items(&mut self, target: ObjId, items: Vec<(ObjId, ObjId)>) -> R<()> {
        match &mut self.objects[target] {
            Object::Dict(v) => v.extend(items),
            Object::Opaque { .. } => {}
            o => return Err(format!("item assignment target is {}, expected a dict", o.a_kind())),
        }
        Ok(())
    }

    fn global_name(&self, id: ObjId) -> Option<(&str, &str)> {
        global_name(&self.objects, id)
    }

    /// A global's qualified name for messages, cut short so that a hostile multi-megabyte name
    /// repeated by memo references cannot multiply memory.
    fn qual(&self, id: ObjId) -> String {
        match self.global_name(id) {
            Some((m, n)) => format!("{}.{}", short(m), short(n)),
            None => self.objects[id].a_kind(),
        }
    }

    /// Pushes a GLOBAL. Module and name are arena strings, so that STACK_GLOBAL on memoised
    /// strings copies nothing.
    fn push_global(&mut self, module: ObjId, name: ObjId) -> R<()> {
        // Python's fix_imports maps Python 2 names (protocols 0-2) back; torch renamed one module.
        let renamed = match self.objects[module] {
            Object::Str(ref m) => match m.as_str() {
                "__builtin__" => Some("builtins"),
                "copy_reg" => Some("copyreg"),
                "torch.tensor" => Some("torch._tensor"),
                _ => None,
            },
            _ => None,
        };
        let module = match renamed {
            Some(r) => self.alloc(Object::Str(r.to_string()))?,
            None => module,
        };
        self.push_new(Object::Global { module, name })
    }

    /// NEWOBJ/OBJ/INST: `cls.__new__(cls, ...)`. Only OrderedDict is understood (it is always
    /// created empty and filled by SETITEMS); anything else is an inert instance.
    fn instantiate(&self, cls: ObjId) -> Object {
        if self.global_name(cls) == Some(("collections", "OrderedDict")) {
            Object::Dict(Vec::new())
        } else {
            Object::Opaque { class: Some(cls) }
        }
    }

    /// REDUCE: `callable(*args)`, for the few callables that are understood. Semantic problems
    /// become `Object::Invalid`; only resource limits are errors here.
    fn call(&mut self, callable: ObjId, args: ObjId, depth: usize) -> R<Made> {
        let callee = match self.global_name(callable) {
            None => Callee::Other,
            Some((module, name)) => classify(module, name),
        };
        let opaque = Made::New(Object::Opaque { class: Some(callable) });
        let n_args = match &self.objects[args] {
            Object::Tuple(v) => Some(v.len()),
            _ => None,
        };
        let arg = |i: usize| match &self.objects[args] {
            Object::Tuple(v) => v[i],
            _ => args,
        };
        let invalid = |m: String| Made::New(Object::Invalid(format!("{}: {m}", self.qual(callable))));
        let bad_arity = |expected: &str| match n_args {
            Some(n) => invalid(format!("{n} arguments, expected {expected}")),
            None => invalid(format!("arguments are {}, expected a tuple", self.objects[args].a_kind())),
        };
        Ok(match callee {
            Callee::Other => opaque,
            // Python 3 pickles an OrderedDict as a call with no arguments followed by SETITEMS,
            // Python 2 (old legacy checkpoints) as a call with a list of [key, value] lists.
            Callee::OrderedDict if n_args == Some(0) => Made::New(Object::Dict(Vec::new())),
            Callee::OrderedDict if n_args == Some(1) => {
                let items = arg(0);
                self.ordered_dict_from(items, callable)?
            }
            Callee::OrderedDict => opaque,
            Callee::RebuildTensor(version) => {
                let (arity, text): (&[usize], &str) = match version {
                    1 => (&[4], "4"),
                    2 => (&[6, 7], "6 or 7"),
                    _ => (&[7, 8], "7 or 8"),
                };
                match n_args {
                    Some(n) if arity.contains(&n) => {
                        let a: Vec<ObjId> = (0..n.min(7)).map(arg).collect();
                        match self.rebuild_tensor(&a, version == 3) {
                            Ok(meta) => Made::New(Object::Tensor(meta)),
                            Err(RebuildError::Pass(id)) => Made::Existing(id),
                            Err(RebuildError::Msg(m)) => invalid(m),
                        }
                    }
                    _ => bad_arity(text),
                }
            }
            Callee::RebuildParameter(want) => match n_args {
                Some(n) if n == want => match &self.objects[arg(0)] {
                    Object::Tensor(_) | Object::Invalid(_) => Made::Existing(arg(0)),
                    o => invalid(format!("data argument is {}, expected a tensor", o.a_kind())),
                },
                _ => bad_arity(if want == 3 { "3" } else { "4" }),
            },
            Callee::FromType => {
                // (func, new_type, args, state): the subclass and its state do not change the data.
                if n_args != Some(4) {
                    return Ok(bad_arity("4 (func, type, args, state)"));
                }
                if depth >= MAX_REBUILD_NESTING {
                    return Ok(invalid(format!("rebuild functions nested more than {MAX_REBUILD_NESTING} deep")));
                }
                let (func, inner) = (arg(0), arg(2));
                let made = self.call(func, inner, depth + 1)?;
                let is_tensor = |o: &Object| matches!(o, Object::Tensor(_) | Object::Invalid(_));
                let ok = match &made {
                    Made::Existing(id) => is_tensor(&self.objects[*id]),
                    Made::New(o) => is_tensor(o),
                };
                if ok {
                    made
                } else {
                    let f = self.qual(func);
                    Made::New(Object::Invalid(format!(
                        "{}: func argument {f} is not a known tensor rebuild function",
                        self.qual(callable)
                    )))
                }
            }
            Callee::UnsupportedRebuild => invalid(
                "unsupported tensor rebuild function (quantized, sparse, nested, meta or \
                 device-specific tensors cannot be read)"
                    .to_string(),
            ),
        })
    }

    /// `OrderedDict(items)`: a dict holding the pairs of a list or tuple of 2-element lists or
    /// tuples, or a dict's entries. The pairs are copied, as Python does, so a later change of
    /// `items` does not show; the copies of all calls together are bounded by the input length.
    /// Other arguments leave the call opaque (Python would fail, or need to run code).
    fn ordered_dict_from(&mut self, items: ObjId, callable: ObjId) -> R<Made> {
        let opaque = Made::New(Object::Opaque { class: Some(callable) });
        let n = match &self.objects[items] {
            Object::Dict(v) => v.len(),
            Object::List(v) | Object::Tuple(v) => v.len(),
            _ => return Ok(opaque),
        };
        if n > self.copy_budget {
            return Err(format!(
                "OrderedDict calls copy more than {} items in total (limit for a pickle of that many bytes)",
                self.data.len()
            ));
        }
        self.copy_budget -= n;
        let pairs = match &self.objects[items] {
            Object::Dict(v) => v.clone(),
            Object::List(v) | Object::Tuple(v) => {
                let mut pairs = Vec::with_capacity(n);
                for &item in v {
                    match &self.objects[item] {
                        Object::List(kv) | Object::Tuple(kv) if kv.len() == 2 => pairs.push((kv[0], kv[1])),
                        _ => return Ok(opaque),
                    }
                }
                pairs
            }
            _ => return Ok(opaque),
        };
        Ok(Made::New(Object::Dict(pairs)))
    }

    /// Validates `(storage, storage_offset, size, stride, requires_grad, hooks, [dtype])`. An
    /// invalid storage argument is passed through as is so that its own message reaches the user.
    fn rebuild_tensor(&self, a: &[ObjId], v3: bool) -> std::result::Result<TensorMeta, RebuildError> {
        let msg = RebuildError::Msg;
        let storage = a[0];
        let storage_dtype = match &self.objects[storage] {
            Object::Storage(s) => s.dtype,
            Object::Invalid(_) => return Err(RebuildError::Pass(storage)),
            o => return Err(msg(format!("storage argument is {}, expected a storage persistent id", o.a_kind()))),
        };
        let offset = match self.objects[a[1]] {
            Object::Int(v) if v >= 0 => v as u64,
            ref o => return Err(msg(format!("storage offset is {}, expected a non-negative int", describe_int(o)))),
        };
        let ndim = self.dims(a[2], "size")?;
        let ndim_stride = self.dims(a[3], "stride")?;
        if ndim != ndim_stride {
            return Err(msg(format!("size has {ndim} dimensions but stride has {ndim_stride}")));
        }
        let dtype = if v3 {
            match self.global_name(a[6]) {
                Some(("torch", n)) => {
                    DType::from_torch_name(n).ok_or_else(|| msg(format!("unsupported dtype torch.{}", short(n))))?
                }
                _ => return Err(msg(format!("dtype argument is {}, expected a torch dtype global", self.qual(a[6])))),
            }
        } else {
            storage_dtype
        };
        Ok(TensorMeta { storage, dtype, offset, size: a[2], stride: a[3] })
    }

    /// Checks that `id` is a tuple of at most MAX_NDIM non-negative ints; returns its length.
    fn dims(&self, id: ObjId, what: &str) -> std::result::Result<usize, RebuildError> {
        let Object::Tuple(items) = &self.objects[id] else {
            return Err(RebuildError::Msg(format!("{what} is {}, expected a tuple", self.objects[id].a_kind())));
        };
        if items.len() > MAX_NDIM {
            return Err(RebuildError::Msg(format!(
                "{what} has {} dimensions (at most {MAX_NDIM} supported)",
                items.len()
            )));
        }
        for (d, &i) in items.iter().enumerate() {
            match self.objects[i] {
                Object::Int(v) if v >= 0 => {}
                ref o => {
                    return Err(RebuildError::Msg(format!(
                        "{what}[{d}] is {}, expected a non-negative int",
                        describe_int(o)
                    )))
                }
            }
        }
        Ok(items.len())
    }

    /// BINPERSID: a storage persistent id (see [`Format`]), or in legacy files a module class.
    fn persistent(&self, pid: ObjId) -> Made {
        let bad = |m: String| Made::New(Object::Invalid(format!("storage persistent id: {m}")));
        let Object::Tuple(t) = &self.objects[pid] else {
            return bad(format!("is {}, expected a tuple", self.objects[pid].a_kind()));
        };
        let tag = |name: &str| match t.first().map(|&i| &self.objects[i]) {
            Some(Object::Str(s)) => s == name,
            Some(Object::Bytes(b)) => b == name.as_bytes(),
            _ => false,
        };
        if self.format == Format::Legacy && tag("module") {
            // torch.load returns the class itself (after comparing its source, which is
            // irrelevant to data): keep the class global, inert.
            return match t.len() {
                4 => Made::Existing(t[1]),
                n => Made::New(Object::Invalid(format!("module persistent id has {n} fields, expected 4"))),
            };
        }
        if !tag("storage") {
            return bad("does not start with 'storage'".to_string());
        }
        let fields = match self.format {
            Format::Zip => 5,
            Format::Legacy => 6,
        };
        if t.len() != fields {
            let which = if self.format == Format::Zip { "zip" } else { "legacy" };
            return bad(format!("has {} fields, expected {fields} in a {which} checkpoint", t.len()));
        }
        let dtype = match self.global_name(t[1]) {
            Some((m, "UntypedStorage")) if m == "torch" || m == "torch.storage" => DType::U8,
            // torch maps storage classes by name; old files name them under torch.cuda too.
            Some((m, n)) if m == "torch" || m.starts_with("torch.") => match DType::from_storage_class(n) {
                Some(d) => d,
                None => return bad(format!("unsupported storage type {}.{}", short(m), short(n))),
            },
            Some(_) => return bad(format!("storage type {} is not a torch storage class", self.qual(t[1]))),
            None => return bad(format!("storage type is {}, expected a global", self.objects[t[1]].a_kind())),
        };
        if !matches!(self.objects[t[2]], Object::Str(_)) {
            return bad(format!("key is {}, expected a str", self.objects[t[2]].a_kind()));
        }
        if !matches!(self.objects[t[3]], Object::Str(_) | Object::Bytes(_)) {
            return bad(format!("location is {}, expected a str", self.objects[t[3]].a_kind()));
        }
        let count = |id: ObjId| match self.objects[id] {
            Object::Int(v) if v >= 0 => Ok(v as u64),
            ref o => Err(describe_int(o)),
        };
        let numel = match count(t[4]) {
            Ok(n) => n,
            Err(d) => return bad(format!("numel is {d}, expected a non-negative int")),
        };
        let view = match t.get(5).map(|&v| (v, &self.objects[v])) {
            None | Some((_, Object::None)) => None,
            Some((_, Object::Tuple(v))) if v.len() == 3 => {
                if !matches!(self.objects[v[0]], Object::Str(_)) {
                    return bad(format!("view key is {}, expected a str", self.objects[v[0]].a_kind()));
                }
                match (count(v[1]), count(v[2])) {
                    (Ok(offset), Ok(n)) => Some(StorageView { key: v[0], offset, numel: n }),
                    (Err(d), _) => return bad(format!("view offset is {d}, expected a non-negative int")),
                    (_, Err(d)) => return bad(format!("view size is {d}, expected a non-negative int")),
                }
            }
            Some((_, o)) => {
                return bad(format!("view metadata is {}, expected None or a (key, offset, size) tuple", o.a_kind()))
            }
        };
        Made::New(Object::Storage(Storage { key: t[2], dtype, numel, view }))
    }
}

/// The callables REDUCE understands, by exact module and name.
enum Callee {
    OrderedDict,
    /// `torch._utils._rebuild_tensor` (1), `_v2` (2) or `_v3` (3).
    RebuildTensor(u8),
    /// `_rebuild_parameter` (3 arguments) or `_rebuild_parameter_with_state` (4).
    RebuildParameter(usize),
    /// `torch._tensor._rebuild_from_type[_v2]`.
    FromType,
    /// Another torch `_rebuild*` function: a tensor this reader cannot represent.
    UnsupportedRebuild,
    Other,
}

fn classify(module: &str, name: &str) -> Callee {
    match (module, name) {
        ("collections", "OrderedDict") => Callee::OrderedDict,
        ("torch._utils", "_rebuild_tensor") => Callee::RebuildTensor(1),
        ("torch._utils", "_rebuild_tensor_v2") => Callee::RebuildTensor(2),
        ("torch._utils", "_rebuild_tensor_v3") => Callee::RebuildTensor(3),
        ("torch._utils", "_rebuild_parameter") => Callee::RebuildParameter(3),
        ("torch._utils", "_rebuild_parameter_with_state") => Callee::RebuildParameter(4),
        ("torch._tensor", "_rebuild_from_type" | "_rebuild_from_type_v2") => Callee::FromType,
        (m, n) if (m == "torch" || m.starts_with("torch.")) && n.starts_with("_rebuild") => Callee::UnsupportedRebuild,
        _ => Callee::Other,
    }
}

fn global_name(objects: &[Object], id: ObjId) -> Option<(&str, &str)> {
    match &objects[id] {
        Object::Global { module, name } => match (&objects[*module], &objects[*name]) {
            (Object::Str(m), Object::Str(n)) => Some((m, n)),
            _ => None,
        },
        _ => None,
    }
}

/// At most 100 characters of `s`, for messages, with control and non-printing characters escaped
/// (a hostile global name cannot drive the terminal).
fn short(s: &str) -> String {
    let q = quoted(s, 100);
    q[1..q.len() - 1].to_string()
}

enum RebuildError {
    Msg(String),
    Pass(ObjId),
}

fn describe_int(o: &Object) -> String {
    match o {
        Object::Int(v) => v.to_string(),
        Object::BigInt(_) => "an integer outside the 64-bit range".to_string(),
        o => o.a_kind(),
    }
}

fn pairs(items: Vec<ObjId>) -> R<Vec<(ObjId, ObjId)>> {
    if !items.len().is_multiple_of(2) {
        return Err(format!("odd number of items ({}) for key/value pairs", items.len()));
    }
    Ok(items.chunks_exact(2).map(|c| (c[0], c[1])).collect())
}

fn trim(b: &[u8]) -> &[u8] {
    let start = b.iter().position(|c| !c.is_ascii_whitespace()).unwrap_or(b.len());
    let end = b.iter().rposition(|c| !c.is_ascii_whitespace()).map_or(start, |e| e + 1);
    &b[start..end]
}

fn utf8(b: &[u8], what: &str) -> R<String> {
    std::str::from_utf8(b).map(str::to_string).map_err(|_| format!("{what} is not valid UTF-8"))
}

fn str_or_bytes(b: Vec<u8>) -> Object {
    match String::from_utf8(b) {
        Ok(s) => Object::Str(s),
        Err(e) => Object::Bytes(e.into_bytes()),
    }
}

/// An int object: [`Object::Int`] in the i64 range, else [`Object::BigInt`] with the value
/// when it is known (`None`: beyond 128 bits).
fn int_object(v: Option<i128>) -> Object {
    match v {
        Some(v) => i64::try_from(v).map(Object::Int).unwrap_or(Object::BigInt(Some(v))),
        None => Object::BigInt(None),
    }
}

/// A decimal integer (protocol 0 INT/LONG text).
fn parse_int(t: &[u8]) -> R<Object> {
    let (neg, digits) = match t.first() {
        Some(b'-') => (true, &t[1..]),
        Some(b'+') => (false, &t[1..]),
        _ => (false, t),
    };
    if digits.is_empty() || !digits.iter().all(u8::is_ascii_digit) {
        return Err(format!("{} is not a decimal integer", quoted(&String::from_utf8_lossy(t), 40)));
    }
    let mut v: Option<i128> = Some(0);
    for &d in digits {
        v = v.and_then(|v| v.checked_mul(10)).and_then(|v| v.checked_add((d - b'0') as i128));
        if v.is_none() {
            break;
        }
    }
    // A non-negative i128 always negates.
    Ok(int_object(if neg { v.map(|v| -v) } else { v }))
}

fn parse_index(line: &[u8]) -> R<u64> {
    match parse_int(trim(line))? {
        Object::Int(v) if v >= 0 => Ok(v as u64),
        _ => Err(format!("{} is not a valid memo index", quoted(&String::from_utf8_lossy(line), 40))),
    }
}

/// LONG1/LONG4 payload: little-endian two's complement.
fn int_from_le(b: &[u8]) -> Object {
    if b.is_empty() {
        return Object::Int(0);
    }
    let neg = b[b.len() - 1] & 0x80 != 0;
    // Strip sign-extension bytes; what remains must fit in 16 bytes to keep the value.
    let fill = if neg { 0xFF } else { 0x00 };
    let mut n = b.len();
    while n > 1 && b[n - 1] == fill && (b[n - 2] & 0x80 != 0) == neg {
        n -= 1;
    }
    if n > 16 {
        return Object::BigInt(None);
    }
    let mut a = [fill; 16];
    a[..n].copy_from_slice(&b[..n]);
    int_object(Some(i128::from_le_bytes(a)))
}

/// STRING's argument: a Python bytes repr between matching quotes.
fn unquote(line: &[u8]) -> R<&[u8]> {
    // Python strips only the trailing newline; tolerate a CR from text-mode writers.
    let line = line.strip_suffix(b"\r").unwrap_or(line);
    if line.len() >= 2 && line[0] == line[line.len() - 1] && (line[0] == b'\'' || line[0] == b'"') {
        Ok(&line[1..line.len() - 1])
    } else {
        Err("the STRING argument must be quoted".to_string())
    }
}

/// Python's `codecs.escape_decode`: backslash escapes of a bytes literal. Unknown escapes keep
/// the backslash, as Python does.
fn escape_decode(s: &[u8]) -> Vec<u8> {
    let mut out = Vec::with_capacity(s.len());
    let mut i = 0;
    while i < s.len() {
        let c = s[i];
        i += 1;
        if c != b'\\' || i >= s.len() {
            out.push(c);
            continue;
        }
        let e = s[i];
        i += 1;
        match e {
            b'\n' => {}
            b'\\' | b'\'' | b'"' => out.push(e),
            b'a' => out.push(7),
            b'b' => out.push(8),
            b'f' => out.push(12),
            b'n' => out.push(b'\n'),
            b'r' => out.push(b'\r'),
            b't' => out.push(b'\t'),
            b'v' => out.push(11),
            b'0'..=b'7' => {
                let mut v = (e - b'0') as u32;
                let mut k = 0;
                while k < 2 && i < s.len() && (b'0'..=b'7').contains(&s[i]) {
                    v = v * 8 + (s[i] - b'0') as u32;
                    i += 1;
                    k += 1;
                }
                out.push(v as u8);
            }
            b'x' if i + 2 <= s.len() && s[i].is_ascii_hexdigit() && s[i + 1].is_ascii_hexdigit() => {
                out.push((hex(s[i]) << 4) | hex(s[i + 1]));
                i += 2;
            }
            _ => {
                out.push(b'\\');
                out.push(e);
            }
        }
    }
    out
}

fn hex(c: u8) -> u8 {
    match c {
        b'0'..=b'9' => c - b'0',
        b'a'..=b'f' => c - b'a' + 10,
        _ => c - b'A' + 10,
    }
}

/// Python's `raw_unicode_escape` decoding (UNICODE's argument): bytes are Latin-1 code points,
/// except `\uXXXX` and `\UXXXXXXXX` after an odd number of backslashes.
fn raw_unicode_escape_decode(s: &[u8]) -> R<String> {
    let mut out = String::with_capacity(s.len());
    let mut i = 0;
    while i < s.len() {
        if s[i] != b'\\' {
            out.push(s[i] as char);
            i += 1;
            continue;
        }
        let run_start = i;
        while i < s.len() && s[i] == b'\\' {
            i += 1;
        }
        let run = i - run_start;
        let escape = run % 2 == 1 && i < s.len() && (s[i] == b'u' || s[i] == b'U');
        let literal = if escape { run - 1 } else { run };
        out.extend(std::iter::repeat_n('\\', literal));
        if !escape {
            continue;
        }
        let n = if s[i] == b'u' { 4 } else { 8 };
        let digits = s
            .get(i + 1..i + 1 + n)
            .filter(|d| d.iter().all(u8::is_ascii_hexdigit))
            .ok_or_else(|| format!("truncated \\{} escape in UNICODE text", s[i] as char))?;
        let v = digits.iter().fold(0u32, |a, &d| (a << 4) | hex(d) as u32);
        let c = char::from_u32(v).ok_or_else(|| format!("\\u escape 0x{v:x} is not a Unicode scalar value"))?;
        out.push(c);
        i += 1 + n;
    }
    Ok(out)
}

/// The unpickler's own tests: Python's pickles of every protocol, hostile memo references and
/// nesting, and fuzzing. Whole-checkpoint tests are in tests/weights_torch.rs.
#[cfg(test)]
mod tests {
    use super::*;

    use std::path::{Path, PathBuf};
    use std::time::{Duration, Instant};

    use proptest::prelude::*;
    use serde_json::{json, Value};

    fn fixture_dir() -> PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/weights/torch_io")
    }

    fn read(path: &Path) -> Vec<u8> {
        std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
    }

    fn unpickle(data: &[u8], source: &str) -> Result<Pickle> {
        unpickle_in(data, source, "pickle", Format::Zip)
    }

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
        fn mark(self) -> P {
            self.op(b'(')
        }
        fn s(self, s: &str) -> P {
            let mut p = self.op(b'X');
            p.0.extend((s.len() as u32).to_le_bytes());
            p.0.extend_from_slice(s.as_bytes());
            p
        }
        fn put(self, i: u8) -> P {
            self.op(b'q').op(i)
        }
        fn get(self, i: u8) -> P {
            self.op(b'h').op(i)
        }
        fn stop(self) -> Vec<u8> {
            self.op(b'.').0
        }
    }

    fn canon(p: &Pickle, id: ObjId, depth: usize) -> Value {
        assert!(depth < 64, "unexpectedly deep");
        let all = |v: &[ObjId]| Value::Array(v.iter().map(|&i| canon(p, i, depth + 1)).collect());
        match p.get(id) {
            Object::None => json!({"none": true}),
            Object::Bool(b) => json!({"bool": b}),
            Object::Int(v) => json!({"int": v.to_string()}),
            Object::BigInt(_) => json!({"bigint": true}),
            Object::Float(f) => json!({"float": format!("{:016x}", f.to_bits())}),
            Object::Str(s) => json!({"str": s}),
            Object::Bytes(b) => {
                json!({"bytes": b.iter().map(|x| format!("{x:02x}")).collect::<String>()})
            }
            Object::List(v) => json!({"list": all(v)}),
            Object::Tuple(v) => json!({"tuple": all(v)}),
            Object::Set(v) => json!({"set": all(v)}),
            Object::FrozenSet(v) => json!({"frozenset": all(v)}),
            Object::Dict(v) => {
                json!({"dict": v.iter().map(|&(k, x)| json!([canon(p, k, depth + 1), canon(p, x, depth + 1)])).collect::<Vec<_>>()})
            }
            Object::Opaque { class: Some(c) } => match global_name(&p.objects, *c) {
                Some((m, n)) => json!({"opaque": format!("{m}.{n}")}),
                None => json!({"opaque": "?"}),
            },
            other => json!({"other": other.kind()}),
        }
    }

    #[test]
    fn unpickler_matches_python_for_protocols_0_to_5() {
        let exp: Value = serde_json::from_slice(&read(&fixture_dir().join("values.json"))).unwrap();
        let exp = exp.as_object().unwrap();
        assert_eq!(exp.len(), 6);
        for (file, want) in exp {
            let data = read(&fixture_dir().join(file));
            let p = unpickle(&data, file).unwrap_or_else(|e| panic!("{e}"));
            let got = canon(&p, p.root(), 0);
            if &got != want {
                let (g, w) = (got.as_object().unwrap(), want.as_object().unwrap());
                let gd = g["dict"].as_array().unwrap();
                let wd = w["dict"].as_array().unwrap();
                for (a, b) in gd.iter().zip(wd) {
                    assert_eq!(a, b, "{file}");
                }
                panic!("{file}: differs");
            }
            // Linear memory: never more objects than twice the input (plus a constant).
            assert!(p.objects.len() <= 2 * data.len() + 64);
        }
    }

    #[test]
    fn big_ints_keep_their_value_up_to_128_bits() {
        // Python's pickles of the legacy magic number with protocols 0 and 2.
        let magic = 0x1950_a86a_20f9_469c_fc6c_i128;
        let p = unpickle(b"L119547037146038801333356L\n.", "t").unwrap();
        assert_eq!(p.get(p.root()), &Object::BigInt(Some(magic)));
        let p = unpickle(b"\x80\x02\x8a\x0a\x6c\xfc\x9c\x46\xf9\x20\x6a\xa8\x50\x19.", "t").unwrap();
        assert_eq!(p.get(p.root()), &Object::BigInt(Some(magic)));
        assert_eq!(p.end(), 15);
        // -(2**100) (LONG1, 13 bytes), and 2**200 beyond 128 bits, as text and binary.
        let p = unpickle(b"\x80\x02\x8a\x0d\x00\x00\x00\x00\x00\x00\x00\x00\x00\x00\x00\x00\xf0.", "t").unwrap();
        assert_eq!(p.get(p.root()), &Object::BigInt(Some(-(1i128 << 100))));
        let text = format!("L{}L\n.", "1".repeat(61));
        let p = unpickle(text.as_bytes(), "t").unwrap();
        assert_eq!(p.get(p.root()), &Object::BigInt(None));
        let mut long4 = b"\x80\x02\x8b\x1a\x00\x00\x00".to_vec();
        long4.extend([0u8; 25]);
        long4.extend([1u8, b'.']);
        let p = unpickle(&long4, "t").unwrap();
        assert_eq!(p.get(p.root()), &Object::BigInt(None));
        // In range: still Int, whatever the encoding width.
        let p = unpickle(b"\x80\x02\x8a\x0a\xff\xff\xff\xff\xff\xff\xff\xff\xff\xff.", "t").unwrap();
        assert_eq!(p.get(p.root()), &Object::Int(-1));
    }

    #[test]
    fn python2_ordered_dict_items_are_copied() {
        let global = |p: P| {
            let mut p = p.op(b'c');
            p.0.extend_from_slice(b"collections\nOrderedDict\n");
            p
        };
        // OrderedDict([['a', 1], ('b', 2)]); the items list is changed afterwards (APPEND), which
        // the dict must not see.
        let p = global(P::new()).put(0).op(b']').put(1).mark().mark().s("a").op(b'K').op(1).op(b'l');
        let p = p.s("b").op(b'K').op(2).op(0x86).op(b'e').op(0x85).op(b'R').put(2).op(b'0');
        let pkl = p.get(1).mark().s("c").op(b'K').op(3).op(b'l').op(b'a').op(b'0').get(2).stop();
        let r = unpickle(&pkl, "t").unwrap();
        let Object::Dict(entries) = r.get(r.root()) else { panic!("{:?}", r.get(r.root())) };
        let keys: Vec<_> = entries.iter().map(|&(k, _)| r.as_str(k).unwrap()).collect();
        assert_eq!(keys, ["a", "b"]);
        assert_eq!(r.get(entries[1].1), &Object::Int(2));
        // OrderedDict({...}) copies a dict's entries; anything else stays opaque.
        let pkl = global(P::new()).op(b'}').mark().s("x").op(b'N').op(b'u').op(0x85).op(b'R').stop();
        let r = unpickle(&pkl, "t").unwrap();
        assert!(matches!(r.get(r.root()), Object::Dict(e) if e.len() == 1));
        // OrderedDict([1]), OrderedDict([[1, 2, 3]]), OrderedDict(5).
        for arg in [&b"](K\x01e\x85"[..], b"]((K\x01K\x02K\x03le\x85", b"K\x05\x85"] {
            let pkl = global(P::new()).0.into_iter().chain(arg.iter().copied()).chain(*b"R.").collect::<Vec<u8>>();
            let r = unpickle(&pkl, "t").unwrap();
            assert!(matches!(r.get(r.root()), Object::Opaque { .. }), "{:?}", r.get(r.root()));
        }
    }

    #[test]
    fn persistent_ids_follow_the_format() {
        // ('storage', torch.FloatStorage, 'k', 'cpu', 6[, view]) and ('module', cls, file, src).
        let pid = |fields: &[u8]| {
            let mut v =
                b"\x80\x02(X\x07\x00\x00\x00storagectorch\nFloatStorage\nX\x01\x00\x00\x00kX\x03\x00\x00\x00cpuK\x06"
                    .to_vec();
            v.extend_from_slice(fields);
            v.extend_from_slice(b"tQ.");
            v
        };
        let zip = unpickle_in(&pid(b""), "t", "p", Format::Zip).unwrap();
        assert!(matches!(zip.get(zip.root()), Object::Storage(Storage { numel: 6, view: None, .. })));
        let legacy = unpickle_in(&pid(b""), "t", "p", Format::Legacy).unwrap();
        assert!(
            matches!(legacy.get(legacy.root()), Object::Invalid(m) if m.contains("has 5 fields, expected 6 in a legacy"))
        );
        let legacy = unpickle_in(&pid(b"N"), "t", "p", Format::Legacy).unwrap();
        assert!(matches!(legacy.get(legacy.root()), Object::Storage(Storage { view: None, .. })));
        let zip = unpickle_in(&pid(b"N"), "t", "p", Format::Zip).unwrap();
        assert!(matches!(zip.get(zip.root()), Object::Invalid(m) if m.contains("has 6 fields, expected 5 in a zip")));
        let v = unpickle_in(&pid(b"(X\x01\x00\x00\x00vK\x02K\x03t"), "t", "p", Format::Legacy).unwrap();
        let Object::Storage(Storage { view: Some(view), .. }) = v.get(v.root()) else {
            panic!("{:?}", v.get(v.root()))
        };
        assert_eq!((v.as_str(view.key), view.offset, view.numel), (Some("v"), 2, 3));
        let bad = unpickle_in(&pid(b"(X\x01\x00\x00\x00vJ\xff\xff\xff\xffK\x03t"), "t", "p", Format::Legacy).unwrap();
        assert!(matches!(bad.get(bad.root()), Object::Invalid(m) if m.contains("view offset is -1")));
        // A module class saved with a whole module stands for the class global.
        let module = b"\x80\x02(X\x06\x00\x00\x00modulectorch.nn\nLinear\nX\x01\x00\x00\x00fX\x01\x00\x00\x00stQ.";
        let m = unpickle_in(module, "t", "p", Format::Legacy).unwrap();
        assert_eq!(global_name(&m.objects, m.root()), Some(("torch.nn", "Linear")));
        let m = unpickle_in(module, "t", "p", Format::Zip).unwrap();
        assert!(matches!(m.get(m.root()), Object::Invalid(_)));
    }

    /// The unpickler half of tests/weights_torch.rs `deeply_nested_pickles`.
    #[test]
    fn self_referencing_list() {
        let p = unpickle(b"\x80\x02]q\x00h\x00a.", "t").unwrap();
        assert_eq!(p.get(p.root()), &Object::List(vec![p.root()]));
    }

    /// The unpickler half of tests/weights_torch.rs `memo_reference_bombs`. The billion laughs
    /// are timed in both halves, 1 s each, where one test gave both 2 s together.
    #[test]
    fn memo_reference_bombs() {
        // Billion laughs: level k is a list holding level k-1 ten times, 9 levels deep (10^9
        // leaves if expanded). Memo references cost one index each, so this parses in
        // microseconds with an arena the size of the input.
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
        let parsed = unpickle(&bomb, "t").unwrap();
        assert!(parsed.objects.len() < bomb.len(), "{} objects for {} bytes", parsed.objects.len(), bomb.len());
        assert!(start.elapsed() < Duration::from_secs(1));

        // A multi-megabyte global name referenced by a million REDUCEs copies nothing.
        let long = "x".repeat(1 << 20);
        let mut p = P::new().op(b'}').s("m").put(0).s(&long).put(1).op(0x93).put(2).op(b']').put(3).mark();
        for _ in 0..200_000 {
            p = p.get(2).op(b')').op(b'R');
        }
        let pkl = p.op(b'e').op(b'0').stop();
        let start = Instant::now();
        unpickle(&pkl, "t").unwrap();
        assert!(start.elapsed() < Duration::from_secs(2));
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
            let _ = unpickle(&data, "fuzz");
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
            let _ = unpickle(&pkl, "fuzz");
        }
    }
}
