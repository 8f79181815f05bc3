//! [`Maps`], the `(N, C, H, W)` activation stack, and the element-wise and per-pixel layers.

use crate::core::error::{Error, Result};
use crate::core::real::Real;

/// A batch of `batch` images of `channels` planes of `height × width` values, stored as a
/// contiguous row-major `(N, C, H, W)` array (see the [module docs](super)).
#[derive(Debug, Clone, PartialEq)]
pub struct Maps<T> {
    /// `N`.
    pub batch: usize,
    /// `C`.
    pub channels: usize,
    /// `H` (rows).
    pub height: usize,
    /// `W` (columns).
    pub width: usize,
    /// `N·C·H·W` values; `(n, c, y, x)` at `((n·C + c)·H + y)·W + x`.
    pub data: Vec<T>,
}

impl<T: Real> Maps<T> {
    /// All zeros.
    pub fn zeros(batch: usize, channels: usize, height: usize, width: usize) -> Maps<T> {
        Maps { batch, channels, height, width, data: vec![T::zero(); batch * channels * height * width] }
    }

    /// Wraps `data`, which must hold exactly `N·C·H·W` values.
    pub fn from_vec(batch: usize, channels: usize, height: usize, width: usize, data: Vec<T>) -> Result<Maps<T>> {
        let expected =
            batch.checked_mul(channels).and_then(|v| v.checked_mul(height)).and_then(|v| v.checked_mul(width));
        if expected != Some(data.len()) {
            return Err(Error::invalid(
                "feature maps",
                format!("{} values for a {batch}×{channels}×{height}×{width} stack", data.len()),
            ));
        }
        Ok(Maps { batch, channels, height, width, data })
    }

    /// Values per image, `C·H·W`.
    pub fn image_len(&self) -> usize {
        self.channels * self.height * self.width
    }

    /// Values per plane, `H·W`.
    pub fn plane_len(&self) -> usize {
        self.height * self.width
    }

    /// Image `n` as `C·H·W` values.
    pub fn image(&self, n: usize) -> &[T] {
        let len = self.image_len();
        &self.data[n * len..(n + 1) * len]
    }

    /// Plane `c` of image `n` as `H·W` values.
    pub fn plane(&self, n: usize, c: usize) -> &[T] {
        let len = self.plane_len();
        let start = (n * self.channels + c) * len;
        &self.data[start..start + len]
    }

    /// Element `(n, c, y, x)`.
    pub fn at(&self, n: usize, c: usize, y: usize, x: usize) -> T {
        self.data[((n * self.channels + c) * self.height + y) * self.width + x]
    }

    /// `max(x, 0)` in place (`nn.ReLU`; NaN stays NaN, as in PyTorch).
    pub fn relu(&mut self) {
        for v in self.data.iter_mut() {
            // `v < 0` is false for NaN, which therefore passes through as PyTorch's clamp does.
            if *v < T::zero() {
                *v = T::zero();
            }
        }
    }

    /// `softmax` over the channels of every pixel (`F.softmax(x, dim=1)`):
    /// `y_c = exp(x_c − max) / Σ_c' exp(x_c' − max)`, the sum taken in channel order.
    pub fn softmax_channels(&mut self) {
        let (c, p) = (self.channels, self.plane_len());
        let mut sum = vec![T::zero(); p];
        let mut max = vec![T::neg_infinity(); p];
        for img in self.data.chunks_mut(c * p.max(1)) {
            max.iter_mut().for_each(|m| *m = T::neg_infinity());
            for plane in img.chunks(p.max(1)) {
                for (m, &v) in max.iter_mut().zip(plane) {
                    if v > *m {
                        *m = v;
                    }
                }
            }
            sum.iter_mut().for_each(|s| *s = T::zero());
            for plane in img.chunks_mut(p.max(1)) {
                for ((v, &m), s) in plane.iter_mut().zip(&max).zip(sum.iter_mut()) {
                    *v = (*v - m).exp();
                    *s += *v;
                }
            }
            for plane in img.chunks_mut(p.max(1)) {
                for (v, &s) in plane.iter_mut().zip(&sum) {
                    *v = *v / s;
                }
            }
        }
    }

    /// Divides every pixel's channel vector by its L2 norm, `x / max(‖x‖₂, eps)`
    /// (`F.normalize(x, dim=1, eps=eps)`; `eps = 0` is `x.div(torch.norm(x, dim=1))`, which gives
    /// NaN for a zero vector as PyTorch does). The squares are summed in channel order.
    pub fn l2_normalize_channels(&mut self, eps: T) {
        let (c, p) = (self.channels, self.plane_len());
        let mut norm = vec![T::zero(); p];
        for img in self.data.chunks_mut(c * p.max(1)) {
            norm.iter_mut().for_each(|s| *s = T::zero());
            for plane in img.chunks(p.max(1)) {
                for (s, &v) in norm.iter_mut().zip(plane) {
                    *s += v * v;
                }
            }
            for s in norm.iter_mut() {
                let n = s.sqrt();
                *s = if n > eps { n } else { eps };
            }
            for plane in img.chunks_mut(p.max(1)) {
                for (v, &s) in plane.iter_mut().zip(&norm) {
                    *v = *v / s;
                }
            }
        }
    }
}
