//! The attentional graph neural network (models/superglue/attention_gnn.py).
//!
//! `num_stages` × (self layer, cross layer); layer `l` of the state dict is
//! `attention_gnn.layers.{l}.module.*`, self layers at even `l`, cross layers at odd `l`. One
//! module per layer is shared by both images. A layer updates descriptors `x (D, N)` from a source
//! set `src (D, M)` (itself for self layers, the other image for cross layers):
//!
//! ```text
//! q = W_q x + b_q,  k = W_k src + b_k,  v = W_v src + b_v         (1×1 convolutions)
//! m = W_o · attention(q, k, v) + b_o
//! x ← x + FFN([x; m])            or, with use_offset,  x ← x + FFN([x − m; m])
//! FFN = Conv(2D→2D) → ReLU → BatchNorm → Conv(2D→D)
//! ```
//!
//! The cross layer is sequential, as OpenGlue's `DescriptorsCrossAttention`: image 0 is updated
//! first, then image 1 attends to the *updated* image 0.

use ndarray::Array2;

use crate::core::error::Result;
use crate::core::real::Real;
use crate::core::tensor::StateDict;
use crate::nn::attention::{Attention, AttentionKind};
use crate::nn::layers::{matrix_from, Conv1x1, FeedForward};

/// One message-passing layer (OpenGlue's `ResidualAttentionMessagePropagation`).
#[derive(Debug, Clone)]
pub struct MessageLayer<T> {
    /// `W_q, b_q`: `(D, D)` query projection (`mha.in_proj_q`).
    pub in_proj_q: Conv1x1<T>,
    /// `W_k, b_k`: `(D, D)` key projection (`mha.in_proj_k`).
    pub in_proj_k: Conv1x1<T>,
    /// `W_v, b_v`: `(D, D)` value projection (`mha.in_proj_v`).
    pub in_proj_v: Conv1x1<T>,
    /// `W_o, b_o`: `(D, D)` projection of the concatenated heads (`mha.out_proj`).
    pub out_proj: Conv1x1<T>,
    /// The multi-head attention function (with its FAVOR projection, if any).
    pub attention: Attention<T>,
    /// `FFN` of the module docs, widths `[2D, 2D, D]` (`fc`).
    pub ffn: FeedForward<T>,
    /// Feed `[x − m; m]` instead of `[x; m]` to the FFN.
    pub use_offset: bool,
}

impl<T: Real> MessageLayer<T> {
    /// Loads `{prefix}.mha.*` and `{prefix}.fc.*` for width `d`.
    pub fn load(
        sd: &StateDict,
        prefix: &str,
        d: usize,
        heads: usize,
        kind: AttentionKind,
        use_offset: bool,
    ) -> Result<Self> {
        let conv = |name: &str| Conv1x1::load(sd, &format!("{prefix}.mha.{name}"), d, d);
        let projection = if kind.is_favor() {
            let key = format!("{prefix}.mha.attention_func.projection_matrix");
            let shape = &sd.require(&key)?.shape;
            let feats = shape.first().copied().unwrap_or(0);
            Some(matrix_from(sd, &key, &[feats, d / heads])?)
        } else {
            None
        };
        Ok(MessageLayer {
            in_proj_q: conv("in_proj_q")?,
            in_proj_k: conv("in_proj_k")?,
            in_proj_v: conv("in_proj_v")?,
            out_proj: conv("out_proj")?,
            attention: Attention { kind, heads, projection },
            ffn: FeedForward::load(sd, &format!("{prefix}.fc"), &[2 * d, 2 * d, d])?,
            use_offset,
        })
    }

    /// `x + FFN(cat[x, message(x, src)])`: `x (D, N)`, `src (D, M)` with `M ≥ 1` → `(D, N)`.
    pub fn forward(&self, x: &Array2<T>, src: &Array2<T>) -> Array2<T> {
        let q = self.in_proj_q.forward(x.view());
        let k = self.in_proj_k.forward(src.view());
        let v = self.in_proj_v.forward(src.view());
        let heads_out = self.attention.forward(&q, &k, &v);
        drop((q, k, v));
        let message = self.out_proj.forward(heads_out.view());
        let delta = if self.use_offset {
            let offset = x - &message;
            self.ffn.forward_cat(&[offset.view(), message.view()])
        } else {
            self.ffn.forward_cat(&[x.view(), message.view()])
        };
        delta + x
    }
}

/// The whole GNN: `layers[2s]` is stage `s`'s self layer, `layers[2s + 1]` its cross layer.
#[derive(Debug, Clone)]
pub struct AttentionalGnn<T> {
    /// `2·num_stages` layers, self and cross alternating.
    pub layers: Vec<MessageLayer<T>>,
}

impl<T: Real> AttentionalGnn<T> {
    /// Loads `attention_gnn.layers.{l}.module.*` for `l < 2·num_stages`, width `d`.
    pub fn load(
        sd: &StateDict,
        num_stages: usize,
        d: usize,
        heads: usize,
        kind: AttentionKind,
        use_offset: bool,
    ) -> Result<Self> {
        let layers = (0..2 * num_stages)
            .map(|l| MessageLayer::load(sd, &format!("attention_gnn.layers.{l}.module"), d, heads, kind, use_offset))
            .collect::<Result<_>>()?;
        Ok(AttentionalGnn { layers })
    }

    /// Runs all layers on `(D, N)` and `(D, M)` descriptors (`N, M ≥ 1`).
    pub fn forward(&self, mut desc0: Array2<T>, mut desc1: Array2<T>) -> (Array2<T>, Array2<T>) {
        for (l, layer) in self.layers.iter().enumerate() {
            if l % 2 == 0 {
                let new0 = layer.forward(&desc0, &desc0);
                let new1 = layer.forward(&desc1, &desc1);
                desc0 = new0;
                desc1 = new1;
            } else {
                desc0 = layer.forward(&desc0, &desc1);
                desc1 = layer.forward(&desc1, &desc0);
            }
        }
        (desc0, desc1)
    }
}
