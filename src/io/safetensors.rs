//! Reading and writing safetensors files (weights, features, score dumps) through the `safetensors`
//! crate, with values widened to f64 on read.

use std::collections::{BTreeMap, HashMap};

use safetensors::tensor::{Dtype, SafeTensorError, SafeTensors, TensorView};

use crate::core::error::{quoted_name, Error, Result};
use crate::core::tensor::Tensor;

/// The tensors of a safetensors file (widened to f64) and its `__metadata__` strings.
#[derive(Debug, Clone)]
pub struct SafetensorsContents {
    /// The tensors by name, with their shapes, values row-major.
    pub tensors: BTreeMap<String, Tensor>,
    /// The header's `__metadata__` map (empty when the file has none).
    pub metadata: HashMap<String, String>,
}

/// True when `bytes` start like a safetensors file (8-byte little-endian header length, then `{`).
pub fn looks_like_safetensors(bytes: &[u8]) -> bool {
    if bytes.len() < 9 {
        return false;
    }
    let n = u64::from_le_bytes(bytes[..8].try_into().unwrap());
    n >= 2 && n <= (bytes.len() as u64 - 8) && bytes[8] == b'{'
}

/// The most values a file may hold in all its tensors together: 64 Mi values, 512 MiB once
/// widened to f64 (a 9-stage D = 256 matcher has 12 M weights; 8192 keypoints' features 1.1 M).
/// A one-byte dtype widens eightfold, so this, not the file size, bounds the memory of a read.
pub const MAX_VALUES: u64 = 64 << 20;

/// The format's limit on the JSON header (the `safetensors` crate refuses larger ones).
const MAX_HEADER_BYTES: u64 = 100_000_000;

/// Parses a safetensors file. Integer, boolean and float tensors are widened to f64 (exact for all
/// but 64-bit integers beyond 2^53, which are rejected). The layout is checked first
/// ([`check_layout`]), so a truncated or inconsistent file gets an error naming the tensor.
pub fn read_safetensors(bytes: &[u8], source: &str) -> Result<SafetensorsContents> {
    check_layout(bytes, source)?;
    let invalid =
        |e: SafeTensorError| Error::format_with_source(source, format!("not a valid safetensors file: {e}"), e);
    let st = SafeTensors::deserialize(bytes).map_err(invalid)?;
    let (_, meta) = SafeTensors::read_metadata(bytes).map_err(invalid)?;
    let metadata = meta.metadata().clone().unwrap_or_default();
    let mut tensors = BTreeMap::new();
    for (name, view) in st.iter() {
        let data = widen(&view).map_err(|m| Error::format(source, format!("tensor {}: {m}", quoted_name(name))))?;
        tensors.insert(name.to_string(), Tensor::new(view.shape().to_vec(), data));
    }
    Ok(SafetensorsContents { tensors, metadata })
}

/// Checks a safetensors file's layout, with messages that name what is wrong: the 8-byte header
/// length against the file's size (a truncated file says so), the JSON header, and for every
/// tensor its dtype, its shape, and its `data_offsets` against its element count and the data
/// that follows the header; all tensors together hold at most [`MAX_VALUES`] values. (The
/// `safetensors` crate then checks the rest, such as the tensors tiling the data exactly.)
pub fn check_layout(bytes: &[u8], source: &str) -> Result<()> {
    let bad = |m: String| Error::format(source, m);
    if bytes.len() < 8 {
        return Err(bad(format!(
            "{} bytes: too short for a safetensors file (an 8-byte header length, then a JSON header)",
            bytes.len()
        )));
    }
    let n = u64::from_le_bytes(bytes[..8].try_into().expect("8 bytes"));
    let rest = bytes.len() as u64 - 8;
    if n > MAX_HEADER_BYTES {
        return Err(bad(format!("the header length is {n} bytes, beyond the format's limit of {MAX_HEADER_BYTES}")));
    }
    if n > rest {
        return Err(bad(format!(
            "truncated: the header length says {n} bytes, but only {rest} bytes follow it (file of {} bytes)",
            bytes.len()
        )));
    }
    let header: serde_json::Value = serde_json::from_slice(&bytes[8..8 + n as usize])
        .map_err(|e| Error::format_with_source(source, format!("the JSON header is not valid: {e}"), e))?;
    let serde_json::Value::Object(entries) = header else {
        return Err(bad("the JSON header is not an object of tensors".into()));
    };
    let data_len = rest - n;
    let mut values = 0u64;
    for (name, entry) in &entries {
        if name == "__metadata__" {
            let ok = entry.as_object().is_some_and(|m| m.values().all(|v| v.is_string()));
            if !ok {
                return Err(bad("__metadata__ is not an object of strings".into()));
            }
            continue;
        }
        let what = |m: &str| bad(format!("tensor {}: {m}", quoted_name(name)));
        let dtype = entry.get("dtype").and_then(|d| d.as_str()).ok_or_else(|| what("no \"dtype\" string"))?;
        let size = dtype_size(dtype).map_err(|m| what(&m))?;
        let shape = entry
            .get("shape")
            .and_then(|s| s.as_array())
            .and_then(|s| s.iter().map(|d| d.as_u64()).collect::<Option<Vec<u64>>>())
            .ok_or_else(|| what("\"shape\" is not an array of non-negative integers"))?;
        let offsets = entry
            .get("data_offsets")
            .and_then(|s| s.as_array())
            .and_then(|s| s.iter().map(|d| d.as_u64()).collect::<Option<Vec<u64>>>())
            .filter(|o| o.len() == 2 && o[0] <= o[1])
            .ok_or_else(|| what("\"data_offsets\" is not [begin, end] with begin ≤ end"))?;
        let count = shape.iter().try_fold(1u64, |acc, &d| acc.checked_mul(d));
        let Some(count) = count.filter(|&c| c <= MAX_VALUES) else {
            return Err(what(&format!("shape {shape:?} holds more than {MAX_VALUES} values")));
        };
        let span = offsets[1] - offsets[0];
        if count * size != span {
            return Err(what(&format!(
                "shape {shape:?} of {dtype} needs {} bytes, but data_offsets {offsets:?} span {span}",
                count * size
            )));
        }
        if offsets[1] > data_len {
            return Err(what(&format!(
                "truncated: its data ends at byte {} of the data section, which holds only {data_len} bytes",
                offsets[1]
            )));
        }
        values += count;
        if values > MAX_VALUES {
            return Err(bad(format!("the tensors hold more than {MAX_VALUES} values together")));
        }
    }
    Ok(())
}

/// Bytes per element of a safetensors dtype name that this reader widens to f64, else why not.
fn dtype_size(name: &str) -> std::result::Result<u64, String> {
    Ok(match name {
        "BOOL" | "U8" | "I8" => 1,
        "I16" | "U16" | "F16" | "BF16" => 2,
        "I32" | "U32" | "F32" => 4,
        "I64" | "U64" | "F64" => 8,
        "F4" | "F6_E2M3" | "F6_E3M2" | "F8_E5M2" | "F8_E4M3" | "F8_E8M0" | "F8_E4M3FNUZ" | "F8_E5M2FNUZ" | "C64" => {
            return Err(format!("dtype {name} is not supported (expected a float, integer or bool dtype)"))
        }
        _ => return Err(format!("unknown dtype {}", quoted_name(name))),
    })
}

fn widen(view: &TensorView<'_>) -> std::result::Result<Vec<f64>, String> {
    let d = view.data();
    macro_rules! conv {
        ($t:ty, $n:expr, $f:expr) => {
            d.chunks_exact($n).map(|c| $f(<$t>::from_le_bytes(c.try_into().unwrap()))).collect()
        };
    }
    Ok(match view.dtype() {
        Dtype::F32 => conv!(f32, 4, |v: f32| v as f64),
        Dtype::F64 => conv!(f64, 8, |v: f64| v),
        Dtype::F16 => conv!(u16, 2, f16_to_f64),
        Dtype::BF16 => conv!(u16, 2, |v: u16| f32::from_bits((v as u32) << 16) as f64),
        Dtype::I8 => d.iter().map(|&v| v as i8 as f64).collect(),
        Dtype::U8 => d.iter().map(|&v| v as f64).collect(),
        Dtype::BOOL => d.iter().map(|&v| (v != 0) as u8 as f64).collect(),
        Dtype::I16 => conv!(i16, 2, |v: i16| v as f64),
        Dtype::U16 => conv!(u16, 2, |v: u16| v as f64),
        Dtype::I32 => conv!(i32, 4, |v: i32| v as f64),
        Dtype::U32 => conv!(u32, 4, |v: u32| v as f64),
        Dtype::I64 => {
            let v: Vec<i64> = conv!(i64, 8, |v: i64| v);
            if v.iter().any(|x| x.unsigned_abs() > (1u64 << 53)) {
                return Err("int64 value beyond 2^53 cannot be represented".into());
            }
            v.into_iter().map(|x| x as f64).collect()
        }
        Dtype::U64 => {
            let v: Vec<u64> = conv!(u64, 8, |v: u64| v);
            if v.iter().any(|&x| x > (1u64 << 53)) {
                return Err("uint64 value beyond 2^53 cannot be represented".into());
            }
            v.into_iter().map(|x| x as f64).collect()
        }
        other => return Err(format!("dtype {other} is not supported (expected a float, integer or bool dtype)")),
    })
}

/// IEEE binary16 → f64 (exact).
pub fn f16_to_f64(h: u16) -> f64 {
    let sign = if h & 0x8000 != 0 { -1.0 } else { 1.0 };
    let exp = ((h >> 10) & 0x1f) as i32;
    let frac = (h & 0x3ff) as f64;
    sign * match exp {
        0 => frac * 2f64.powi(-24),
        31 => {
            if frac == 0.0 {
                f64::INFINITY
            } else {
                f64::NAN
            }
        }
        e => (1.0 + frac / 1024.0) * 2f64.powi(e - 15),
    }
}

/// One tensor to write: dtype, shape and little-endian bytes.
pub struct OwnedTensor {
    /// Element type as written to the header.
    pub dtype: Dtype,
    /// Dimensions, outermost first.
    pub shape: Vec<usize>,
    /// The elements in row-major order, little-endian, `dtype`'s size each.
    pub bytes: Vec<u8>,
}

impl OwnedTensor {
    /// An F32 tensor of `shape` from its values in row-major order.
    pub fn f32(shape: Vec<usize>, values: impl IntoIterator<Item = f32>) -> Self {
        let bytes = values.into_iter().flat_map(|v| v.to_le_bytes()).collect();
        OwnedTensor { dtype: Dtype::F32, shape, bytes }
    }
    /// An F64 tensor of `shape` from its values in row-major order.
    pub fn f64(shape: Vec<usize>, values: impl IntoIterator<Item = f64>) -> Self {
        let bytes = values.into_iter().flat_map(|v| v.to_le_bytes()).collect();
        OwnedTensor { dtype: Dtype::F64, shape, bytes }
    }
    /// An I64 tensor of `shape` from its values in row-major order.
    pub fn i64(shape: Vec<usize>, values: impl IntoIterator<Item = i64>) -> Self {
        let bytes = values.into_iter().flat_map(|v| v.to_le_bytes()).collect();
        OwnedTensor { dtype: Dtype::I64, shape, bytes }
    }
}

/// Serialises tensors (sorted by name, as the format requires) and optional metadata.
///
/// The bytes depend only on the tensors and the metadata's contents: the JSON header is written
/// with its keys (tensor names, `__metadata__` and the metadata's own keys) in sorted order. The
/// `safetensors` crate writes the metadata map in `HashMap` order, which changes from one process
/// (and one map) to the next, so one checkpoint converted twice gave files, and weights hashes,
/// that differed in the header alone.
pub fn write_safetensors(
    tensors: Vec<(String, OwnedTensor)>,
    metadata: Option<HashMap<String, String>>,
) -> Result<Vec<u8>> {
    let mut views = Vec::with_capacity(tensors.len());
    for (name, t) in &tensors {
        let v = TensorView::new(t.dtype, t.shape.clone(), &t.bytes)
            .map_err(|e| Error::format_with_source("<output>", format!("tensor '{name}': {e}"), e))?;
        views.push((name.clone(), v));
    }
    let bytes = safetensors::tensor::serialize(views, metadata)
        .map_err(|e| Error::format_with_source("<output>", format!("cannot serialise safetensors: {e}"), e))?;
    sort_header(bytes)
}

/// Rewrites a serialised file's JSON header with sorted keys (re-padded with spaces to a multiple
/// of 8 bytes, as the format's writers do); the tensor bytes and their offsets are unchanged.
fn sort_header(bytes: Vec<u8>) -> Result<Vec<u8>> {
    let bad = |e: serde_json::Error| {
        Error::format_with_source("<output>", format!("cannot sort the safetensors header: {e}"), e)
    };
    let n = u64::from_le_bytes(bytes[..8].try_into().expect("8 bytes")) as usize;
    let mut header: BTreeMap<String, serde_json::Value> = serde_json::from_slice(&bytes[8..8 + n]).map_err(bad)?;
    if let Some(meta) = header.get_mut("__metadata__") {
        let sorted: BTreeMap<String, serde_json::Value> = serde_json::from_value(meta.take()).map_err(bad)?;
        *meta = serde_json::to_value(sorted).map_err(bad)?;
    }
    let mut text = serde_json::to_vec(&header).map_err(bad)?;
    text.resize(text.len().next_multiple_of(8), b' ');
    let mut out = Vec::with_capacity(8 + text.len() + bytes.len() - 8 - n);
    out.extend_from_slice(&(text.len() as u64).to_le_bytes());
    out.extend_from_slice(&text);
    out.extend_from_slice(&bytes[8 + n..]);
    Ok(out)
}
