//! A named, dtype-erased tensor as read from a weights file.

use std::collections::BTreeMap;

use crate::core::error::{Error, Result};

/// A dense row-major tensor. Values are widened to f64, which is exact for the f16, bf16, f32 and
/// f64 storages that checkpoints use, so that an f64 matcher sees the stored values unchanged.
#[derive(Debug, Clone, PartialEq)]
pub struct Tensor {
    /// Dimensions, outermost first (PyTorch's `size()`); empty for a scalar.
    pub shape: Vec<usize>,
    /// The `shape.iter().product()` values in row-major (C) order.
    pub data: Vec<f64>,
}

impl Tensor {
    /// A tensor of `shape` holding `data` in row-major order (lengths must agree).
    pub fn new(shape: Vec<usize>, data: Vec<f64>) -> Self {
        debug_assert_eq!(shape.iter().product::<usize>(), data.len());
        Tensor { shape, data }
    }
    /// Number of elements.
    pub fn numel(&self) -> usize {
        self.data.len()
    }
}

/// Parameter and buffer tensors by their PyTorch `state_dict` names.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct StateDict {
    /// Where the tensors came from, used in error messages.
    pub source: String,
    /// The tensors by key, e.g. `attention_gnn.layers.0.module.mha.in_proj_q.weight`.
    pub tensors: BTreeMap<String, Tensor>,
}

impl StateDict {
    /// An empty state dict whose errors name `source`.
    pub fn new(source: impl Into<String>) -> Self {
        StateDict { source: source.into(), tensors: BTreeMap::new() }
    }

    /// The tensor `key`, if present.
    pub fn get(&self, key: &str) -> Option<&Tensor> {
        self.tensors.get(key)
    }

    /// True when the tensor `key` is present.
    pub fn contains(&self, key: &str) -> bool {
        self.tensors.contains_key(key)
    }

    /// The tensor `key`, which must exist and have exactly `shape`.
    pub fn expect(&self, key: &str, shape: &[usize]) -> Result<&Tensor> {
        let t = self.require(key)?;
        if t.shape != shape {
            return Err(Error::Shape {
                source: self.source.clone(),
                key: key.into(),
                expected: format!("{shape:?}"),
                found: t.shape.clone(),
            });
        }
        Ok(t)
    }

    /// The tensor `key`, which must exist (any shape).
    pub fn require(&self, key: &str) -> Result<&Tensor> {
        self.tensors.get(key).ok_or_else(|| Error::MissingTensor { source: self.source.clone(), key: key.into() })
    }

    /// Keep only keys starting with `prefix` and strip it (Lightning stores `superglue.*`).
    pub fn strip_prefix(self, prefix: &str) -> StateDict {
        let tensors =
            self.tensors.into_iter().filter_map(|(k, v)| k.strip_prefix(prefix).map(|s| (s.to_string(), v))).collect();
        StateDict { source: self.source, tensors }
    }
}
