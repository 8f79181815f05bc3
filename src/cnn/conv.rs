//! `nn.Conv2d` (groups = 1, zero padding) as im2col + GEMM.
//!
//! For input `(N, C_in, H, W)`, kernel `(K_h, K_w)`, stride `(s_h, s_w)`, padding `(p_h, p_w)` and
//! dilation `(d_h, d_w)`, the output is `(N, C_out, H_o, W_o)` with
//! `H_o = ⌊(H + 2p_h − d_h(K_h − 1) − 1)/s_h⌋ + 1` (likewise `W_o`) and
//!
//! `y[n, o, i, j] = b[o] + Σ_{c, u, v} w[o, c, u, v] · x[n, c, s_h·i − p_h + d_h·u, s_w·j − p_w + d_w·v]`,
//!
//! `x` being 0 outside the image. The sum over `(c, u, v)` is one GEMM of the `(C_out, C_in·K_h·K_w)`
//! weight matrix with the im2col matrix, whose row `(c, u, v)` and column `(i, j)` holds the input
//! value above. The bias is added after the sum, as PyTorch's CPU convolution does.
//!
//! Work units are bands of [`BAND_COLUMNS`] output pixels (whole rows) of one image: their
//! boundaries depend on the shapes only, and an output element's sum does not depend on the band
//! it falls in (the GEMM's `k` order is fixed by `C_in·K_h·K_w`), so the result is the same for
//! any thread count. A 1×1 convolution with stride 1 and no padding reads the input directly.

use crate::core::error::{Error, Result};
use crate::core::parallel::{for_each_unit, SharedMut};
use crate::core::real::Real;
use crate::core::tensor::StateDict;

use super::maps::Maps;

/// Output pixels per work unit (rounded to whole output rows): large enough for an efficient GEMM,
/// small enough that the im2col buffer of a 64-channel 3×3 layer (576 rows) stays near 2 MB in f32.
pub const BAND_COLUMNS: usize = 1024;

/// The geometry of a convolution: kernel, stride, padding and dilation, each `(rows, columns)`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ConvShape {
    /// `(K_h, K_w)`.
    pub kernel: (usize, usize),
    /// `(s_h, s_w)`, each ≥ 1.
    pub stride: (usize, usize),
    /// `(p_h, p_w)`: zeros added on each side.
    pub padding: (usize, usize),
    /// `(d_h, d_w)`, each ≥ 1.
    pub dilation: (usize, usize),
}

impl ConvShape {
    /// A square `k × k` kernel with stride `s`, padding `p` and no dilation.
    pub fn square(k: usize, s: usize, p: usize) -> ConvShape {
        ConvShape { kernel: (k, k), stride: (s, s), padding: (p, p), dilation: (1, 1) }
    }

    /// `(H_o, W_o)` for an `H × W` input, `None` when the (dilated) kernel does not fit.
    pub fn output_size(&self, height: usize, width: usize) -> Option<(usize, usize)> {
        let out = |n: usize, k: usize, s: usize, p: usize, d: usize| {
            let span = d.checked_mul(k.checked_sub(1)?)?.checked_add(1)?;
            let padded = n.checked_add(2 * p)?;
            Some(padded.checked_sub(span)? / s + 1)
        };
        let (kh, kw) = self.kernel;
        Some((
            out(height, kh, self.stride.0, self.padding.0, self.dilation.0)?,
            out(width, kw, self.stride.1, self.padding.1, self.dilation.1)?,
        ))
    }

    fn is_pointwise(&self) -> bool {
        self.kernel == (1, 1) && self.stride == (1, 1) && self.padding == (0, 0)
    }
}

/// `nn.Conv2d(in, out, kernel, stride, padding, dilation, bias)` with `groups = 1`.
#[derive(Debug, Clone)]
pub struct Conv2d<T> {
    /// `(C_out, C_in·K_h·K_w)` row-major: PyTorch's `(C_out, C_in, K_h, K_w)` weight flattened.
    pub weight: Vec<T>,
    /// `(C_out,)`, or none (`bias=False`).
    pub bias: Option<Vec<T>>,
    /// `C_in`.
    pub inputs: usize,
    /// `C_out`.
    pub outputs: usize,
    /// Kernel, stride, padding, dilation.
    pub shape: ConvShape,
}

impl<T: Real> Conv2d<T> {
    /// Loads `{prefix}.weight` of shape `(out, in, K_h, K_w)` and, when `bias`, `{prefix}.bias`
    /// of shape `(out,)`. Non-finite weights are refused, naming the tensor.
    pub fn load(
        sd: &StateDict,
        prefix: &str,
        inputs: usize,
        outputs: usize,
        shape: ConvShape,
        bias: bool,
    ) -> Result<Self> {
        if shape.stride.0 == 0 || shape.stride.1 == 0 || shape.dilation.0 == 0 || shape.dilation.1 == 0 {
            return Err(Error::invalid(format!("convolution {prefix}"), "stride and dilation must be at least 1"));
        }
        let (kh, kw) = shape.kernel;
        let key = format!("{prefix}.weight");
        let weight = finite(sd, &key, &sd.expect(&key, &[outputs, inputs, kh, kw])?.data)?;
        let bias = if bias {
            let key = format!("{prefix}.bias");
            Some(finite(sd, &key, &sd.expect(&key, &[outputs])?.data)?)
        } else {
            None
        };
        Ok(Conv2d { weight, bias, inputs, outputs, shape })
    }

    /// `(N, C_in, H, W)` → `(N, C_out, H_o, W_o)` (see the module docs). Errors when the input has
    /// the wrong channel count or is smaller than the dilated kernel.
    pub fn forward(&self, x: &Maps<T>) -> Result<Maps<T>> {
        if x.channels != self.inputs {
            return Err(Error::invalid(
                "convolution input",
                format!("{} channels, expected {}", x.channels, self.inputs),
            ));
        }
        let (ho, wo) = self.shape.output_size(x.height, x.width).ok_or_else(|| {
            Error::invalid(
                "convolution input",
                format!("{}×{} pixels is smaller than the {:?} kernel", x.height, x.width, self.shape.kernel),
            )
        })?;
        let mut y = Maps::zeros(x.batch, self.outputs, ho, wo);
        if y.data.is_empty() {
            return Ok(y);
        }
        let rows_per_band = (BAND_COLUMNS / wo).clamp(1, ho);
        let bands = ho.div_ceil(rows_per_band);
        let yp = SharedMut(y.data.as_mut_ptr());
        let k = self.inputs * self.shape.kernel.0 * self.shape.kernel.1;
        for_each_unit(x.batch * bands, |unit| {
            let (n, band) = (unit / bands, unit % bands);
            let r0 = band * rows_per_band;
            let rows = rows_per_band.min(ho - r0);
            let cols = rows * wo;
            let input = x.image(n);
            let out_offset = n * self.outputs * ho * wo + r0 * wo;
            let mut buffer = Vec::new();
            let (b, rsb) = if self.shape.is_pointwise() {
                (input[r0 * wo..].as_ptr(), (ho * wo) as isize)
            } else {
                buffer.resize(k * cols, T::zero());
                self.im2col(input, x.height, x.width, wo, r0, rows, &mut buffer);
                (buffer.as_ptr(), cols as isize)
            };
            // SAFETY: unit (n, band) writes output rows r0..r0+rows of every channel of image n,
            // i.e. elements out_offset + o·ho·wo + [0, cols), which no other unit writes; the GEMM
            // reads `k` rows of `cols` values at stride `rsb` inside `input` or `buffer`.
            unsafe {
                T::gemm(
                    self.outputs,
                    k,
                    cols,
                    T::one(),
                    self.weight.as_ptr(),
                    k as isize,
                    1,
                    b,
                    rsb,
                    1,
                    T::zero(),
                    yp.at(out_offset),
                    (ho * wo) as isize,
                    1,
                );
                if let Some(bias) = &self.bias {
                    for (o, &bo) in bias.iter().enumerate() {
                        let row = std::slice::from_raw_parts_mut(yp.at(out_offset + o * ho * wo), cols);
                        row.iter_mut().for_each(|v| *v += bo);
                    }
                }
            }
        });
        Ok(y)
    }

    /// Fills `buffer` (`k × rows·wo`) with the im2col rows of output rows `r0..r0 + rows`.
    #[allow(clippy::too_many_arguments)]
    fn im2col(&self, input: &[T], h: usize, w: usize, wo: usize, r0: usize, rows: usize, buffer: &mut [T]) {
        let ConvShape { kernel: (kh, kw), stride: (sh, sw), padding: (ph, pw), dilation: (dh, dw) } = self.shape;
        let cols = rows * wo;
        let mut row = 0;
        for c in 0..self.inputs {
            let plane = &input[c * h * w..(c + 1) * h * w];
            for u in 0..kh {
                for v in 0..kw {
                    let dst = &mut buffer[row * cols..(row + 1) * cols];
                    for i in 0..rows {
                        let iy = ((r0 + i) * sh + u * dh) as isize - ph as isize;
                        let out_row = &mut dst[i * wo..(i + 1) * wo];
                        if iy < 0 || iy >= h as isize {
                            out_row.iter_mut().for_each(|d| *d = T::zero());
                            continue;
                        }
                        let src = &plane[iy as usize * w..(iy as usize + 1) * w];
                        let x_off = (v * dw) as isize - pw as isize;
                        if sw == 1 && x_off >= 0 && x_off as usize + wo <= w {
                            out_row.copy_from_slice(&src[x_off as usize..x_off as usize + wo]);
                        } else {
                            for (j, d) in out_row.iter_mut().enumerate() {
                                let ix = (j * sw) as isize + x_off;
                                *d = if ix >= 0 && ix < w as isize { src[ix as usize] } else { T::zero() };
                            }
                        }
                    }
                    row += 1;
                }
            }
        }
    }
}

/// The tensor's values as `T`, refusing NaN and infinities.
pub(crate) fn finite<T: Real>(sd: &StateDict, key: &str, data: &[f64]) -> Result<Vec<T>> {
    if let Some(i) = data.iter().position(|v| !v.is_finite()) {
        return Err(Error::format(
            &sd.source,
            format!("tensor '{key}' holds {} at element {i}, expected finite weights", data[i]),
        ));
    }
    Ok(data.iter().map(|&v| T::of(v)).collect())
}
