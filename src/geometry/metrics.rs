//! Evaluation metrics as the OpenGlue paper and code (`utils/metrics.py`), kornia 0.9.2 and
//! SuperGlue define them.
//!
//! - Epipolar distances (kornia `symmetrical_epipolar_distance`, `sampson_epipolar_distance`), for
//!   `x̃1ᵀ F x̃0 = 0` with `l = F x̃0`, `l' = Fᵀ x̃1`, `e = x̃1ᵀ F x̃0`:
//!   symmetric `e² (1/(l₁² + l₂²) + 1/(l'₁² + l'₂²))` (∞ when either line has `a = b = 0`),
//!   Sampson `e² / (l₁² + l₂² + l'₁² + l'₂²)` (∞ when the denominator is 0); squared by default,
//!   the square root otherwise.
//! - Precision and matching score (OpenGlue `AccuracyUsingEpipolarDist`): matched keypoints are
//!   normalised with their intrinsics, `K⁻¹ x̃` (OpenGlue's `((x − cx)/fx, (y − cy)/fy)` for a K
//!   without skew, up to rounding); a match is correct when the
//!   *squared* symmetric epipolar distance w.r.t. the ground-truth `E = [t]ₓ R` is `< 5e-4`;
//!   precision = correct / matches, matching score = correct / detected keypoints in image 0; both 0
//!   without matches.
//! - Pose error (degrees): rotation `|acos(clip((tr(Rᵀ R̂) − 1)/2, −1, 1))|`, translation
//!   `a = acos(cos∠(t, t̂))`, taken as `min(a, 180° − a)`; the pose error is the maximum of the two.
//! - Pose AUC (SuperGlue `pose_auc`, OpenGlue `CameraPoseAUC`): sort the errors, recall
//!   `(i + 1)/n`, prepend (0, 0), integrate recall over error by the trapezoid rule up to the
//!   threshold `τ` (errors from `searchsorted(errors, τ)` on are cut, the last recall is held to
//!   `τ`), divide by `τ`. Failures count as `∞` errors.
//! - mAA@10° (Image Matching Challenge): the mean over `τ ∈ {1, 2, …, 10}` degrees of the fraction
//!   of pairs with pose error (the maximum of rotation and translation errors) `< τ`, `≤ 10` at
//!   `τ = 10` (the closed last bin of the challenge's histogram).

use super::epipolar::{self, EpipolarTerms};
use super::linalg::{self, Mat3, Point};
use super::pose;
use crate::{Error, Result};

fn check(x0: &[Point], x1: &[Point]) -> Result<()> {
    if x0.len() != x1.len() {
        return Err(Error::mismatch("epipolar distance", format!("{} points vs {}", x0.len(), x1.len())));
    }
    Ok(())
}

/// Symmetric epipolar distance per correspondence (kornia `symmetrical_epipolar_distance`).
/// `x0` are kornia's `pts1`, `x1` its `pts2`; `f` maps `x̃1ᵀ F x̃0 = 0`. Shape: `N` → `N`.
pub fn symmetric_epipolar_distance(x0: &[Point], x1: &[Point], f: &Mat3, squared: bool) -> Result<Vec<f64>> {
    check(x0, x1)?;
    Ok((0..x0.len())
        .map(|i| {
            let EpipolarTerms { e, l, lt } = EpipolarTerms::new(f, &x0[i], &x1[i]);
            let (n1, n2) = (l[0] * l[0] + l[1] * l[1], lt[0] * lt[0] + lt[1] * lt[1]);
            let d = if n1 == 0.0 || n2 == 0.0 { f64::INFINITY } else { e * e * (1.0 / n1 + 1.0 / n2) };
            if squared {
                d
            } else {
                d.sqrt()
            }
        })
        .collect())
}

/// Sampson epipolar distance per correspondence (kornia `sampson_epipolar_distance`): the squared
/// distance, or its square root (kornia's order, which can differ in the last bit from the
/// estimator's [`super::magsac::sampson`]). Shape `N` → `N`.
pub fn sampson_epipolar_distance(x0: &[Point], x1: &[Point], f: &Mat3, squared: bool) -> Result<Vec<f64>> {
    check(x0, x1)?;
    Ok((0..x0.len())
        .map(|i| {
            let d = EpipolarTerms::new(f, &x0[i], &x1[i]).sampson_sq();
            if squared {
                d
            } else {
                d.sqrt()
            }
        })
        .collect())
}

/// kornia `essential_from_Rt`: cameras `X_c = R_c X_w + t_c`; relative motion `R = R2 R1ᵀ`,
/// `t = t2 − R t1`; returns `E = [t]ₓ R` (not normalised).
pub fn essential_from_rt_pair(r1: &Mat3, t1: &[f64; 3], r2: &Mat3, t2: &[f64; 3]) -> Mat3 {
    let r = linalg::mul(r2, &linalg::transpose(r1));
    let rt = linalg::mul_vec(&r, t1);
    pose::essential_from_rt(&r, &[t2[0] - rt[0], t2[1] - rt[1], t2[2] - rt[2]])
}

/// kornia `essential_from_fundamental`: `E = K1ᵀ F K0` (kornia's K1, K2 are this crate's K0, K1).
pub fn essential_from_fundamental(f: &Mat3, k0: &Mat3, k1: &Mat3) -> Mat3 {
    linalg::mul(&linalg::mul(&linalg::transpose(k1), f), k0)
}

/// kornia `fundamental_from_essential`: `F = K1⁻ᵀ E K0⁻¹`; an error for a singular K.
pub fn fundamental_from_essential(e: &Mat3, k0: &Mat3, k1: &Mat3) -> Result<Mat3> {
    let (Some(k0i), Some(k1i)) = (linalg::inverse(k0), linalg::inverse(k1)) else {
        return Err(Error::invalid("intrinsics", "K0 or K1 is singular"));
    };
    Ok(epipolar::fundamental_from_essential_inv(e, &k0i, &k1i))
}

/// OpenGlue `normalize_with_intrinsics`: the calibrated coordinates `K⁻¹ [x, y, 1]ᵀ`
/// (dehomogenised) of pixel points, as MAGSAC++ computes them; for `K = [[fx, 0, cx], [0, fy, cy],
/// [0, 0, 1]]` this is OpenGlue's `((x − cx)/fx, (y − cy)/fy)` up to rounding. Shape `N` → `N`; an
/// error for a singular K.
pub fn normalize_with_intrinsics(p: &[Point], k: &Mat3) -> Result<Vec<Point>> {
    let Some(ki) = linalg::inverse(k) else { return Err(Error::invalid("intrinsics", "K is singular")) };
    Ok(p.iter().map(|q| epipolar::calibrate(&ki, q)).collect())
}

/// OpenGlue precision and matching score at `threshold` (the paper: 5e-4) for matched keypoints in
/// pixels, the ground truth `X1 = R X0 + t`, and `num_detected` keypoints of image 0.
/// Returns `(precision, matching_score)`; an error for a singular K.
pub fn precision_matching_score(
    m0: &[Point],
    m1: &[Point],
    k0: &Mat3,
    k1: &Mat3,
    r: &Mat3,
    t: &[f64; 3],
    num_detected: usize,
    threshold: f64,
) -> Result<(f64, f64)> {
    check(m0, m1)?;
    if m0.is_empty() {
        return Ok((0.0, 0.0));
    }
    let e = pose::essential_from_rt(r, t);
    let d = symmetric_epipolar_distance(
        &normalize_with_intrinsics(m0, k0)?,
        &normalize_with_intrinsics(m1, k1)?,
        &e,
        true,
    )?;
    let correct = d.iter().filter(|v| **v < threshold).count() as f64;
    Ok((correct / m0.len() as f64, correct / num_detected as f64))
}

/// Rotation error in degrees, `|acos(clip((tr(Rᵀ R̂) − 1)/2, −1, 1))|`.
pub fn rotation_error_deg(r_true: &Mat3, r_est: &Mat3) -> f64 {
    let tr: f64 = (0..3).map(|i| (0..3).map(|j| r_true[i][j] * r_est[i][j]).sum::<f64>()).sum();
    ((tr - 1.0) / 2.0).clamp(-1.0, 1.0).acos().to_degrees().abs()
}

/// Translation direction error in degrees, `min(a, 180° − a)` with `a` the angle between the vectors.
pub fn translation_error_deg(t_true: &[f64; 3], t_est: &[f64; 3]) -> f64 {
    let n = (linalg::dot(t_true, t_true) * linalg::dot(t_est, t_est)).sqrt();
    let c = if n > 0.0 { (linalg::dot(t_true, t_est) / n).clamp(-1.0, 1.0) } else { 0.0 };
    let a = c.acos().to_degrees().abs();
    a.min(180.0 - a)
}

/// Pose error in degrees: `max(rotation error, translation error)`.
pub fn pose_error_deg(r_true: &Mat3, t_true: &[f64; 3], r_est: &Mat3, t_est: &[f64; 3]) -> f64 {
    rotation_error_deg(r_true, r_est).max(translation_error_deg(t_true, t_est))
}

/// Pose AUC at each threshold (degrees), SuperGlue's definition; NaN errors count as ∞. Empty
/// input gives zeros.
pub fn pose_auc(errors: &[f64], thresholds: &[f64]) -> Vec<f64> {
    let mut e: Vec<f64> = errors.iter().map(|v| if v.is_nan() { f64::INFINITY } else { *v }).collect();
    e.sort_by(f64::total_cmp);
    let n = e.len();
    if n == 0 {
        return vec![0.0; thresholds.len()];
    }
    let mut xs = vec![0.0];
    xs.extend_from_slice(&e);
    let mut rs = vec![0.0];
    rs.extend((0..n).map(|i| (i + 1) as f64 / n as f64));
    thresholds
        .iter()
        .map(|&t| {
            let last = xs.partition_point(|v| *v < t).max(1);
            let mut x: Vec<f64> = xs[..last].to_vec();
            let mut r: Vec<f64> = rs[..last].to_vec();
            x.push(t);
            r.push(rs[last.max(1) - 1]);
            let area: f64 = (1..x.len()).map(|i| (x[i] - x[i - 1]) * (r[i] + r[i - 1]) / 2.0).sum();
            area / t
        })
        .collect()
}

/// mAA@`max_deg` (Image Matching Challenge, ubc-vision/image-matching-benchmark
/// `utils/pack_helper.py` `compute_qt_auc`): the pose error is the maximum of the rotation and
/// translation errors (thresholded jointly); the accuracy at `τ` is the fraction of all pairs with
/// error `< τ`, from the cumulative histogram over the bins `np.arange(11)`, whose last bin is
/// closed, so at `τ = 10` the fraction is of errors `≤ 10`; mAA@10° (`qt_auc_10`) is the mean over
/// `τ = 1, 2, …, 10` and mAA@5° (`qt_auc_05`) over `τ = 1, …, 5`. `mAA@10°` is
/// `mean_average_accuracy(errors, 10)`; failures (∞, NaN) never count as accurate.
pub fn mean_average_accuracy(errors: &[f64], max_deg: usize) -> f64 {
    if errors.is_empty() || max_deg == 0 {
        return 0.0;
    }
    let n = errors.len() as f64;
    let accurate = |e: f64, t: usize| if t == 10 { e <= 10.0 } else { e < t as f64 };
    (1..=max_deg).map(|t| errors.iter().filter(|e| accurate(**e, t)).count() as f64 / n).sum::<f64>() / max_deg as f64
}
