//! The attention kinds of OpenGlue's multi-head attention (models/superglue/attention.py).
//!
//! Shapes: queries `q` are `(D, N)`, keys `k` and values `v` are `(D, M)`, all channel-major. With
//! `H` heads of width `dh = D / H`, head `h` owns channels `[h·dh, (h+1)·dh)` (PyTorch's
//! `view(B, H, dh, N)`), and its message is written to the same channels of the `(D, N)` output.
//!
//! - **softmax**: `out_h = v_h · softmax(q_hᵀ k_h / sqrt(dh))ᵀ`, softmax over the `M` keys.
//!   Computed in tiles of [`QUERY_TILE`] queries: a work unit holds one `QUERY_TILE × M` block of
//!   scores, never a head's whole `N × M` matrix, and normalises after the product with `v`.
//! - **linear** (Katharopoulos et al.): `φ(x) = elu(x) + 1 + 1e-6` on `q` and `k`, then
//!   `out_h[:, n] = (φ(k_h) v_hᵀ)ᵀ φ(q_h)[:, n] / (Σ_m φ(k_h)[:, m])ᵀ φ(q_h)[:, n]`.
//! - **favor_relu** (FAVOR+ with the generalised ReLU kernel, OpenGlue's
//!   `GeneralizedFavorAttention`): `φ(x) = relu(P · x·dh^−¼) + 1e-8` with the stored
//!   `projection_matrix` `P` of shape `(K, dh)`, then the linear-attention formula above.
//! - **favor_softmax** (FAVOR+ with positive random features, OpenGlue's `SoftmaxFavorAttention`):
//!   with `x' = P · x·dh^−¼` and `diag = |x|²·dh^−½ / 2`,
//!   `φ(q) = K^−½ (exp(q' − diag_q − max_k q') + 1e-8)` (max over the features of each query) and
//!   `φ(k) = K^−½ (exp(k' − diag_k − max k') + 1e-8)` (max over all features and keys), then the
//!   linear-attention formula.
//!
//! OpenGlue creates the FAVOR module with the full width `D`, so its projection matrix is
//! `(2D, D)` and only one head can use it; a `(K, dh)` matrix shared by `H > 1` heads is the
//! multi-head generalisation this crate also accepts.

use ndarray::{s, Array2, ArrayView2};

use crate::core::error::{Error, Result};
use crate::core::parallel::{for_each_unit, SharedMut};
use crate::core::real::{with_scratch, Real};

/// Queries per work unit of softmax attention. Fixed, so that results do not depend on threads.
pub const QUERY_TILE: usize = 128;

/// Which attention a model uses (OpenGlue's `attention_gnn.attention`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum AttentionKind {
    /// Scaled dot-product attention (OpenGlue's `softmax`).
    Softmax,
    /// Linear attention with `φ(x) = elu(x) + 1` (OpenGlue's `linear`).
    Linear,
    /// FAVOR+ with generalised ReLU features (OpenGlue's `favor_relu`).
    FavorRelu,
    /// FAVOR+ with positive softmax features (OpenGlue's `favor_softmax`).
    FavorSoftmax,
}

impl AttentionKind {
    /// Every kind, in the order of OpenGlue's config names.
    pub const ALL: [AttentionKind; 4] =
        [AttentionKind::Softmax, AttentionKind::Linear, AttentionKind::FavorRelu, AttentionKind::FavorSoftmax];

    /// OpenGlue's config name: `softmax`, `linear`, `favor_relu` or `favor_softmax`.
    pub fn name(self) -> &'static str {
        match self {
            AttentionKind::Softmax => "softmax",
            AttentionKind::Linear => "linear",
            AttentionKind::FavorRelu => "favor_relu",
            AttentionKind::FavorSoftmax => "favor_softmax",
        }
    }

    /// The kind with OpenGlue's config name `name` (see [`AttentionKind::name`]).
    pub fn from_name(name: &str) -> Result<AttentionKind> {
        AttentionKind::ALL.into_iter().find(|k| k.name() == name).ok_or_else(|| {
            Error::Config(format!(
                "unknown attention '{name}', expected one of softmax, linear, favor_relu, favor_softmax"
            ))
        })
    }

    /// Whether the kind needs a stored `projection_matrix`.
    pub fn is_favor(self) -> bool {
        matches!(self, AttentionKind::FavorRelu | AttentionKind::FavorSoftmax)
    }
}

/// One layer's attention function.
#[derive(Debug, Clone)]
pub struct Attention<T> {
    /// The attention function.
    pub kind: AttentionKind,
    /// Number of heads `H`; `D` is a multiple of it.
    pub heads: usize,
    /// FAVOR+ random features `(K, dh)`, shared by all heads; `None` for softmax and linear.
    pub projection: Option<Array2<T>>,
}

impl<T: Real> Attention<T> {
    /// Messages `(D, N)` of queries `q (D, N)` attending to keys `k (D, M)` with values `v (D, M)`.
    /// `M` must be at least 1.
    pub fn forward(&self, q: &Array2<T>, k: &Array2<T>, v: &Array2<T>) -> Array2<T> {
        let (d, n) = q.dim();
        assert_eq!(k.dim(), v.dim());
        assert_eq!(k.nrows(), d);
        assert!(d % self.heads == 0);
        assert!(q.is_standard_layout() && k.is_standard_layout() && v.is_standard_layout());
        let mut out = Array2::zeros((d, n));
        match self.kind {
            AttentionKind::Softmax => softmax_attention(q, k, v, self.heads, &mut out),
            _ => self.kernelized_attention(q, k, v, &mut out),
        }
        out
    }

    fn kernelized_attention(&self, q: &Array2<T>, k: &Array2<T>, v: &Array2<T>, out: &mut Array2<T>) {
        let (d, n) = q.dim();
        let dh = d / self.heads;
        let op = SharedMut(out.as_mut_ptr());
        for_each_unit(self.heads, |h| {
            let rows = s![h * dh..(h + 1) * dh, ..];
            let phi_q = self.feature_map(q.slice(rows), true);
            let phi_k = self.feature_map(k.slice(rows), false);
            // SAFETY: head h writes only rows [h·dh, (h+1)·dh) of `out`.
            unsafe { linear_attention_head(phi_q.view(), phi_k.view(), v.slice(rows), op.at(h * dh * n), n) };
        });
    }

    /// `φ(x)` of one head's `(dh, L)` queries or keys: `(F, L)` with `F = dh` (linear) or `K` (FAVOR).
    fn feature_map(&self, x: ArrayView2<'_, T>, is_query: bool) -> Array2<T> {
        let (dh, len) = x.dim();
        match self.kind {
            AttentionKind::Linear => {
                let eps = T::of(1e-6);
                x.mapv(|v| {
                    let elu = if v > T::zero() { v } else { v.exp_m1() };
                    (elu + T::one()) + eps
                })
            }
            AttentionKind::FavorRelu | AttentionKind::FavorSoftmax => {
                let p = self.projection.as_ref().expect("FAVOR attention without projection matrix");
                let feats = p.nrows();
                let normalizer = T::of((dh as f64).powf(-0.25));
                // PyTorch scales x first, then multiplies by P.
                let xs = x.mapv(|v| v * normalizer);
                let mut y = Array2::<T>::zeros((feats, len));
                // SAFETY: all pointers/strides describe the arrays above.
                unsafe {
                    T::gemm(
                        feats,
                        dh,
                        len,
                        T::one(),
                        p.as_ptr(),
                        dh as isize,
                        1,
                        xs.as_ptr(),
                        len as isize,
                        1,
                        T::zero(),
                        y.as_mut_ptr(),
                        len as isize,
                        1,
                    );
                }
                if self.kind == AttentionKind::FavorRelu {
                    let eps = T::of(1e-8);
                    y.mapv_inplace(|v| (if v > T::zero() { v } else { T::zero() }) + eps);
                    return y;
                }
                self.positive_softmax_features(x, y, is_query)
            }
            AttentionKind::Softmax => unreachable!(),
        }
    }

    /// OpenGlue's `SoftmaxFavorAttention.randomized_kernel` given `x (dh, L)` and `y = P·x·dh^−¼`.
    fn positive_softmax_features(&self, x: ArrayView2<'_, T>, mut y: Array2<T>, is_query: bool) -> Array2<T> {
        let (dh, len) = x.dim();
        let feats = y.nrows();
        let ratio = T::of((feats as f64).powf(-0.5));
        let normalizer_sq = T::of((dh as f64).powf(-0.25).powi(2));
        let eps = T::of(1e-8);
        let two = T::of(2.0);
        // diag[l] = (Σ_d x[d, l]²) / 2 · normalizer²
        let mut diag = vec![T::zero(); len];
        for row in x.rows() {
            for (acc, &v) in diag.iter_mut().zip(row.iter()) {
                *acc += v * v;
            }
        }
        for v in diag.iter_mut() {
            *v = (*v / two) * normalizer_sq;
        }
        // Stabiliser: queries subtract their own max over features, keys the global max.
        let mut stab = vec![T::neg_infinity(); len];
        for row in y.rows() {
            for (m, &v) in stab.iter_mut().zip(row.iter()) {
                if v > *m {
                    *m = v;
                }
            }
        }
        if !is_query {
            let global = stab.iter().copied().fold(T::neg_infinity(), |a, b| if b > a { b } else { a });
            stab.iter_mut().for_each(|m| *m = global);
        }
        let mut row_buf = vec![T::zero(); len];
        for mut row in y.rows_mut() {
            for l in 0..len {
                row_buf[l] = (row[l] - diag[l]) - stab[l];
            }
            T::exp_shifted_sum(&mut row_buf, T::zero());
            for l in 0..len {
                row[l] = ratio * (row_buf[l] + eps);
            }
        }
        y
    }
}

/// Softmax attention over all heads (see the module docs); `out` is `(D, N)` standard layout.
fn softmax_attention<T: Real>(q: &Array2<T>, k: &Array2<T>, v: &Array2<T>, heads: usize, out: &mut Array2<T>) {
    let (d, n) = q.dim();
    let m = k.ncols();
    let dh = d / heads;
    let tiles = n.div_ceil(QUERY_TILE);
    if let (Some(q32), Some(k32), Some(v32)) = (as_f32(q), as_f32(k), as_f32(v)) {
        // SAFETY: T is f32 (as_f32 checked the type), so `out` is an Array2<f32>.
        let out32 = unsafe { &mut *(out as *mut Array2<T> as *mut Array2<f32>) };
        let (qs, ks, vs) = (q32.as_slice().unwrap(), k32.as_slice().unwrap(), v32.as_slice().unwrap());
        let os = out32.as_slice_mut().unwrap();
        if crate::nn::kernels::softmax_attention_f32(qs, ks, vs, d, n, m, heads, QUERY_TILE, os) {
            return;
        }
    }
    let scale = T::of((dh as f64).powf(-0.5));
    // Values as (M, dh) per head, so that the product with the scores reads both operands
    // row-contiguously: v_t[h][j][c] = v[h·dh + c][j].
    let mut v_t = vec![T::zero(); d * m];
    for h in 0..heads {
        for c in 0..dh {
            let row = v.row(h * dh + c);
            for (j, &x) in row.iter().enumerate() {
                v_t[(h * m + j) * dh + c] = x;
            }
        }
    }
    let (qp, kp, vp) = (q.as_ptr() as usize, k.as_ptr() as usize, v_t.as_ptr() as usize);
    let op = SharedMut(out.as_mut_ptr());
    for_each_unit(heads * tiles, |unit| {
        let h = unit / tiles;
        let t0 = (unit % tiles) * QUERY_TILE;
        let t = QUERY_TILE.min(n - t0);
        let (qp, kp, vp) = (qp as *const T, kp as *const T, vp as *const T);
        with_scratch::<T, _>(t * m + t, |buf| {
            let (scores, sums) = buf.split_at_mut(t * m);
            // SAFETY: the pointers address head h's rows of q and k, head h's block of v_t, and
            // the unit's (dh × t) block of `out`, which no other unit writes (units differ in head
            // or query tile).
            unsafe {
                // scores (t × M) = scale · q_h[:, t0..t0+t]ᵀ · k_h
                T::gemm(
                    t,
                    dh,
                    m,
                    scale,
                    qp.add(h * dh * n + t0),
                    1,
                    n as isize,
                    kp.add(h * dh * m),
                    m as isize,
                    1,
                    T::zero(),
                    scores.as_mut_ptr(),
                    m as isize,
                    1,
                );
                for (i, row) in scores.chunks_exact_mut(m).enumerate() {
                    let mx = T::max_of(row);
                    sums[i] = T::exp_shifted_sum(row, mx);
                }
                // out_h[:, t0..t0+t]ᵀ (t × dh) = scores (t × M) · v_t[h] (M × dh)
                let ob = op.at(h * dh * n + t0);
                T::gemm(
                    t,
                    m,
                    dh,
                    T::one(),
                    scores.as_ptr(),
                    m as isize,
                    1,
                    vp.add(h * m * dh),
                    dh as isize,
                    1,
                    T::zero(),
                    ob,
                    1,
                    n as isize,
                );
                for c in 0..dh {
                    let row = ob.add(c * n);
                    for (i, &s) in sums.iter().enumerate() {
                        *row.add(i) = *row.add(i) / s;
                    }
                }
            }
        })
    });
}

/// `a` as an f32 array when `T` is f32: the fused kernels exist for f32 only; f64 keeps the generic
/// path (and so its exact sequence of operations).
fn as_f32<T: Real>(a: &Array2<T>) -> Option<&Array2<f32>> {
    if std::any::TypeId::of::<T>() == std::any::TypeId::of::<f32>() {
        // SAFETY: T and f32 are the same type.
        Some(unsafe { &*(a as *const Array2<T> as *const Array2<f32>) })
    } else {
        None
    }
}

/// `out (dh, N) = (kvᵀ φq) / (ksumᵀ φq)` with `kv = φk vᵀ (F, dh)`, `ksum = Σ_m φk (F)`.
/// `out` points at a `(dh, N)` block with row stride `row_stride`.
///
/// # Safety
/// `out` must address `dh` rows of `N` writable elements at stride `row_stride`.
unsafe fn linear_attention_head<T: Real>(
    phi_q: ArrayView2<'_, T>,
    phi_k: ArrayView2<'_, T>,
    v: ArrayView2<'_, T>,
    out: *mut T,
    row_stride: usize,
) {
    let (feats, n) = phi_q.dim();
    let (dh, m) = v.dim();
    let mut kv = Array2::<T>::zeros((feats, dh));
    T::gemm(
        feats,
        m,
        dh,
        T::one(),
        phi_k.as_ptr(),
        phi_k.strides()[0],
        phi_k.strides()[1],
        v.as_ptr(),
        v.strides()[1],
        v.strides()[0],
        T::zero(),
        kv.as_mut_ptr(),
        dh as isize,
        1,
    );
    let ksum: Vec<T> = phi_k.rows().into_iter().map(|r| r.iter().copied().sum()).collect();
    let mut norm = vec![T::zero(); n];
    for (f, row) in phi_q.rows().into_iter().enumerate() {
        for (acc, &x) in norm.iter_mut().zip(row.iter()) {
            *acc += x * ksum[f];
        }
    }
    T::gemm(
        dh,
        feats,
        n,
        T::one(),
        kv.as_ptr(),
        1,
        dh as isize,
        phi_q.as_ptr(),
        phi_q.strides()[0],
        phi_q.strides()[1],
        T::zero(),
        out,
        row_stride as isize,
        1,
    );
    for c in 0..dh {
        let row = out.add(c * row_stride);
        for (j, &z) in norm.iter().enumerate() {
            *row.add(j) = *row.add(j) / z;
        }
    }
}
