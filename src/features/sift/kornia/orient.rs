//! `LAFOrienter(19)`: the dominant gradient orientation of each LAF's 19×19 patch
//! (`PatchDominantGradientOrientation(19, 36 bins)`), added to the LAF's orientation.
//!
//! On the patch `P` (from [`super::patches`], sampled with the detector's upright LAF):
//! 1. Sobel gradients on the replicate-padded patch, `g_x = (d[i−1] + 2d[i] + d[i+1])/8` with
//!    `d = P[·, j+1] − P[·, j−1]` (rows `i`), `g_y` likewise along columns.
//! 2. Where `g_x² + g_y² > 0`: magnitude `√(g_x² + g_y² + 1e-8)`, angle
//!    `θ = atan2(g_y, g_x + 1e-8) + 2π`; elsewhere magnitude 0, angle `2π` (radians; the angle is
//!    measured from `+x` towards `+y`, y down).
//! 3. The magnitude is weighted by kornia's 19×19 Gaussian (`get_gaussian_kernel2d`, σ = 19/6).
//! 4. 36-bin histogram with linear vote splitting: `o = 36·(θ + π)/(2π)`, bin `⌊o⌋ mod 36` gets
//!    `(1 − frac)·m`, the next bin `frac·m`, accumulated pixel by pixel (row-major), all first votes
//!    then all second votes (PyTorch's two `scatter_add_`); the histogram is divided by 361.
//! 5. Circular smoothing with kornia's discrete Gaussian `get_gaussian_discrete_kernel1d(5, 1.6)`
//!    ([`ANGULAR_SMOOTH`]: `e^{−σ²} I_|n|(σ²)` normalised, kornia's f32 Bessel approximations).
//! 6. The first maximal bin `b` is refined by a parabola through its neighbours,
//!    `c = ½(l − r)/(l + r − 2v)` (0 when the denominator is 0); the patch angle is
//!    `φ = −(2π(b + c)/36 − π)` radians.
//!
//! The LAF then turns by `φ` (kornia's `set_laf_orientation` from the upright orientation 0):
//! `A ← A·R`, `R = [[cos α, sin α], [−sin α, cos α]]`, `α = deg2rad(rad2deg(φ))` in f32, so a
//! diagonal `A = diag(a, b)` becomes `[[a cos α, a sin α], [−b sin α, b cos α]]`.

use crate::features::sift::kornia::pyramid::gaussian_kernel2d_f32;

/// Patch size of the orienter.
pub const PATCH: usize = 19;
/// Histogram bins.
pub const BINS: usize = 36;

/// kornia's `get_gaussian_discrete_kernel1d(5, 1.6)` in f32, as its Bessel-function approximations
/// give it (the exact series agrees to 1e-7, see the tests).
pub const ANGULAR_SMOOTH: [f32; 5] = [0.119_062_49, 0.231_123_63, 0.299_627_8, 0.231_123_63, 0.119_062_49];

/// The exact discrete Gaussian `e^{−t} I_|n|(t) / Σ`, `t = σ²`, from the power series of the
/// modified Bessel functions (f64), for checking [`ANGULAR_SMOOTH`].
pub fn discrete_gaussian_exact(ksize: usize, sigma: f64) -> Vec<f64> {
    let t = sigma * sigma;
    let bessel = |n: usize| -> f64 {
        // I_n(t) = Σ_k (t/2)^{2k+n} / (k! (k+n)!)
        let mut term = (t / 2.0).powi(n as i32) / (1..=n).map(|v| v as f64).product::<f64>();
        let mut sum = 0.0;
        for k in 0..60 {
            sum += term;
            term *= (t / 2.0) * (t / 2.0) / ((k + 1) as f64 * (k + 1 + n) as f64);
        }
        sum * (-t).exp()
    };
    let half = ksize / 2;
    let v: Vec<f64> = (0..ksize).map(|i| bessel((i as isize - half as isize).unsigned_abs())).collect();
    let s: f64 = v.iter().sum();
    v.iter().map(|x| x / s).collect()
}

/// Sobel (`/8`) or central-difference (`/2`) gradients of a square patch with replicate padding.
pub fn gradients(p: &[f32], n: usize, sobel: bool) -> (Vec<f32>, Vec<f32>) {
    let at = |i: isize, j: isize| p[(i.clamp(0, n as isize - 1) as usize) * n + j.clamp(0, n as isize - 1) as usize];
    let mut gx = vec![0f32; n * n];
    let mut gy = vec![0f32; n * n];
    for i in 0..n as isize {
        for j in 0..n as isize {
            let dx = |r: isize| at(r, j + 1) - at(r, j - 1);
            let dy = |c: isize| at(i + 1, c) - at(i - 1, c);
            let k = i as usize * n + j as usize;
            if sobel {
                gx[k] = (dx(i - 1) + 2.0f32 * dx(i) + dx(i + 1)) / 8.0;
                gy[k] = (dy(j - 1) + 2.0f32 * dy(j) + dy(j + 1)) / 8.0;
            } else {
                gx[k] = dx(i) / 2.0;
                gy[k] = dy(j) / 2.0;
            }
        }
    }
    (gx, gy)
}

/// kornia's `_gradient_magnitude_orientation`: `(magnitude, angle in [π, 3π])`.
#[inline]
pub fn magnitude_orientation(gx: f32, gy: f32, eps: f32) -> (f32, f32) {
    let two_pi = std::f64::consts::TAU as f32;
    let sq = gx * gx + gy * gy;
    if sq > 0.0 {
        ((sq + eps).sqrt(), gy.atan2(gx + eps) + two_pi)
    } else {
        (0.0, two_pi)
    }
}

/// Reusable state of the orienter (the weighting window).
pub struct Orienter {
    weighting: Vec<f32>,
}

impl Default for Orienter {
    fn default() -> Self {
        Orienter { weighting: gaussian_kernel2d_f32(PATCH, PATCH as f32 / 6.0) }
    }
}

impl Orienter {
    /// The patch angle `φ` in radians (see the module docs).
    pub fn angle(&self, patch: &[f32]) -> f32 {
        let n = PATCH;
        let pi = std::f64::consts::PI as f32;
        let two_pi = std::f64::consts::TAU as f32;
        let (gx, gy) = gradients(patch, n, true);
        let mut bin0 = vec![0usize; n * n];
        let mut w0 = vec![0f32; n * n];
        let mut w1 = vec![0f32; n * n];
        for k in 0..n * n {
            let (mag, ori) = magnitude_orientation(gx[k], gy[k], 1e-8);
            let mag = mag * self.weighting[k];
            let o = (BINS as f32 * (ori + pi)) / two_pi;
            let b0 = o.floor();
            let frac = o - b0;
            // b0 is an integer (or NaN, which `as` maps to 0 either way): integer modulo.
            bin0[k] = (b0 as i64).rem_euclid(BINS as i64) as usize;
            w0[k] = (1.0 - frac) * mag;
            w1[k] = frac * mag;
        }
        let mut hist = [0f32; BINS];
        for k in 0..n * n {
            hist[bin0[k]] += w0[k];
        }
        for k in 0..n * n {
            hist[(bin0[k] + 1) % BINS] += w1[k];
        }
        let area = (n * n) as f32;
        hist.iter_mut().for_each(|v| *v /= area);
        let mut smooth = [0f32; BINS];
        for (b, s) in smooth.iter_mut().enumerate() {
            let mut acc = 0f32;
            for (t, &kt) in ANGULAR_SMOOTH.iter().enumerate() {
                acc += kt * hist[(b + BINS + t - 2) % BINS];
            }
            *s = acc;
        }
        let mut idx = 0;
        for b in 1..BINS {
            if smooth[b] > smooth[idx] {
                idx = b;
            }
        }
        let left = smooth[(idx + BINS - 1) % BINS];
        let right = smooth[(idx + 1) % BINS];
        let center = smooth[idx];
        let denom = left + right - 2.0 * center;
        let c = if denom != 0.0 { 0.5f32 * (left - right) / denom } else { 0.0 };
        -((two_pi * (idx as f32 + c) / BINS as f32) - pi)
    }
}

/// `set_laf_orientation` of an upright LAF to the patch angle `phi` (radians).
pub fn rotate_laf(laf: &[[f32; 3]; 2], phi: f32) -> [[f32; 3]; 2] {
    let deg = phi * (180.0f64 / std::f64::consts::PI) as f32;
    // get_laf_orientation of the upright LAF is atan2(a01, a00)·180/π = 0; rotate by deg − 0.
    let prev = laf[0][1].atan2(laf[0][0]) * (180.0f64 / std::f64::consts::PI) as f32;
    let delta = deg - prev;
    let rad = delta * (std::f64::consts::PI / 180.0) as f32;
    let (s, c) = (rad.sin(), rad.cos());
    let a = [[laf[0][0], laf[0][1]], [laf[1][0], laf[1][1]]];
    // A·R with R = [[c, s], [−s, c]].
    [
        [a[0][0] * c + a[0][1] * -s, a[0][0] * s + a[0][1] * c, laf[0][2]],
        [a[1][0] * c + a[1][1] * -s, a[1][0] * s + a[1][1] * c, laf[1][2]],
    ]
}
