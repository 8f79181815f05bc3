//! Image planes and the filters of OpenCV's SIFT scale space, with OpenCV's exact semantics.
//!
//! Images are [`GrayImage`]s: row-major `(H, W)` f32, pixel `(x, y)` at column `x`, row `y`, pixel
//! centres at integer coordinates.
//!
//! - Gaussian kernel (`cv::getGaussianKernel`, as `GaussianBlur(src, dst, Size(), σ, σ)` builds it
//!   for float images): size `n = cvRound(8σ + 1) | 1`, taps `k_i ∝ exp(−(i − (n−1)/2)² / (2σ²))`
//!   normalised to sum 1 in f64 and rounded to f32. The blur is separable (rows, then columns),
//!   border `BORDER_REFLECT_101` (`gfedcb|abcdefgh|gfedcba`).
//! - ×2 upsampling (`cv::resize(…, INTER_LINEAR)` on a float image): destination pixel `d` samples
//!   the source at `(d + 0.5)/2 − 0.5`, i.e. taps `(0.25, 0.75)` / `(0.75, 0.25)`, with the
//!   sample clamped to the first/last pixel at the borders; horizontal pass first.
//! - ½ downsampling (`cv::resize(…, Size(W/2, H/2), INTER_NEAREST)`): destination `(x, y)` takes
//!   source `(min(⌊x·W/⌊W/2⌋⌋, W−1), min(⌊y·H/⌊H/2⌋⌋, H−1))` (`2x` for even sizes).
//!
//! `cvRound` is round-half-to-even. Blurs run in fixed row bands (64 rows), one work unit each, so
//! results do not depend on the thread count.

use crate::core::image::GrayImage;
use crate::core::parallel::{for_each_unit, SharedMut};
use crate::core::simd::{max, min};

/// OpenCV's `cvRound` for doubles (round half to even).
#[inline]
pub fn cv_round(v: f64) -> i64 {
    v.round_ties_even() as i64
}

/// OpenCV's `borderInterpolate(p, len, BORDER_REFLECT_101)`.
#[inline]
pub fn reflect101(mut p: isize, len: usize) -> usize {
    let len = len as isize;
    if len == 1 {
        return 0;
    }
    while p < 0 || p >= len {
        if p < 0 {
            p = -p;
        } else {
            p = 2 * len - p - 2;
        }
    }
    p as usize
}

/// The f32 Gaussian kernel OpenCV's `GaussianBlur` uses for a float image and `sigma`.
pub fn gaussian_kernel(sigma: f64) -> Vec<f32> {
    let n = (cv_round(sigma * 4.0 * 2.0 + 1.0) | 1) as usize;
    let scale2x = -0.125 / (sigma * sigma);
    let half = (n - 1) / 2;
    // Doubled coordinate x = 2i − (n − 1), as OpenCV's bit-exact kernel builder.
    let mut values = Vec::with_capacity(half);
    let mut sum = 0f64;
    for i in 0..half {
        let x = 2 * i as i64 + 1 - n as i64;
        let t = ((x * x) as f64 * scale2x).exp();
        values.push(t);
        sum += t;
    }
    sum = sum * 2.0 + 1.0;
    let mul = 1.0 / sum;
    let mut k = vec![0f32; n];
    for i in 0..half {
        let t = (values[i] * mul) as f32;
        k[i] = t;
        k[n - 1 - i] = t;
    }
    k[half] = mul as f32;
    k
}

const BAND: usize = 64;

/// Reusable f32 buffers. A pyramid of a 960×720 photo touches well over 100 MB; memory fresh from
/// the allocator page-faults on first touch (measured: ~20% of the single-thread extraction time
/// was system time), so planes that are no longer needed are handed back and reused.
#[derive(Default)]
pub struct BufferPool {
    free: Vec<Vec<f32>>,
}

impl BufferPool {
    /// A buffer of `len` values with unspecified contents (callers overwrite all of it): the
    /// smallest free one that is large enough, else a new one.
    pub fn take(&mut self, len: usize) -> Vec<f32> {
        let best =
            (0..self.free.len()).filter(|&i| self.free[i].capacity() >= len).min_by_key(|&i| self.free[i].capacity());
        match best {
            Some(i) => {
                let mut v = self.free.swap_remove(i);
                v.truncate(len);
                v.resize(len, 0.0);
                v
            }
            // calloc'ed: pages are mapped lazily, by whichever work unit writes them first.
            None => vec![0f32; len],
        }
    }

    /// Returns a buffer to the pool.
    pub fn give(&mut self, v: Vec<f32>) {
        self.free.push(v);
    }
}

/// Separable Gaussian blur with OpenCV's kernel and `BORDER_REFLECT_101`.
pub fn gaussian_blur(src: &GrayImage, sigma: f64) -> GrayImage {
    let mut pool = BufferPool::default();
    blur_impl(src, sigma, &mut pool, None)
}

/// [`gaussian_blur`] of `src`, together with the difference `blurred − src` (a DoG layer),
/// computed band by band while the blurred rows are still in cache. Buffers come from `pool`.
pub fn gaussian_blur_and_difference(src: &GrayImage, sigma: f64, pool: &mut BufferPool) -> (GrayImage, GrayImage) {
    let mut diff = pool.take(src.width * src.height);
    let blurred = blur_impl(src, sigma, pool, Some(&mut diff));
    (blurred, GrayImage { width: src.width, height: src.height, pixels: diff })
}

fn blur_impl(src: &GrayImage, sigma: f64, pool: &mut BufferPool, diff: Option<&mut Vec<f32>>) -> GrayImage {
    let k = gaussian_kernel(sigma);
    let r = k.len() / 2;
    // Taps from the centre outwards: side[0] = k_r, side[j] = k_{r+j}.
    let side = &k[r..];
    let (w, h) = (src.width, src.height);
    let mut tmp = pool.take(w * h);
    let bands = h.div_ceil(BAND);
    // Row pass.
    let tp = SharedMut(tmp.as_mut_ptr());
    let xidx: Vec<usize> = (0..w + 2 * r).map(|i| reflect101(i as isize - r as isize, w)).collect();
    for_each_unit(bands, |b| {
        let mut padded = vec![0f32; w + 2 * r];
        for y in b * BAND..((b + 1) * BAND).min(h) {
            let row = src.row(y);
            padded[r..r + w].copy_from_slice(row);
            for i in (0..r).chain(r + w..w + 2 * r) {
                padded[i] = row[xidx[i]];
            }
            // SAFETY: band b writes rows b·BAND..(b+1)·BAND of tmp only.
            let out = unsafe { std::slice::from_raw_parts_mut(tp.at(y * w), w) };
            let taps: Vec<(&[f32], &[f32])> =
                (0..=r).map(|j| (&padded[r + j..r + j + w], &padded[r - j..r - j + w])).collect();
            symmetric_fir(out, side, &taps);
        }
    });
    // Column pass (and the difference, when asked for).
    let mut dst = pool.take(w * h);
    let dp = SharedMut(dst.as_mut_ptr());
    let diffp = diff.map(|d| SharedMut(d.as_mut_ptr()));
    let tmp_ref = &tmp;
    for_each_unit(bands, |b| {
        let tmp = tmp_ref;
        for y in b * BAND..((b + 1) * BAND).min(h) {
            // SAFETY: band b writes rows b·BAND..(b+1)·BAND of dst (and diff) only.
            let out = unsafe { std::slice::from_raw_parts_mut(dp.at(y * w), w) };
            let taps: Vec<(&[f32], &[f32])> = (0..=r)
                .map(|j| {
                    let up = reflect101(y as isize - j as isize, h);
                    let dn = reflect101(y as isize + j as isize, h);
                    (&tmp[up * w..(up + 1) * w], &tmp[dn * w..(dn + 1) * w])
                })
                .collect();
            symmetric_fir(out, side, &taps);
            if let Some(diffp) = diffp {
                // SAFETY: as for dst.
                let d = unsafe { std::slice::from_raw_parts_mut(diffp.at(y * w), w) };
                for ((d, &a), &s) in d.iter_mut().zip(out.iter()).zip(src.row(y)) {
                    *d = a - s;
                }
            }
        }
    });
    pool.give(tmp);
    GrayImage { width: w, height: h, pixels: dst }
}

// `out[x] = side[0]·c[x] + Σ_{j=1..r} side[j]·(p_j[x] + m_j[x])`, accumulated in that order for
// every `x`, where `rows[0].0 = c` and `rows[j] = (p_j, m_j)` are rows of `out.len()` samples. The
// order of operations per output is fixed, so no vector width changes the result.
crate::core::simd::multiversion! {
    fn symmetric_fir(out: &mut [f32], side: &[f32], rows: &[(&[f32], &[f32])]) {
        // Blocks of LANES outputs stay in registers across all taps.
        const LANES: usize = 32;
        let n = out.len();
        let r = side.len() - 1;
        let centre = rows[0].0;
        let mut x = 0;
        while x + LANES <= n {
            let mut acc = [0f32; LANES];
            let c = &centre[x..x + LANES];
            for l in 0..LANES {
                acc[l] = side[0] * c[l];
            }
            for j in 1..=r {
                let kj = side[j];
                let (p, m) = (&rows[j].0[x..x + LANES], &rows[j].1[x..x + LANES]);
                for l in 0..LANES {
                    acc[l] += kj * (p[l] + m[l]);
                }
            }
            out[x..x + LANES].copy_from_slice(&acc);
            x += LANES;
        }
        for x in x..n {
            let mut acc = side[0] * centre[x];
            for j in 1..=r {
                acc += side[j] * (rows[j].0[x] + rows[j].1[x]);
            }
            out[x] = acc;
        }
    }
}

/// `cv::resize(src, 2W×2H, INTER_LINEAR)` for a float image.
pub fn upsample2_linear(src: &GrayImage) -> GrayImage {
    let (w, h) = (src.width, src.height);
    let (dw, dh) = (2 * w, 2 * h);
    // Per destination index: (source index, weight of the next source sample).
    let taps = |d: usize, len: usize| -> (usize, f32) {
        let f = (d as f64 + 0.5) * 0.5 - 0.5;
        let s = f.floor();
        let frac = (f - s) as f32;
        let s = s as isize;
        if s < 0 {
            (0, 0.0)
        } else if s as usize >= len - 1 {
            (len - 1, 0.0)
        } else {
            (s as usize, frac)
        }
    };
    let xt: Vec<(usize, f32)> = (0..dw).map(|d| taps(d, w)).collect();
    let mut hor = vec![0f32; dw * h];
    let hp = SharedMut(hor.as_mut_ptr());
    for_each_unit(h.div_ceil(BAND), |b| {
        for y in b * BAND..((b + 1) * BAND).min(h) {
            let row = src.row(y);
            // SAFETY: band b writes rows b·BAND..(b+1)·BAND of hor only.
            let out = unsafe { std::slice::from_raw_parts_mut(hp.at(y * dw), dw) };
            for (o, &(s, a)) in out.iter_mut().zip(&xt) {
                let next = if a != 0.0 { row[s + 1] } else { 0.0 };
                *o = row[s] * (1.0 - a) + next * a;
            }
        }
    });
    let mut dst = vec![0f32; dw * dh];
    let dp = SharedMut(dst.as_mut_ptr());
    let hor = &hor;
    for_each_unit(dh.div_ceil(BAND), |b| {
        for dy in b * BAND..((b + 1) * BAND).min(dh) {
            let (s, bw) = taps(dy, h);
            let r0 = &hor[s * dw..(s + 1) * dw];
            // SAFETY: band b writes rows b·BAND..(b+1)·BAND of dst only.
            let out = unsafe { std::slice::from_raw_parts_mut(dp.at(dy * dw), dw) };
            if bw == 0.0 {
                out.copy_from_slice(r0);
            } else {
                let r1 = &hor[(s + 1) * dw..(s + 2) * dw];
                for ((o, &p), &q) in out.iter_mut().zip(r0).zip(r1) {
                    *o = p * (1.0 - bw) + q * bw;
                }
            }
        }
    });
    GrayImage { width: dw, height: dh, pixels: dst }
}

/// `cv::resize(src, Size(W/2, H/2), INTER_NEAREST)`; `W, H ≥ 2`.
pub fn downsample_nearest_half(src: &GrayImage) -> GrayImage {
    let (dw, dh) = (src.width / 2, src.height / 2);
    let fx = src.width as f64 / dw as f64;
    let fy = src.height as f64 / dh as f64;
    let xs: Vec<usize> = (0..dw).map(|x| ((x as f64 * fx).floor() as usize).min(src.width - 1)).collect();
    let mut data = Vec::with_capacity(dw * dh);
    for y in 0..dh {
        let sy = ((y as f64 * fy).floor() as usize).min(src.height - 1);
        let row = src.row(sy);
        data.extend(xs.iter().map(|&x| row[x]));
    }
    GrayImage { width: dw, height: dh, pixels: data }
}

/// `hi[x]` / `lo[x]`: max / min of `plane` over rows `r − 1..=r + 1`, columns `x − 1..=x + 1`, for
/// `x in 1..w − 1` (`1 ≤ r < h − 1`); `col` is scratch of `2w` values.
pub(crate) fn block_extremes(plane: &GrayImage, r: usize, col: &mut [f32], hi: &mut [f32], lo: &mut [f32]) {
    block_extremes_rows([plane.row(r - 1), plane.row(r), plane.row(r + 1)], col, hi, lo);
}

crate::core::simd::multiversion! {
    pub(crate) fn block_extremes_rows(rows: [&[f32]; 3], col: &mut [f32], hi: &mut [f32], lo: &mut [f32]) {
        let [a, b, c] = rows;
        let w = a.len();
        let (col_hi, col_lo) = col.split_at_mut(w);
        for x in 0..w {
            col_hi[x] = max(max(a[x], b[x]), c[x]);
            col_lo[x] = min(min(a[x], b[x]), c[x]);
        }
        for x in 1..w - 1 {
            hi[x] = max(max(col_hi[x - 1], col_hi[x]), col_hi[x + 1]);
            lo[x] = min(min(col_lo[x - 1], col_lo[x]), col_lo[x + 1]);
        }
    }
}

crate::core::simd::multiversion! {
    /// `pass[x]`: `v[x]` is the max or the min of its 3×3×3 block (`hi`, `lo`: the 3×3 block extremes
    /// of the layers below, at and above), for `x in from..to`. A voxel `≥` (`≤`) all 26 neighbours
    /// passes, so this screens the exact extremum tests without changing their result.
    pub(crate) fn screen_row(v: &[f32], hi: [&[f32]; 3], lo: [&[f32]; 3], from: usize, to: usize, pass: &mut [bool]) {
        let ([h0, h1, h2], [l0, l1, l2]) = (hi, lo);
        for x in from..to {
            let (bh, bl) = (max(max(h0[x], h1[x]), h2[x]), min(min(l0[x], l1[x]), l2[x]));
            pass[x] = (v[x] >= bh) | (v[x] <= bl);
        }
    }
}
