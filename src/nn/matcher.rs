//! The OpenGlue matcher (models/superglue/superglue.py), forward pass top to bottom.
//!
//! Inputs per image: keypoints `(N, 2)` pixel `x, y`, LAFs, responses, descriptors `(N, D)`, image
//! size `[W, H]`. Output: the `(M+1, N+1)` log assignment and the matches extracted from it.
//!
//! ```text
//! 1. kpts_n = 2·kpts / [W − 1, H − 1] − 1
//! 2. side   = [response, geometry(LAF)]                          (features::laf)
//!    pe     = FeedForwardNet([kpts_n; side])                      (D, N)
//! 3. g0, g1 = GNN(desc0ᵀ + pe0, desc1ᵀ + pe1)                     (nn::gnn)
//! 4. g      = linear_proj(g);  residual: g = α·g + (1 − α)·descᵀ, α = sigmoid(mix_coefs)
//! 5. S      = g0ᵀ g1 · D^−½                                       (M, N)
//! 6. log_assignment = Sinkhorn(S, dustbin_score)                  (nn::sinkhorn)
//! ```
//!
//! When either image has no keypoints the network is skipped and step 6 runs on the dustbins only.

use ndarray::{Array1, Array2};

use crate::core::error::{Error, Result};
use crate::core::parallel::{for_each_unit, SharedMut};
use crate::core::real::Real;
use crate::core::tensor::StateDict;
use crate::features::laf::push_side_info;
use crate::features::Features;
use crate::nn::config::{ConfigHints, MatcherConfig, MAX_DUSTBIN_SCORE};
use crate::nn::gnn::AttentionalGnn;
use crate::nn::layers::{Conv1x1, FeedForward, POINT_CHUNK};
use crate::nn::matches::{extract_matches, Matches};
use crate::nn::sinkhorn::log_optimal_transport;
use crate::nn::weights::load_weights;

/// The most keypoints the matcher accepts per image. Self-attention costs `N²·D` per layer, so
/// 32768 keypoints already take minutes.
pub const MAX_KEYPOINTS_PER_IMAGE: usize = 32_768;

/// The most entries `(M+1)·(N+1)` of the log assignment: 2²⁷, a little more than 11585² (8192 ×
/// 16384 fits). The matcher's peak memory grows with this product (measured 616 MB at 8192 × 8192
/// in f32, about 9 bytes per entry), so the limit bounds it to roughly 1.2 GB (2.4 GB in f64).
pub const MAX_ASSIGNMENT_ENTRIES: usize = 1 << 27;

/// An OpenGlue matcher with its weights, computing in `T`.
#[derive(Debug, Clone)]
pub struct OpenGlue<T> {
    /// The configuration the weights were loaded with.
    pub config: MatcherConfig,
    /// The positional encoder of step 2, widths `[3 + geometry, encoder_hidden…, D]`.
    pub positional_encoder: FeedForward<T>,
    /// The attentional GNN of step 3.
    pub gnn: AttentionalGnn<T>,
    /// The `(D, D)` projection of step 4.
    pub linear_proj: Conv1x1<T>,
    /// `sigmoid(mix_coefs)` per channel, when residual mixing is on.
    pub mix_alpha: Option<Array1<T>>,
    /// The learned score of the dustbin row and column (step 6).
    pub dustbin_score: T,
}

/// Everything the matcher computes for one pair.
#[derive(Debug, Clone)]
pub struct MatchOutput<T> {
    /// `(M+1, N+1)`.
    pub log_assignment: Array2<T>,
    /// The matches extracted from it with the config's threshold.
    pub matches: Matches,
}

impl<T: Real> OpenGlue<T> {
    /// Builds the matcher from a state dict with OpenGlue's key names (no `superglue.` prefix).
    pub fn from_state_dict(sd: &StateDict, config: MatcherConfig) -> Result<Self> {
        config.check_keys(sd)?;
        config.check_numbers(&format!("{}: config", sd.source))?;
        check_weight_values(sd)?;
        let d = config.descriptor_dim;
        let mut widths = vec![config.side_info.encoder_input_dim()];
        widths.extend(&config.encoder_hidden);
        widths.push(d);
        let positional_encoder = FeedForward::load(sd, "positional_encoding.encoder", &widths)?;
        let gnn =
            AttentionalGnn::load(sd, config.num_stages, d, config.num_heads, config.attention, config.use_offset)?;
        let linear_proj = Conv1x1::load(sd, "linear_proj", d, d)?;
        let mix_alpha = if config.residual {
            let t = sd.expect("mix_coefs", &[d, 1])?;
            Some(t.data.iter().map(|&v| T::one() / (T::one() + (-T::of(v)).exp())).collect())
        } else {
            None
        };
        let dustbin = sd.require("dustbin_score")?;
        if dustbin.numel() != 1 {
            return Err(Error::Shape {
                source: sd.source.clone(),
                key: "dustbin_score".into(),
                expected: "() (a scalar)".into(),
                found: dustbin.shape.clone(),
            });
        }
        if dustbin.data[0].abs() > MAX_DUSTBIN_SCORE {
            return Err(Error::format(
                sd.source.clone(),
                format!(
                    "tensor 'dustbin_score' is {}; expected a magnitude of at most {MAX_DUSTBIN_SCORE:e} \
                     (a trained model's is of the order of 1)",
                    dustbin.data[0]
                ),
            ));
        }
        let dustbin_score = T::of(dustbin.data[0]);
        Ok(OpenGlue { config, positional_encoder, gnn, linear_proj, mix_alpha, dustbin_score })
    }

    /// Loads a weights file held in memory (safetensors, Lightning `.ckpt` or `.pth`), recovering
    /// the config from its shapes, its stored metadata and `hints`.
    pub fn from_bytes(bytes: &[u8], source: &str, hints: &ConfigHints) -> Result<Self> {
        let w = load_weights(bytes, source)?;
        let config = MatcherConfig::infer(&w.state_dict, w.config.as_ref(), hints)?;
        Self::from_state_dict(&w.state_dict, config)
    }

    /// Log assignment and matches of a pair.
    pub fn match_features(&self, f0: &Features, f1: &Features) -> Result<MatchOutput<T>> {
        let log_assignment = self.log_assignment(f0, f1)?;
        let matches = extract_matches(log_assignment.view(), self.config.match_threshold);
        Ok(MatchOutput { log_assignment, matches })
    }

    /// The `(M+1, N+1)` log assignment of a pair (steps 1–6 of the module docs).
    pub fn log_assignment(&self, f0: &Features, f1: &Features) -> Result<Array2<T>> {
        let d = self.config.descriptor_dim;
        for (name, f) in [("image 0", f0), ("image 1", f1)] {
            f.validate(name)?;
            if f.descriptor_dim != d && !f.is_empty() {
                return Err(Error::mismatch(
                    format!("features of {name}"),
                    format!("descriptors have width {}, but the model expects D = {d}", f.descriptor_dim),
                ));
            }
        }
        let (m, n) = (f0.len(), f1.len());
        let entries = (m + 1).saturating_mul(n + 1);
        if m.max(n) > MAX_KEYPOINTS_PER_IMAGE || entries > MAX_ASSIGNMENT_ENTRIES {
            return Err(Error::invalid(
                "features",
                format!(
                    "image 0 has {m} keypoints and image 1 {n}; the matcher accepts at most {MAX_KEYPOINTS_PER_IMAGE} \
                     per image and (M+1)·(N+1) ≤ {MAX_ASSIGNMENT_ENTRIES} (here {entries}), which bounds its memory \
                     to roughly 1.2 GB; keep fewer keypoints (--max-keypoints)"
                ),
            ));
        }
        let iters = self.config.sinkhorn_iters;
        let reg = T::of(self.config.sinkhorn_reg);
        if m == 0 || n == 0 {
            let empty = Array2::<T>::zeros((m, n));
            return Ok(log_optimal_transport(empty.view(), self.dustbin_score, iters, reg));
        }
        let local0 = self.local_descriptors(f0);
        let local1 = self.local_descriptors(f1);
        let x0 = &local0 + &self.positional_encoding(f0);
        let x1 = &local1 + &self.positional_encoding(f1);
        let (g0, g1) = self.gnn.forward(x0, x1);
        let g0 = self.project(&g0, &local0);
        let g1 = self.project(&g1, &local1);
        let scores = scaled_dot_products(&g0, &g1, T::of((d as f64).powf(-0.5)));
        // An overflow anywhere in the network ends up here as an Inf or NaN score; checking the
        // scores as well as the result means no clamping inside Sinkhorn can hide one.
        if scores.iter().any(|v| !v.is_finite()) {
            return Err(overflow_error::<T>(f0, f1));
        }
        let log_assignment = log_optimal_transport(scores.view(), self.dustbin_score, iters, reg);
        if log_assignment.iter().any(|v| !v.is_finite()) {
            return Err(overflow_error::<T>(f0, f1));
        }
        Ok(log_assignment)
    }

    /// Descriptors `(N, D)` as the `(D, N)` matrix the network works on.
    fn local_descriptors(&self, f: &Features) -> Array2<T> {
        let (n, d) = (f.len(), f.descriptor_dim);
        Array2::from_shape_fn((d, n), |(c, i)| T::of(f.descriptors[i * d + c] as f64))
    }

    /// `FeedForwardNet([normalised xy; response; geometry])`: `(D, N)`.
    pub fn positional_encoding(&self, f: &Features) -> Array2<T> {
        let n = f.len();
        let width = self.config.side_info.encoder_input_dim();
        let (w1, h1) = (T::of(f.image_size[0] as f64 - 1.0), T::of(f.image_size[1] as f64 - 1.0));
        let two = T::of(2.0);
        let mut input = Array2::<T>::zeros((width, n));
        let mut side = Vec::with_capacity(width);
        for i in 0..n {
            let [x, y] = f.keypoints[i];
            input[(0, i)] = two * T::of(x as f64) / w1 - T::one();
            input[(1, i)] = two * T::of(y as f64) / h1 - T::one();
            let laf = f.lafs[i].map(|row| row.map(|v| T::of(v as f64)));
            side.clear();
            push_side_info(
                self.config.side_info,
                &laf,
                T::of(f.responses[i] as f64),
                self.config.log_response,
                &mut side,
            );
            for (r, &v) in side.iter().enumerate() {
                input[(2 + r, i)] = v;
            }
        }
        self.positional_encoder.forward_cat(&[input.view()])
    }

    /// `linear_proj`, then the residual mix with the local descriptors.
    pub fn project(&self, g: &Array2<T>, local: &Array2<T>) -> Array2<T> {
        let mut out = self.linear_proj.forward(g.view());
        if let Some(alpha) = &self.mix_alpha {
            for (c, (mut row, lrow)) in out.rows_mut().into_iter().zip(local.rows()).enumerate() {
                let a = alpha[c];
                let b = T::one() - a;
                for (x, &l) in row.iter_mut().zip(lrow.iter()) {
                    *x = a * *x + b * l;
                }
            }
        }
        out
    }
}

/// The error for a forward pass that left the range of `T`: finite inputs so large that a product
/// or a sum of them overflowed. It names the largest input magnitudes, which is where to look.
fn overflow_error<T: Real>(f0: &Features, f1: &Features) -> Error {
    let largest = |values: &mut dyn Iterator<Item = f32>, per: usize| {
        let (i, v) = values.map(f32::abs).enumerate().fold((0, 0f32), |b, (i, v)| if v > b.1 { (i, v) } else { b });
        format!("{v:.3e} (keypoint {})", i / per)
    };
    let report = |f: &Features| {
        format!(
            "keypoint coordinates up to {}, responses up to {}, descriptor values up to {}, LAF entries up to {}",
            largest(&mut f.keypoints.iter().flatten().copied(), 2),
            largest(&mut f.responses.iter().copied(), 1),
            largest(&mut f.descriptors.iter().copied(), f.descriptor_dim.max(1)),
            largest(&mut f.lafs.iter().flatten().flatten().copied(), 6),
        )
    };
    Error::invalid(
        "features",
        format!(
            "the matcher's {} arithmetic overflowed (non-finite scores): the inputs or the weights are too \
             large for it. Image 0 has {}; image 1 has {}. f64 arithmetic holds larger values",
            T::NAME,
            report(f0),
            report(f1)
        ),
    )
}

/// Every weight is finite: one Inf or NaN weight turns the whole log assignment into NaN. (The
/// BatchNorm layers check their variances themselves.)
fn check_weight_values(sd: &StateDict) -> Result<()> {
    for (key, t) in &sd.tensors {
        if key.ends_with(".num_batches_tracked") {
            continue;
        }
        if let Some((i, v)) = t.data.iter().enumerate().find(|(_, v)| !v.is_finite()) {
            return Err(Error::format(
                sd.source.clone(),
                format!("tensor '{key}' holds {v} at flat index {i}; weights must be finite numbers"),
            ));
        }
    }
    Ok(())
}

/// `scale · g0ᵀ g1` for `g0 (D, M)`, `g1 (D, N)`: `(M, N)`, in column blocks.
pub fn scaled_dot_products<T: Real>(g0: &Array2<T>, g1: &Array2<T>, scale: T) -> Array2<T> {
    let (d, m) = g0.dim();
    let n = g1.ncols();
    let mut s = Array2::<T>::zeros((m, n));
    let sp = SharedMut(s.as_mut_ptr());
    let (p0, p1) = (g0.as_ptr() as usize, g1.as_ptr() as usize);
    for_each_unit(n.div_ceil(POINT_CHUNK), |u| {
        let c0 = u * POINT_CHUNK;
        let w = POINT_CHUNK.min(n - c0);
        // SAFETY: unit u writes only columns [c0, c0 + w) of s.
        unsafe {
            T::gemm(
                m,
                d,
                w,
                scale,
                p0 as *const T,
                1,
                m as isize,
                (p1 as *const T).add(c0),
                n as isize,
                1,
                T::zero(),
                sp.at(c0),
                n as isize,
                1,
            );
        }
    });
    s
}
