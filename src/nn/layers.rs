//! The point-wise layers OpenGlue is built from: 1×1 convolutions, eval-mode batch normalisation
//! and the `FeedForwardNet` MLP (Conv1d → ReLU → BatchNorm1d per hidden layer, then a Conv1d).
//!
//! All activations are channel-major `(C, N)` matrices in standard (row-major) layout: row `c`
//! holds channel `c` of all `N` points, as PyTorch's `(1, C, N)` tensors.

use ndarray::{Array1, Array2, ArrayView2};

use crate::core::error::{Error, Result};
use crate::core::parallel::{for_each_unit, SharedMut};
use crate::core::real::Real;
use crate::core::tensor::StateDict;

pub(crate) use crate::nn::kernels::POINT_CHUNK;

/// Converts a state-dict tensor to a `(rows, cols)` matrix of `T`.
pub(crate) fn matrix_from<T: Real>(sd: &StateDict, key: &str, shape: &[usize]) -> Result<Array2<T>> {
    let t = sd.expect(key, shape)?;
    let rows = shape[0];
    let cols = t.numel() / rows.max(1);
    Ok(Array2::from_shape_vec((rows, cols), t.data.iter().map(|&v| T::of(v)).collect()).expect("shape checked above"))
}

pub(crate) fn vector_from<T: Real>(sd: &StateDict, key: &str, len: usize) -> Result<Array1<T>> {
    let t = sd.expect(key, &[len])?;
    Ok(t.data.iter().map(|&v| T::of(v)).collect())
}

/// `y = W·x + b` applied to every point: PyTorch's `Conv1d(in, out, kernel_size=1)`.
#[derive(Debug, Clone)]
pub struct Conv1x1<T> {
    /// `(out, in)`.
    pub weight: Array2<T>,
    /// `(out,)`.
    pub bias: Array1<T>,
}

impl<T: Real> Conv1x1<T> {
    /// Loads `{prefix}.weight` of shape `(out, in, 1)` and `{prefix}.bias` of shape `(out,)`.
    pub fn load(sd: &StateDict, prefix: &str, inputs: usize, outputs: usize) -> Result<Self> {
        Ok(Conv1x1 {
            weight: matrix_from(sd, &format!("{prefix}.weight"), &[outputs, inputs, 1])?,
            bias: vector_from(sd, &format!("{prefix}.bias"), outputs)?,
        })
    }

    /// Input channels.
    pub fn inputs(&self) -> usize {
        self.weight.ncols()
    }

    /// Output channels.
    pub fn outputs(&self) -> usize {
        self.weight.nrows()
    }

    /// `(in, N)` → `(out, N)`.
    pub fn forward(&self, x: ArrayView2<'_, T>) -> Array2<T> {
        let mut y = Array2::zeros((self.outputs(), x.ncols()));
        self.forward_cat_into(&[x], &mut y);
        y
    }

    /// `y = W·[x_0; x_1; …] + b`: the convolution of the channel-wise concatenation of `parts`,
    /// computed as `Σ_p W[:, cols_p]·x_p` without materialising the concatenation.
    /// `y` must be `(out, N)` in standard layout; it is overwritten.
    pub fn forward_cat_into(&self, parts: &[ArrayView2<'_, T>], y: &mut Array2<T>) {
        let n = y.ncols();
        let out = self.outputs();
        assert_eq!(y.nrows(), out);
        assert!(y.is_standard_layout());
        assert_eq!(parts.iter().map(|p| p.nrows()).sum::<usize>(), self.inputs());
        for p in parts {
            assert_eq!(p.ncols(), n);
        }
        if self.forward_cat_fused(parts, y) {
            return;
        }
        let yp = SharedMut(y.as_mut_ptr());
        let units = n.div_ceil(POINT_CHUNK);
        let w = &self.weight;
        let b = &self.bias;
        for_each_unit(units, |u| {
            let c0 = u * POINT_CHUNK;
            let cols = POINT_CHUNK.min(n - c0);
            // SAFETY: unit u writes only columns [c0, c0 + cols) of y; units do not overlap.
            unsafe {
                for r in 0..out {
                    let row = yp.at(r * n + c0);
                    for j in 0..cols {
                        *row.add(j) = b[r];
                    }
                }
                let mut col_off = 0;
                for p in parts {
                    let k = p.nrows();
                    let (rs, cs) = (p.strides()[0], p.strides()[1]);
                    T::gemm(
                        out,
                        k,
                        cols,
                        T::one(),
                        w.as_ptr().add(col_off),
                        w.ncols() as isize,
                        1,
                        p.as_ptr().offset(c0 as isize * cs),
                        rs,
                        cs,
                        T::one(),
                        yp.at(c0),
                        n as isize,
                        1,
                    );
                    col_off += k;
                }
            }
        });
    }

    /// The fused f32 kernel of `crate::nn::kernels::conv1x1_f32` when `T` is f32, every part is in
    /// standard layout and the SIMD level allows it (`crate::core::simd`: AVX2 and FMA, so not under
    /// `OPENGLUE_SIMD=baseline`); `false` (nothing written) otherwise. f64 always takes the gemm
    /// path, so its sequence of operations is unchanged.
    fn forward_cat_fused(&self, parts: &[ArrayView2<'_, T>], y: &mut Array2<T>) -> bool {
        if std::any::TypeId::of::<T>() != std::any::TypeId::of::<f32>() {
            return false;
        }
        let n = y.ncols();
        let mut slices: Vec<(&[f32], usize)> = Vec::with_capacity(parts.len());
        for p in parts {
            let Some(x) = p.as_slice() else { return false };
            // SAFETY: T is f32 (checked above).
            slices.push((unsafe { std::slice::from_raw_parts(x.as_ptr() as *const f32, x.len()) }, p.nrows()));
        }
        let (Some(w), Some(b)) = (self.weight.as_slice(), self.bias.as_slice()) else { return false };
        // SAFETY: T is f32 (checked above); y is standard layout (asserted by the caller).
        let (w, b, ys) = unsafe {
            (
                std::slice::from_raw_parts(w.as_ptr() as *const f32, w.len()),
                std::slice::from_raw_parts(b.as_ptr() as *const f32, b.len()),
                std::slice::from_raw_parts_mut(y.as_mut_ptr() as *mut f32, y.len()),
            )
        };
        crate::nn::kernels::conv1x1_f32(w, b, &slices, n, ys)
    }
}

/// Eval-mode `BatchNorm1d`: `y = (x − mean) / sqrt(var + eps) · weight + bias`, folded into one
/// per-channel `scale` and `shift` as PyTorch's CPU inference kernel does.
#[derive(Debug, Clone)]
pub struct BatchNorm<T> {
    /// `weight / sqrt(running_var + eps)` per channel.
    pub scale: Array1<T>,
    /// `bias − running_mean · scale` per channel.
    pub shift: Array1<T>,
}

impl<T: Real> BatchNorm<T> {
    /// PyTorch's default `eps` of `BatchNorm1d`, assumed because state dicts do not store it.
    pub const EPS: f64 = 1e-5;

    /// Loads `{prefix}.{weight, bias, running_mean, running_var}` (each `(channels,)`).
    /// `num_batches_tracked` is not needed in eval mode.
    pub fn load(sd: &StateDict, prefix: &str, channels: usize) -> Result<Self> {
        let get =
            |name: &str| -> Result<Vec<f64>> { Ok(sd.expect(&format!("{prefix}.{name}"), &[channels])?.data.clone()) };
        let (w, b, mean, var) = (get("weight")?, get("bias")?, get("running_mean")?, get("running_var")?);
        if let Some(i) = var.iter().position(|&v| v.is_nan() || v + Self::EPS <= 0.0) {
            return Err(Error::format(
                sd.source.clone(),
                format!("tensor '{prefix}.running_var' entry {i} is {}, expected a variance ≥ 0", var[i]),
            ));
        }
        // Computed in T, as PyTorch computes them in the tensor dtype.
        let mut scale = Array1::zeros(channels);
        let mut shift = Array1::zeros(channels);
        for c in 0..channels {
            let invstd = T::one() / (T::of(var[c]) + T::of(Self::EPS)).sqrt();
            scale[c] = T::of(w[c]) * invstd;
            shift[c] = T::of(b[c]) - T::of(mean[c]) * scale[c];
        }
        Ok(BatchNorm { scale, shift })
    }

    /// `x ← BN(ReLU(x))` in place, for `(C, N)` `x`.
    pub fn relu_then_apply(&self, x: &mut Array2<T>) {
        for (c, mut row) in x.rows_mut().into_iter().enumerate() {
            let (s, t) = (self.scale[c], self.shift[c]);
            for v in row.iter_mut() {
                let r = if *v > T::zero() { *v } else { T::zero() };
                *v = r * s + t;
            }
        }
    }
}

/// OpenGlue's `FeedForwardNet(c_0, c_1, …, c_L)`: for each hidden width a Conv1d → ReLU →
/// BatchNorm1d block (state-dict indices `3i`, `3i + 2`), then a final Conv1d (index `3(L−1)`).
#[derive(Debug, Clone)]
pub struct FeedForward<T> {
    /// The Conv1d → ReLU → BatchNorm1d blocks, in order.
    pub hidden: Vec<(Conv1x1<T>, BatchNorm<T>)>,
    /// The final Conv1d, without activation or normalisation.
    pub last: Conv1x1<T>,
}

impl<T: Real> FeedForward<T> {
    /// Loads `{prefix}.{i}.*` for the widths `sizes = [c_0, …, c_L]`.
    pub fn load(sd: &StateDict, prefix: &str, sizes: &[usize]) -> Result<Self> {
        assert!(sizes.len() >= 2);
        let mut hidden = Vec::new();
        for i in 1..sizes.len() - 1 {
            let conv = Conv1x1::load(sd, &format!("{prefix}.{}", 3 * (i - 1)), sizes[i - 1], sizes[i])?;
            let bn = BatchNorm::load(sd, &format!("{prefix}.{}", 3 * (i - 1) + 2), sizes[i])?;
            hidden.push((conv, bn));
        }
        let l = sizes.len() - 1;
        let last = Conv1x1::load(sd, &format!("{prefix}.{}", 3 * (l - 1)), sizes[l - 1], sizes[l])?;
        Ok(FeedForward { hidden, last })
    }

    /// Applies the MLP to the channel-wise concatenation of `parts` (each `(c_p, N)`).
    pub fn forward_cat(&self, parts: &[ArrayView2<'_, T>]) -> Array2<T> {
        let n = parts[0].ncols();
        let mut x: Option<Array2<T>> = None;
        for (conv, bn) in &self.hidden {
            let mut y = Array2::zeros((conv.outputs(), n));
            match &x {
                None => conv.forward_cat_into(parts, &mut y),
                Some(prev) => conv.forward_cat_into(&[prev.view()], &mut y),
            }
            bn.relu_then_apply(&mut y);
            x = Some(y);
        }
        let mut y = Array2::zeros((self.last.outputs(), n));
        match &x {
            None => self.last.forward_cat_into(parts, &mut y),
            Some(prev) => self.last.forward_cat_into(&[prev.view()], &mut y),
        }
        y
    }
}
