//! kornia's image filters and its SIFT scale space (`ScalePyramid(3, 1.6, 32, double_image=True)`).
//!
//! Planes are row-major `(H, W)` f32 ([`GrayImage`]); pixel `(x, y)` is column `x`, row `y`, pixel
//! centres at integer coordinates. All arithmetic is f32 in the order kornia/PyTorch evaluate it on
//! the CPU, fused multiply-adds included (checked bit for bit against torch 2.15 on x86-64; the
//! 5×5 `pyrdown` blur is accumulated tap by tap, which may differ from oneDNN's order by rounding).
//!
//! - **Border `'reflect'`** (torch `F.pad(mode="reflect")`, extended periodically by kornia's `_pad`
//!   beyond one period): `…cb|abcd|cb…` without repeating the edge pixel, i.e. OpenCV's
//!   `BORDER_REFLECT_101` ([`reflect101`]).
//! - **ScalePyramid Gaussian kernels** ([`pyramid_kernel`]): size `k = int(8σ + 1)`, made odd by
//!   `+1`; taps `exp(−0.5·x²/σ²)` at `x = i − k//2`, normalised to sum 1 in f64, rounded to f32.
//! - **kornia's `get_gaussian_kernel1d`** ([`gaussian_kernel_f32`], used by `gaussian_blur2d` and the
//!   2D weighting windows): computed in f32: `x = i − k//2` (`+ 0.5` for even `k`), `d = x² − min x²`,
//!   `g = exp(−d / (2σ²))`, `g / Σg`; the 2D kernel is the outer product `k_y[i]·k_x[j]`.
//! - **Separable blur** ([`blur_separable`], ScalePyramid's `_blur_fast` and `gaussian_blur2d`):
//!   horizontal pass, then vertical, each on the reflect-padded plane,
//!   `out = p[0]·k₀; out = fma(p[t], k_t, out)` for `t = 1..k` (kornia's `_gaussian_blur2d_cpu`
//!   order; PyTorch's `addcmul_` and convolutions fuse the multiply-add, and so does this, which
//!   makes the scale space bit-identical to kornia's on x86 CPUs).
//! - **Bilinear resize** ([`resize_bilinear`], `F.interpolate(mode="bilinear")`): per axis the scale
//!   is `(in − 1)/(out − 1)` with `align_corners=True` (source `= scale·d`), else `in/out` (source
//!   `= scale·(d + ½) − ½`, negative clamped to 0), all in f32; `i₀ = min(⌊src⌋, in − 1)`,
//!   `λ = clamp(src − i₀, 0, 1)`, `i₁ = min(i₀ + 1, in − 1)`; the value is
//!   `t_r = fma(p[r,x₀], 1−λx, p[r,x₁]·λx)` for rows `r = y₀, y₁`, then `fma(t₀, 1−λy, t₁·λy)`
//!   (PyTorch's `t0·w0 + t1·w1` as its compiler contracts it).
//! - **`pyrdown`** ([`pyrdown`], the levels of `extract_patches_from_pyramid`): 5×5 binomial blur
//!   `[1 4 6 4 1]ᵀ[1 4 6 4 1]/256` with reflect border, then bilinear resize to `(⌊H/2⌋, ⌊W/2⌋)`
//!   with `align_corners=False`.
//!
//! **Scale space** ([`ScaleSpace`]): the first level is the input doubled with
//! `F.interpolate(scale_factor=2, bilinear, align_corners=True)` (so `(2H, 2W)`, source
//! `d·(H−1)/(2H−1)`), blurred from the assumed input blur 1.0 to σ₀ = 1.6 by
//! `σ = √(1.6² − 1²)`. Each octave has `3 + 3 = 6` levels of octave-relative blur
//! `σ_l = 1.6·2^{l/3}`; level `l` is level `l − 1` blurred by `σ_{l−1}·√(2^{2/3} − 1)` (the same
//! five kernels in every octave). When a kernel is longer than the plane's shorter side, kornia
//! falls back to `gaussian_blur2d` with the size clamped to the largest odd number ≤ that side
//! (and the f32 kernel of [`gaussian_kernel_f32`]). The next octave starts from level 3 resized to
//! `(⌊H/2⌋, ⌊W/2⌋)` with `align_corners=True`; octaves are added while `min(⌊H/2⌋, ⌊W/2⌋) > 32`.
//! Octave pixel `(u, v)` is input pixel `(u·(W−1)/(W_o−1), v·(H−1)/(H_o−1))`.
//! The DoG of an octave is `level[l+1] − level[l]`, `l = 0..5`.
//!
//! Blurs run in fixed row bands (64 rows), one work unit each, so results do not depend on the
//! thread count.

use crate::core::image::GrayImage;
use crate::core::parallel::{for_each_unit, SharedMut};
#[cfg(target_arch = "x86_64")]
use crate::core::simd::{self, Level};
pub use crate::features::sift::pyramid::reflect101;
use crate::features::sift::pyramid::{BAND_LOW_MEMORY, LOW_MEMORY_PLANE_PIXELS};

/// Levels per octave over which the blur doubles (`n_levels`).
pub const N_LEVELS: usize = 3;
/// Levels per octave (`n_levels + extra_levels`).
pub const OCTAVE_LEVELS: usize = 6;
/// Initial blur σ₀.
pub const INIT_SIGMA: f64 = 1.6;
/// ScalePyramid's `min_size`.
pub const MIN_SIZE: usize = 32;

/// ScalePyramid's `get_kernel_size`: `int(8σ + 1)`, made odd.
pub fn kernel_size(sigma: f64) -> usize {
    let k = (2.0 * 4.0 * sigma + 1.0) as usize;
    if k.is_multiple_of(2) {
        k + 1
    } else {
        k
    }
}

/// ScalePyramid's `_make_gaussian_kernel1d(σ, k)` (f64, normalised, rounded to f32).
pub fn pyramid_kernel(sigma: f64, ksize: usize) -> Vec<f32> {
    let half = (ksize / 2) as f64;
    let taps: Vec<f64> = (0..ksize)
        .map(|i| {
            let x = i as f64 - half;
            (-0.5 * (x * x) / (sigma * sigma)).exp()
        })
        .collect();
    let sum: f64 = taps.iter().sum();
    taps.iter().map(|t| (t / sum) as f32).collect()
}

/// kornia's `get_gaussian_kernel1d(k, σ)` computed in f32 (see the module docs).
pub fn gaussian_kernel_f32(ksize: usize, sigma: f32) -> Vec<f32> {
    let mean = (ksize / 2) as f32;
    let mut x: Vec<f32> = (0..ksize).map(|i| i as f32 - mean).collect();
    if ksize.is_multiple_of(2) {
        x.iter_mut().for_each(|v| *v += 0.5);
    }
    let d2: Vec<f32> = x.iter().map(|v| v * v).collect();
    let min = d2.iter().cloned().fold(f32::INFINITY, f32::min);
    let denom = 2.0f32 * (sigma * sigma);
    let g: Vec<f32> = if denom == 0.0 {
        d2.iter().map(|&d| if d - min == 0.0 { 1.0 } else { 0.0 }).collect()
    } else {
        d2.iter().map(|&d| (-(d - min) / denom).exp()).collect()
    };
    let sum: f32 = g.iter().sum();
    g.iter().map(|v| v / sum).collect()
}

/// kornia's `get_gaussian_kernel2d((k, k), (σ, σ))`: row-major `(k, k)`, `k_y[i]·k_x[j]`.
pub fn gaussian_kernel2d_f32(ksize: usize, sigma: f32) -> Vec<f32> {
    let k = gaussian_kernel_f32(ksize, sigma);
    let mut out = Vec::with_capacity(ksize * ksize);
    for &a in &k {
        for &b in &k {
            out.push(a * b);
        }
    }
    out
}

/// `out[i] = fma(a[i], k, out[i])`: one rounding per tap, as PyTorch's CPU kernels compute the
/// accumulation (`addcmul_`, convolutions). Hardware FMA where the SIMD level has it
/// (`crate::core::simd`, `Avx2Fma` and up), else the exact software `mul_add`; the result is the
/// same bits either way.
pub fn fma_accumulate(out: &mut [f32], a: &[f32], k: f32) {
    #[cfg(target_arch = "x86_64")]
    {
        if simd::level() >= Level::Avx2Fma {
            // SAFETY: the level includes both enabled features.
            unsafe { fma_accumulate_x86(out, a, k) };
            return;
        }
    }
    fma_accumulate_generic(out, a, k)
}

#[inline(always)]
fn fma_accumulate_generic(out: &mut [f32], a: &[f32], k: f32) {
    for (o, &v) in out.iter_mut().zip(a) {
        *o = v.mul_add(k, *o);
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn fma_accumulate_x86(out: &mut [f32], a: &[f32], k: f32) {
    fma_accumulate_generic(out, a, k)
}

/// One output row of the bilinear resize: `t_r = fma(p[r, x₀], 1 − λx, p[r, x₁]·λx)` per source
/// row, `out = fma(t₀, 1 − λy, t₁·λy)` (PyTorch's `t0 * w0 + t1 * w1`, contracted to an FMA).
/// Hardware FMA under the same condition as [`fma_accumulate`], with the same bits either way.
fn bilinear_row(out: &mut [f32], r0: &[f32], r1: &[f32], xt: &[(usize, usize, f32, f32)], wy0: f32, wy1: f32) {
    #[cfg(target_arch = "x86_64")]
    {
        if simd::level() >= Level::Avx2Fma {
            // SAFETY: the level includes both enabled features.
            unsafe { bilinear_row_x86(out, r0, r1, xt, wy0, wy1) };
            return;
        }
    }
    bilinear_row_generic(out, r0, r1, xt, wy0, wy1)
}

#[inline(always)]
fn bilinear_row_generic(out: &mut [f32], r0: &[f32], r1: &[f32], xt: &[(usize, usize, f32, f32)], wy0: f32, wy1: f32) {
    for (o, &(x0, x1, wx0, wx1)) in out.iter_mut().zip(xt) {
        let t0 = r0[x0].mul_add(wx0, r0[x1] * wx1);
        let t1 = r1[x0].mul_add(wx0, r1[x1] * wx1);
        *o = t0.mul_add(wy0, t1 * wy1);
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn bilinear_row_x86(
    out: &mut [f32],
    r0: &[f32],
    r1: &[f32],
    xt: &[(usize, usize, f32, f32)],
    wy0: f32,
    wy1: f32,
) {
    bilinear_row_generic(out, r0, r1, xt, wy0, wy1)
}

const BAND: usize = 64;

/// Separable blur with reflect border: horizontal kernel `kx`, then vertical `ky` (odd lengths).
/// Planes of at least [`LOW_MEMORY_PLANE_PIXELS`] run both passes band by band, without a
/// full-size intermediate (each output pixel gets the same operations either way).
pub fn blur_separable(src: &GrayImage, kx: &[f32], ky: &[f32]) -> GrayImage {
    blur_separable_layout(src, kx, ky, src.width * src.height >= LOW_MEMORY_PLANE_PIXELS)
}

fn blur_separable_layout(src: &GrayImage, kx: &[f32], ky: &[f32], low_memory: bool) -> GrayImage {
    let (w, h) = (src.width, src.height);
    let rx = kx.len() / 2;
    let xidx: Vec<usize> = (0..w + 2 * rx).map(|i| reflect101(i as isize - rx as isize, w)).collect();
    let horizontal = |y: usize, padded: &mut [f32], out: &mut [f32]| {
        let row = src.row(y);
        for (p, &i) in padded.iter_mut().zip(&xidx) {
            *p = row[i];
        }
        for (o, &p) in out.iter_mut().zip(&padded[..w]) {
            *o = p * kx[0];
        }
        for (t, &kt) in kx.iter().enumerate().skip(1) {
            fma_accumulate(out, &padded[t..t + w], kt);
        }
    };
    let ry = ky.len() / 2;
    let source_row = |y: usize, t: usize| reflect101(y as isize + t as isize - ry as isize, h);
    // Output row `y` from the horizontal-pass rows; `tmp` holds them from row `first` on.
    let vertical = |y: usize, tmp: &[f32], first: usize, out: &mut [f32]| {
        for (t, &kt) in ky.iter().enumerate() {
            let sy = source_row(y, t) - first;
            let r = &tmp[sy * w..(sy + 1) * w];
            if t == 0 {
                for (o, &p) in out.iter_mut().zip(r) {
                    *o = p * kt;
                }
            } else {
                fma_accumulate(out, r, kt);
            }
        }
    };
    let mut dst = vec![0f32; w * h];
    let dp = SharedMut(dst.as_mut_ptr());
    if !low_memory {
        let bands = h.div_ceil(BAND);
        let mut tmp = vec![0f32; w * h];
        let tp = SharedMut(tmp.as_mut_ptr());
        for_each_unit(bands, |b| {
            let mut padded = vec![0f32; w + 2 * rx];
            for y in b * BAND..((b + 1) * BAND).min(h) {
                // SAFETY: band b writes rows b·BAND..(b+1)·BAND of tmp only.
                let out = unsafe { std::slice::from_raw_parts_mut(tp.at(y * w), w) };
                horizontal(y, &mut padded, out);
            }
        });
        let tmp = &tmp;
        for_each_unit(bands, |b| {
            for y in b * BAND..((b + 1) * BAND).min(h) {
                // SAFETY: band b writes rows b·BAND..(b+1)·BAND of dst only.
                let out = unsafe { std::slice::from_raw_parts_mut(dp.at(y * w), w) };
                vertical(y, tmp, 0, out);
            }
        });
    } else {
        for_each_unit(h.div_ceil(BAND_LOW_MEMORY), |b| {
            let (y0, y1) = (b * BAND_LOW_MEMORY, ((b + 1) * BAND_LOW_MEMORY).min(h));
            // The horizontal-pass rows this band's vertical pass reads (reflected ones included).
            let rows = (y0..y1).flat_map(|y| (0..ky.len()).map(move |t| (y, t))).map(|(y, t)| source_row(y, t));
            let (lo, hi) = rows.fold((usize::MAX, 0), |(lo, hi), r| (lo.min(r), hi.max(r + 1)));
            let mut band = vec![0f32; (hi - lo) * w];
            let mut padded = vec![0f32; w + 2 * rx];
            for (y, out) in (lo..hi).zip(band.chunks_exact_mut(w)) {
                horizontal(y, &mut padded, out);
            }
            for y in y0..y1 {
                // SAFETY: band b writes rows y0..y1 of dst only.
                let out = unsafe { std::slice::from_raw_parts_mut(dp.at(y * w), w) };
                vertical(y, &band, lo, out);
            }
        });
    }
    GrayImage { width: w, height: h, pixels: dst }
}

/// Per destination index along one axis: `(i₀, i₁, 1 − λ, λ)` of PyTorch's linear interpolation.
fn linear_taps(input: usize, output: usize, align_corners: bool) -> Vec<(usize, usize, f32, f32)> {
    let scale: f32 = if align_corners {
        if output > 1 {
            (input - 1) as f32 / (output - 1) as f32
        } else {
            0.0
        }
    } else {
        input as f32 / output as f32
    };
    (0..output)
        .map(|d| {
            let src = if align_corners {
                scale * d as f32
            } else {
                let s = scale * (d as f32 + 0.5) - 0.5;
                if s < 0.0 {
                    0.0
                } else {
                    s
                }
            };
            let i0 = (src.floor() as usize).min(input - 1);
            let lambda = (src - i0 as f32).clamp(0.0, 1.0);
            let i1 = if i0 < input - 1 { i0 + 1 } else { i0 };
            (i0, i1, 1.0 - lambda, lambda)
        })
        .collect()
}

/// `F.interpolate(src, size=(oh, ow), mode="bilinear", align_corners)` (see the module docs).
pub fn resize_bilinear(src: &GrayImage, ow: usize, oh: usize, align_corners: bool) -> GrayImage {
    let xt = linear_taps(src.width, ow, align_corners);
    let yt = linear_taps(src.height, oh, align_corners);
    let mut data = vec![0f32; ow * oh];
    let bands = oh.div_ceil(BAND);
    let dp = SharedMut(data.as_mut_ptr());
    for_each_unit(bands, |b| {
        for (y, &(y0, y1, wy0, wy1)) in yt.iter().enumerate().take(((b + 1) * BAND).min(oh)).skip(b * BAND) {
            let (r0, r1) = (src.row(y0), src.row(y1));
            // SAFETY: band b writes rows b·BAND..(b+1)·BAND only.
            let out = unsafe { std::slice::from_raw_parts_mut(dp.at(y * ow), ow) };
            bilinear_row(out, r0, r1, &xt, wy0, wy1);
        }
    });
    GrayImage { width: ow, height: oh, pixels: data }
}

/// kornia's `pyrdown` (5×5 binomial blur, reflect border, bilinear halving with
/// `align_corners=False`).
pub fn pyrdown(src: &GrayImage) -> GrayImage {
    const K: [f32; 5] = [1.0, 4.0, 6.0, 4.0, 1.0];
    let (w, h) = (src.width, src.height);
    let xidx: Vec<[usize; 5]> =
        (0..w).map(|x| std::array::from_fn(|t| reflect101(x as isize + t as isize - 2, w))).collect();
    let mut blurred = vec![0f32; w * h];
    let bands = h.div_ceil(BAND);
    let bp = SharedMut(blurred.as_mut_ptr());
    for_each_unit(bands, |b| {
        for y in b * BAND..((b + 1) * BAND).min(h) {
            let rows: [&[f32]; 5] = std::array::from_fn(|t| src.row(reflect101(y as isize + t as isize - 2, h)));
            // SAFETY: band b writes rows b·BAND..(b+1)·BAND only.
            let out = unsafe { std::slice::from_raw_parts_mut(bp.at(y * w), w) };
            for (x, o) in out.iter_mut().enumerate() {
                let xi = &xidx[x];
                let mut acc = 0f32;
                for (ty, row) in rows.iter().enumerate() {
                    for (tx, &xx) in xi.iter().enumerate() {
                        acc += row[xx] * ((K[ty] * K[tx]) / 256.0);
                    }
                }
                *o = acc;
            }
        }
    });
    let blurred = GrayImage { width: w, height: h, pixels: blurred };
    resize_bilinear(&blurred, w / 2, h / 2, false)
}

/// Blur of one scale-space step: kornia's `_blur_fast` with the precomputed kernel when it fits
/// the plane, else `gaussian_blur2d` with the clamped size.
fn blur_level(src: &GrayImage, kernel: &[f32], sigma: f64) -> GrayImage {
    let min_dim = src.width.min(src.height);
    if kernel.len() <= min_dim {
        blur_separable(src, kernel, kernel)
    } else {
        let k = if min_dim % 2 == 1 { min_dim } else { min_dim - 1 };
        let k = gaussian_kernel_f32(k.max(1), sigma as f32);
        blur_separable(src, &k, &k)
    }
}

/// The blur σ and kernel of each step: index 0 is the initial blur (1.0 → 1.6 on the doubled
/// image), indices 1..=5 the level-to-level blurs.
pub fn scale_space_kernels() -> Vec<(f64, Vec<f32>)> {
    let mut out = Vec::with_capacity(OCTAVE_LEVELS);
    let s0 = (INIT_SIGMA * INIT_SIGMA - 1.0f64).sqrt().max(0.01);
    out.push((s0, pyramid_kernel(s0, kernel_size(s0))));
    let step = 2f64.powf(1.0 / N_LEVELS as f64);
    let mut cur = INIT_SIGMA;
    for _ in 0..OCTAVE_LEVELS - 1 {
        let delta = cur * (step * step - 1.0).sqrt();
        out.push((delta, pyramid_kernel(delta, kernel_size(delta))));
        cur *= step;
    }
    out
}

/// One octave: its Gaussian levels (empty unless kept) and DoG levels.
#[derive(Debug, Clone)]
pub struct Octave {
    /// The octave's `OCTAVE_LEVELS` Gaussian levels when the scale space keeps them, else empty.
    pub levels: Vec<GrayImage>,
    /// `dog[l − 1] = level l − level (l − 1)` for `l in 1..OCTAVE_LEVELS`.
    pub dog: Vec<GrayImage>,
    /// `((W − 1)/(W_o − 1), (H − 1)/(H_o − 1))`: octave pixels to input pixels (f64, as kornia).
    pub to_image: (f64, f64),
}

/// Iterator-like builder of kornia's scale space, one octave at a time (so that only one octave's
/// planes are alive at once).
pub struct ScaleSpace {
    kernels: Vec<(f64, Vec<f32>)>,
    next_first: Option<GrayImage>,
    input_w: usize,
    input_h: usize,
    keep_levels: bool,
}

impl ScaleSpace {
    /// Starts the scale space of `img` (values as given, kornia expects [0, 1]).
    pub fn new(img: &GrayImage, keep_levels: bool) -> ScaleSpace {
        let kernels = scale_space_kernels();
        let doubled = resize_bilinear(img, img.width * 2, img.height * 2, true);
        let first = blur_level(&doubled, &kernels[0].1, kernels[0].0);
        ScaleSpace { kernels, next_first: Some(first), input_w: img.width, input_h: img.height, keep_levels }
    }

    /// The next octave, or `None` after the last.
    pub fn next_octave(&mut self) -> Option<Octave> {
        let first = self.next_first.take()?;
        let to_image = (
            (self.input_w as f64 - 1.0) / ((first.width as f64 - 1.0).max(1.0)),
            (self.input_h as f64 - 1.0) / ((first.height as f64 - 1.0).max(1.0)),
        );
        let mut dog = Vec::with_capacity(OCTAVE_LEVELS - 1);
        let mut levels = Vec::new();
        let mut prev = first;
        for l in 1..OCTAVE_LEVELS {
            let (sigma, k) = &self.kernels[l];
            let cur = blur_level(&prev, k, *sigma);
            if l == N_LEVELS {
                // The next octave's first level, made now rather than from a copy of this level
                // kept to the end of the octave.
                let (h2, w2) = (cur.height / 2, cur.width / 2);
                if h2.min(w2) > MIN_SIZE {
                    self.next_first = Some(resize_bilinear(&cur, w2, h2, true));
                }
            }
            if self.keep_levels {
                let pixels = cur.pixels.iter().zip(&prev.pixels).map(|(a, b)| a - b).collect();
                dog.push(GrayImage { width: cur.width, height: cur.height, pixels });
                levels.push(std::mem::replace(&mut prev, cur));
            } else {
                // The previous level is needed only for this difference, so the DoG level takes
                // its buffer (the same f32 subtraction `cur − prev`, one plane less alive).
                let mut d = std::mem::replace(&mut prev, cur);
                for (v, &a) in d.pixels.iter_mut().zip(&prev.pixels) {
                    *v = a - *v;
                }
                dog.push(d);
            }
        }
        if self.keep_levels {
            levels.push(prev);
        }
        Some(Octave { levels, dog, to_image })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The banded layout gives the one-pass layout's planes bit for bit, including heights
    /// shorter than the kernel and partial bands.
    #[test]
    fn low_memory_blur_equals_full_intermediate_blur() {
        let mut state = 0x1234_5678_u32;
        for (w, h) in [(300, 257), (40, 3), (17, 1), (5, 130)] {
            let pixels = (0..w * h)
                .map(|_| {
                    state ^= state << 13;
                    state ^= state >> 17;
                    state ^= state << 5;
                    (state % 256) as f32 / 255.0
                })
                .collect();
            let img = GrayImage { width: w, height: h, pixels };
            for (sigma, k) in scale_space_kernels() {
                let ky = gaussian_kernel_f32(k.len().min(h | 1).max(1), sigma as f32);
                let full = blur_separable_layout(&img, &k, &ky, false);
                let banded = blur_separable_layout(&img, &k, &ky, true);
                let bits = |g: &GrayImage| g.pixels.iter().map(|v| v.to_bits()).collect::<Vec<_>>();
                assert_eq!(bits(&full), bits(&banded), "{w}×{h}, σ {sigma}");
                assert_ne!(bits(&full), bits(&img), "{w}×{h}, σ {sigma}: not blurred");
            }
        }
    }
}
