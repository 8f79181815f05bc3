//! The epipolar primitives that the estimators, the refinement and the metrics share: the
//! calibration matrix, calibrated coordinates, `F = K1⁻ᵀ E K0⁻¹`, and the terms of the epipolar
//! constraint at one correspondence, from which the Sampson and symmetric distances are built.
//!
//! For `x̃1ᵀ F x̃0 = 0` (`x̃ = [x, y, 1]ᵀ`) the terms are the epipolar line of `x0` in image 1,
//! `l = F x̃0`, the epipolar line of `x1` in image 0, `l' = Fᵀ x̃1`, and the algebraic error
//! `e = x̃1ᵀ F x̃0`. The Sampson distance is `|e| / √D` with `D = l₁² + l₂² + l'₁² + l'₂²`, the
//! squared norm of the gradient of `e` with respect to the four coordinates (so `|e| / √D` is the
//! first-order distance of the correspondence, a point of ℝ⁴, to the surface `x̃1ᵀ F x̃0 = 0`).
//!
//! The terms are evaluated here only, so the estimator's residuals and loss, the refinement's
//! Jacobian and the metrics see the same values.

use super::linalg::{self, Mat3, Point};

/// Calibration matrix `K = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]` (focal lengths and principal
/// point in pixels, no skew).
pub fn intrinsics(fx: f64, fy: f64, cx: f64, cy: f64) -> Mat3 {
    [[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]]
}

/// Calibrated coordinates of the pixel point `p`: `K⁻¹ [x, y, 1]ᵀ` dehomogenised, from
/// `k_inv = K⁻¹` (the inverse is taken once by the caller, which also reports a singular K).
#[inline]
pub(crate) fn calibrate(k_inv: &Mat3, p: &Point) -> Point {
    let v = linalg::mul_vec(k_inv, &[p[0], p[1], 1.0]);
    [v[0] / v[2], v[1] / v[2]]
}

/// `F = K1⁻ᵀ E K0⁻¹`: the pixel fundamental matrix of the calibrated essential matrix `e`, from
/// `k0_inv = K0⁻¹` and `k1_inv = K1⁻¹`.
#[inline]
pub(crate) fn fundamental_from_essential_inv(e: &Mat3, k0_inv: &Mat3, k1_inv: &Mat3) -> Mat3 {
    linalg::mul(&linalg::mul(&linalg::transpose(k1_inv), e), k0_inv)
}

/// The terms of `x̃1ᵀ F x̃0 = 0` at the correspondence `a = x0`, `b = x1` (see the module
/// documentation).
#[derive(Debug, Clone, Copy)]
pub(crate) struct EpipolarTerms {
    /// `e = x̃1ᵀ F x̃0`.
    pub e: f64,
    /// `l = F x̃0`, the epipolar line of `x0` in image 1.
    pub l: [f64; 3],
    /// `l' = Fᵀ x̃1`, the epipolar line of `x1` in image 0.
    pub lt: [f64; 3],
}

impl EpipolarTerms {
    // Written out rather than through `linalg::mul_vec`: the scoring loop evaluates this for every
    // correspondence of every hypothesis, and the explicit form (no multiplication by the
    // homogeneous 1, no transposed copy of F) gives the same bits.
    #[inline]
    pub fn new(f: &Mat3, a: &Point, b: &Point) -> Self {
        let l = [
            f[0][0] * a[0] + f[0][1] * a[1] + f[0][2],
            f[1][0] * a[0] + f[1][1] * a[1] + f[1][2],
            f[2][0] * a[0] + f[2][1] * a[1] + f[2][2],
        ];
        let lt = [
            f[0][0] * b[0] + f[1][0] * b[1] + f[2][0],
            f[0][1] * b[0] + f[1][1] * b[1] + f[2][1],
            f[0][2] * b[0] + f[1][2] * b[1] + f[2][2],
        ];
        EpipolarTerms { e: b[0] * l[0] + b[1] * l[1] + l[2], l, lt }
    }

    /// The Sampson denominator `D = l₁² + l₂² + l'₁² + l'₂²`.
    #[inline]
    pub fn sampson_den(&self) -> f64 {
        self.l[0] * self.l[0] + self.l[1] * self.l[1] + self.lt[0] * self.lt[0] + self.lt[1] * self.lt[1]
    }

    /// The squared Sampson distance `e² / D`; +∞ when `D = 0`, NaN for NaN terms (kornia's
    /// `sampson_epipolar_distance`, which the metrics reproduce).
    #[inline]
    pub fn sampson_sq(&self) -> f64 {
        let den = self.sampson_den();
        if den == 0.0 {
            f64::INFINITY
        } else {
            self.e * self.e / den
        }
    }

    /// The Sampson distance `|e| / √D`; +∞ unless `D > 0` (so a NaN denominator is no inlier).
    #[inline]
    pub fn sampson(&self) -> f64 {
        let den = self.sampson_den();
        if den > 0.0 {
            self.e.abs() / den.sqrt()
        } else {
            f64::INFINITY
        }
    }
}

/// Sampson distance of the correspondence `a = x0`, `b = x1` under `x̃1ᵀ F x̃0 = 0`, not squared:
/// `|x̃1ᵀ F x̃0| / √((F x̃0)₁² + (F x̃0)₂² + (Fᵀ x̃1)₁² + (Fᵀ x̃1)₂²)`, in the units of the points (pixels
/// for a pixel F); +∞ when the denominator is not positive.
pub fn sampson(f: &Mat3, a: &Point, b: &Point) -> f64 {
    EpipolarTerms::new(f, a, b).sampson()
}
