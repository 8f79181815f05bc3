//! Minimal and non-minimal solvers for two-view models.
//!
//! Conventions (all solvers):
//! - a correspondence is `(x0[i], x1[i])`, each `[x, y]`; for the fundamental matrix and the
//!   homography these are pixels (x right, y down), for the essential matrix calibrated
//!   (normalised) coordinates `K⁻¹ [x, y, 1]ᵀ` dehomogenised;
//! - `x̃ = [x, y, 1]ᵀ`; the epipolar constraint is `x̃1ᵀ F x̃0 = 0` (same for E), the homography maps
//!   `x̃1 ∼ H x̃0`;
//! - matrices are row-major `Mat3`, returned with unit Frobenius norm and the entry of largest
//!   magnitude positive (a canonical representative of the projective class).
//!
//! Fundamental and homography solvers use Hartley normalisation: each image's points are translated
//! to their (weighted) centroid and scaled so that their mean distance to it is √2; the model is
//! estimated for the normalised points and mapped back (`F = T1ᵀ F̂ T0`, `H = T1⁻¹ Ĥ T0`). Hence a
//! rescaling/translation of the pixel coordinates transforms the estimate exactly as the model
//! transforms, up to rounding. The 5-point solver works on calibrated coordinates, which are already
//! well conditioned; an anisotropic normalisation would not preserve the essential structure.
//!
//! Weighted (non-minimal) variants minimise `Σ wᵢ rᵢ²` of the algebraic residual `rᵢ` (rows of the
//! design matrix are scaled by `√wᵢ`); weights must be finite and `≥ 0`.
//!
//! The solvers return `Ok(vec![])` ("no model") for degenerate samples (coincident points,
//! numerically rank-deficient systems), and `Err` only for malformed input (length mismatch,
//! non-finite values, too few points).
//!
//! The 5-point solver itself lives in [`super::fivept`]; [`essential_5pt`] is its checked,
//! allocating entry point.

use super::fivept;
use super::linalg::{self, Mat3};
use crate::{Error, Result};

pub use super::linalg::Point;

fn check_input(what: &str, x0: &[Point], x1: &[Point], w: Option<&[f64]>, min: usize) -> Result<()> {
    if x0.len() != x1.len() {
        return Err(Error::mismatch(what, format!("{} points in image 0 but {} in image 1", x0.len(), x1.len())));
    }
    if x0.len() < min {
        return Err(Error::invalid(what, format!("{} correspondences given, at least {min} needed", x0.len())));
    }
    if let Some(i) = x0.iter().chain(x1).position(|p| !(p[0].is_finite() && p[1].is_finite())) {
        return Err(Error::invalid(what, format!("non-finite coordinate in correspondence {}", i % x0.len())));
    }
    if let Some(w) = w {
        if w.len() != x0.len() {
            return Err(Error::mismatch(what, format!("{} weights for {} correspondences", w.len(), x0.len())));
        }
        if let Some(i) = w.iter().position(|v| !(v.is_finite() && *v >= 0.0)) {
            return Err(Error::invalid(what, format!("weight {i} is {}, expected finite and ≥ 0", w[i])));
        }
        let used = w.iter().filter(|v| **v > 0.0).count();
        if used < min {
            return Err(Error::invalid(
                what,
                format!("{used} correspondences with positive weight, at least {min} needed"),
            ));
        }
    }
    Ok(())
}

/// Hartley normalisation `T` (3×3) of `pts` with optional weights: `T x̃` has its weighted centroid
/// at 0 and weighted mean distance √2 from it. `None` when all points coincide.
fn hartley(pts: &[Point], w: Option<&[f64]>) -> Option<Mat3> {
    let wt = |i: usize| w.map_or(1.0, |w| w[i]);
    let sw: f64 = (0..pts.len()).map(wt).sum();
    if !(sw > 0.0) {
        return None;
    }
    let cx = pts.iter().enumerate().map(|(i, p)| wt(i) * p[0]).sum::<f64>() / sw;
    let cy = pts.iter().enumerate().map(|(i, p)| wt(i) * p[1]).sum::<f64>() / sw;
    let md =
        pts.iter().enumerate().map(|(i, p)| wt(i) * ((p[0] - cx).powi(2) + (p[1] - cy).powi(2)).sqrt()).sum::<f64>()
            / sw;
    let scale = (cx.abs().max(cy.abs())).max(1.0);
    if !(md > 1e-12 * scale) || !md.is_finite() {
        return None;
    }
    let s = std::f64::consts::SQRT_2 / md;
    Some([[s, 0.0, -s * cx], [0.0, s, -s * cy], [0.0, 0.0, 1.0]])
}

fn apply(t: &Mat3, p: &Point) -> [f64; 3] {
    [t[0][0] * p[0] + t[0][2], t[1][1] * p[1] + t[1][2], 1.0]
}

fn epipolar_row(a: &[f64; 3], b: &[f64; 3], s: f64) -> [f64; 9] {
    // coefficient of f_ij (row-major) in x̃1ᵀ F x̃0 is x1_i x0_j; `b` is x̃1, `a` is x̃0.
    std::array::from_fn(|k| s * b[k / 3] * a[k % 3])
}

/// Projects a 3×3 matrix onto rank 2 (zeroing its smallest singular value).
fn enforce_rank2(f: &Mat3) -> Result<Mat3> {
    let (u, s, v) = linalg::svd3(f)?;
    let d = [[s[0], 0.0, 0.0], [0.0, s[1], 0.0], [0.0, 0.0, 0.0]];
    Ok(linalg::mul(&linalg::mul(&u, &d), &linalg::transpose(&v)))
}

/// Projects a 3×3 matrix onto the essential manifold: singular values `(1, 1, 0)`.
fn enforce_essential(e: &Mat3) -> Result<Mat3> {
    let (u, _, v) = linalg::svd3(e)?;
    let d = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 0.0]];
    Ok(linalg::mul(&linalg::mul(&u, &d), &linalg::transpose(&v)))
}

fn fundamental_linear(
    x0: &[Point],
    x1: &[Point],
    w: Option<&[f64]>,
    k: usize,
) -> Result<Option<(Vec<Mat3>, Mat3, Mat3)>> {
    let (Some(t0), Some(t1)) = (hartley(x0, w), hartley(x1, w)) else { return Ok(None) };
    let rows: Vec<[f64; 9]> = (0..x0.len())
        .map(|i| epipolar_row(&apply(&t0, &x0[i]), &apply(&t1, &x1[i]), w.map_or(1.0, |w| w[i].sqrt())))
        .collect();
    let ns = linalg::null_space(&rows, 9, k)?;
    Ok(Some((ns.iter().map(|v| linalg::from_row_major(v)).collect(), t0, t1)))
}

fn denormalise_f(f: &Mat3, t0: &Mat3, t1: &Mat3) -> Option<Mat3> {
    linalg::normalize_projective(&linalg::mul(&linalg::mul(&linalg::transpose(t1), f), t0))
}

/// Normalised 8-point algorithm (Hartley 1997), optionally weighted: the least-squares `F` of
/// `Σ wᵢ (x̃1ᵀ F x̃0)²` over the Hartley-normalised points, projected to rank 2.
/// Input: `n ≥ 8` correspondences in pixels. Output: zero or one matrix.
pub fn fundamental_8pt(x0: &[Point], x1: &[Point], w: Option<&[f64]>) -> Result<Vec<Mat3>> {
    check_input("8-point fundamental", x0, x1, w, 8)?;
    let Some((f, t0, t1)) = fundamental_linear(x0, x1, w, 1)? else { return Ok(vec![]) };
    let f = enforce_rank2(&f[0])?;
    Ok(denormalise_f(&f, &t0, &t1).into_iter().collect())
}

/// Real roots of `c3 α³ + c2 α² + c1 α + c0` (degree drops when leading coefficients vanish).
fn real_roots_cubic(c3: f64, c2: f64, c1: f64, c0: f64) -> Vec<f64> {
    let scale = c3.abs().max(c2.abs()).max(c1.abs()).max(c0.abs());
    if !(scale > 0.0) || !scale.is_finite() {
        return vec![];
    }
    let (c3, c2, c1, c0) = (c3 / scale, c2 / scale, c1 / scale, c0 / scale);
    let mut roots = Vec::new();
    if c3.abs() < 1e-12 {
        if c2.abs() < 1e-12 {
            if c1.abs() > 1e-12 {
                roots.push(-c0 / c1);
            }
        } else {
            let d = c1 * c1 - 4.0 * c2 * c0;
            if d >= 0.0 {
                let q = -0.5 * (c1 + c1.signum().max(0.0).mul_add(2.0, -1.0) * d.sqrt());
                if q != 0.0 {
                    roots.push(q / c2);
                    roots.push(c0 / q);
                } else {
                    roots.push(0.0);
                }
            }
        }
    } else {
        // Depressed cubic t³ + p t + q with α = t − a/3.
        let (a, b, c) = (c2 / c3, c1 / c3, c0 / c3);
        let p = b - a * a / 3.0;
        let q = 2.0 * a * a * a / 27.0 - a * b / 3.0 + c;
        let disc = q * q / 4.0 + p * p * p / 27.0;
        if disc > 0.0 {
            let sd = disc.sqrt();
            let t = (-q / 2.0 + sd).cbrt() + (-q / 2.0 - sd).cbrt();
            roots.push(t - a / 3.0);
        } else if p.abs() < 1e-300 {
            roots.push(-a / 3.0);
        } else {
            let r = (-p / 3.0).sqrt();
            let phi = ((3.0 * q) / (2.0 * p * r)).clamp(-1.0, 1.0).acos() / 3.0;
            for k in 0..3 {
                let t = 2.0 * r * (phi - 2.0 * std::f64::consts::PI * k as f64 / 3.0).cos();
                roots.push(t - a / 3.0);
            }
        }
        // Newton polishing.
        for r in roots.iter_mut() {
            for _ in 0..3 {
                let f = ((c3 * *r + c2) * *r + c1) * *r + c0;
                let d = (3.0 * c3 * *r + 2.0 * c2) * *r + c1;
                if d != 0.0 {
                    let nr = *r - f / d;
                    if nr.is_finite() {
                        *r = nr;
                    }
                }
            }
        }
    }
    roots.retain(|r| r.is_finite());
    roots
}

/// 7-point algorithm: the 2-dimensional null space `F = α F1 + (1 − α) F2` of the 7 epipolar
/// constraints and the real roots of the cubic `det F(α) = 0`. Input: `n ≥ 7` correspondences in
/// pixels (more are used in least squares). Output: 0 to 3 rank-2 matrices.
pub fn fundamental_7pt(x0: &[Point], x1: &[Point]) -> Result<Vec<Mat3>> {
    check_input("7-point fundamental", x0, x1, None, 7)?;
    let Some((ns, t0, t1)) = fundamental_linear(x0, x1, None, 2)? else { return Ok(vec![]) };
    let (f1, f2) = (ns[0], ns[1]);
    let at = |a: f64| {
        let mut m = [[0.0; 3]; 3];
        for i in 0..3 {
            for j in 0..3 {
                m[i][j] = a * f1[i][j] + (1.0 - a) * f2[i][j];
            }
        }
        m
    };
    // det F(α) is a cubic; recover its coefficients from values at α = 0, 1, −1, 2.
    let (d0, d1, dm1, d2) =
        (linalg::det(&at(0.0)), linalg::det(&at(1.0)), linalg::det(&at(-1.0)), linalg::det(&at(2.0)));
    let c0 = d0;
    let c2 = (d1 + dm1) / 2.0 - d0;
    // d1 = c3 + c2 + c1 + c0, d2 = 8c3 + 4c2 + 2c1 + c0
    let s1 = d1 - c0 - c2; // c3 + c1
    let s2 = (d2 - c0 - 4.0 * c2) / 2.0; // 4c3 + c1
    let c3 = (s2 - s1) / 3.0;
    let c1 = s1 - c3;
    let mut out = Vec::new();
    for a in real_roots_cubic(c3, c2, c1, c0) {
        if let Some(f) = denormalise_f(&at(a), &t0, &t1) {
            out.push(f);
        }
    }
    Ok(out)
}

/// Normalised DLT for the homography `x̃1 ∼ H x̃0`, optionally weighted (`Σ wᵢ ‖rᵢ‖²` of the two
/// algebraic DLT rows per correspondence). Input: `n ≥ 4` correspondences in pixels. Output: zero
/// (degenerate, e.g. 3 collinear points of 4) or one matrix.
pub fn homography_dlt(x0: &[Point], x1: &[Point], w: Option<&[f64]>) -> Result<Vec<Mat3>> {
    check_input("homography DLT", x0, x1, w, 4)?;
    let (Some(t0), Some(t1)) = (hartley(x0, w), hartley(x1, w)) else { return Ok(vec![]) };
    let mut rows = Vec::with_capacity(2 * x0.len());
    for i in 0..x0.len() {
        let s = w.map_or(1.0, |w| w[i].sqrt());
        let a = apply(&t0, &x0[i]);
        let b = apply(&t1, &x1[i]);
        rows.push([0.0, 0.0, 0.0, -s * a[0], -s * a[1], -s, s * b[1] * a[0], s * b[1] * a[1], s * b[1]]);
        rows.push([s * a[0], s * a[1], s, 0.0, 0.0, 0.0, -s * b[0] * a[0], -s * b[0] * a[1], -s * b[0]]);
    }
    let (sv, v) = linalg::svd_right(&rows, 9)?;
    // A minimal sample with a rank drop (collinear points) has a second vanishing singular value.
    if sv.len() >= 8 && sv[7] <= 1e-10 * sv[0] {
        return Ok(vec![]);
    }
    let h = linalg::from_row_major(&(0..9).map(|r| v[r][8]).collect::<Vec<_>>());
    Ok(denormalized_homography(&h, &t0, &t1))
}

/// `T1⁻¹ H T0` of a homography `h` between Hartley-normalised coordinates, normalised
/// ([`linalg::normalize_projective`]); empty when it is (numerically) singular.
fn denormalized_homography(h: &Mat3, t0: &Mat3, t1: &Mat3) -> Vec<Mat3> {
    let Some(t1i) = linalg::inverse(t1) else { return vec![] };
    let h = linalg::mul(&linalg::mul(&t1i, h), t0);
    if linalg::det(&h).abs() <= 1e-14 * linalg::norm(&h).powi(3) {
        return vec![];
    }
    linalg::normalize_projective(&h).into_iter().collect()
}

/// The same weighted least-squares homography as [`homography_dlt`] (the unit `h` minimising
/// `Σᵢ wᵢ ‖Aᵢ h‖²` over the Hartley-normalised DLT rows `Aᵢ`), from the 9×9 normal matrix
/// `M = Σᵢ wᵢ AᵢᵀAᵢ` instead of the `2n × 9` system: `h` is the eigenvector of `M`'s smallest
/// eigenvalue. Accumulating `M` costs 24 multiply-adds per correspondence and the decomposition
/// (cyclic Jacobi, `linalg::sym_eigen`) is of a fixed 9×9 matrix, against a Householder QR and SVD
/// of all `2n` rows. Squaring the system's condition number costs digits only on ill-conditioned
/// sets; with the normalisation it agrees with [`homography_dlt`] to 1e-8 (projective distance) on
/// noisy, weighted, well-spread points (`tests/geometry_solvers.rs`). The same input errors as
/// [`homography_dlt`]; empty when the smallest two eigenvalues both vanish (a rank drop, e.g.
/// collinear points) or when `H` is singular.
pub fn homography_dlt_normal(x0: &[Point], x1: &[Point], w: Option<&[f64]>) -> Result<Vec<Mat3>> {
    check_input("homography DLT", x0, x1, w, 4)?;
    let (Some(t0), Some(t1)) = (hartley(x0, w), hartley(x1, w)) else { return Ok(vec![]) };
    // With ã = (a₀, a₁, 1) the two rows are (0, −ã, b₁ã) and (ã, 0, −b₀ã), so M's 3×3 blocks are
    // multiples of four accumulated outer products S_c = Σ c ã ãᵀ: M₀₀ = M₁₁ = S_w, M₀₁ = 0,
    // M₀₂ = −S_{w b₀}, M₁₂ = −S_{w b₁}, M₂₂ = S_{w (b₀² + b₁²)} (24 multiply-adds per point).
    let mut s = [[0.0f64; 6]; 4];
    for i in 0..x0.len() {
        let wi = w.map_or(1.0, |w| w[i]);
        if wi == 0.0 {
            continue;
        }
        let a = apply(&t0, &x0[i]);
        let b = apply(&t1, &x1[i]);
        let outer = [a[0] * a[0], a[0] * a[1], a[0], a[1] * a[1], a[1], 1.0];
        let c = [wi, wi * b[0], wi * b[1], wi * (b[0] * b[0] + b[1] * b[1])];
        for (acc, ck) in s.iter_mut().zip(c) {
            for (v, o) in acc.iter_mut().zip(&outer) {
                *v += ck * o;
            }
        }
    }
    let block = |k: usize, sign: f64| -> [[f64; 3]; 3] {
        let v = &s[k];
        let full = [[v[0], v[1], v[2]], [v[1], v[3], v[4]], [v[2], v[4], v[5]]];
        full.map(|row| row.map(|x| sign * x))
    };
    let (sw, sb0, sb1, sbb) = (block(0, 1.0), block(1, -1.0), block(2, -1.0), block(3, 1.0));
    let zero = [[0.0; 3]; 3];
    let blocks = [[sw, zero, sb0], [zero, sw, sb1], [linalg::transpose(&sb0), linalg::transpose(&sb1), sbb]];
    let mut m = [[0.0f64; 9]; 9];
    for (bi, brow) in blocks.iter().enumerate() {
        for (bj, blk) in brow.iter().enumerate() {
            for r in 0..3 {
                for c in 0..3 {
                    m[3 * bi + r][3 * bj + c] = blk[r][c];
                }
            }
        }
    }
    if !m.iter().flatten().all(|v| v.is_finite()) {
        return Ok(vec![]);
    }
    let (vals, vecs) = linalg::sym_eigen(&m);
    // Eigenvalues of M are squared singular values of the system, known to ~1e-16 · λ_max: a second
    // eigenvalue below 1e-14 λ_max cannot be told from a rank drop.
    if vals[1] <= 1e-14 * vals[8] {
        return Ok(vec![]);
    }
    let h = linalg::from_row_major(&(0..9).map(|r| vecs[r][0]).collect::<Vec<_>>());
    Ok(denormalized_homography(&h, &t0, &t1))
}

/// The homography `H` with `x̃1ᵢ ∼ H x̃0ᵢ` for exactly 4 correspondences (pixels), in closed form
/// and allocation-free: each image's points are Hartley-normalised (`T0`, `T1`), the projective
/// basis map `Bₖ = [λ₁ p₁, λ₂ p₂, λ₃ p₃]` with `[p₁ p₂ p₃] λ = p₄` (Cramer's rule) sends the
/// canonical frame `e₁, e₂, e₃, (1, 1, 1)` to the normalised points of image k, and
/// `H = T1⁻¹ B₁ B₀⁻¹ T0` (with the adjugate for `B₀⁻¹`). `None` when three of the points of either
/// image are (numerically) collinear — each of the four triple determinants of the normalised
/// points must exceed 1e-10 in modulus — or when `H` is singular. Same result as
/// [`homography_dlt`] on 4 points (the DLT's system then has an exact solution), ~50× faster.
pub fn homography_4pt(x0: &[Point; 4], x1: &[Point; 4]) -> Option<Mat3> {
    if !x0.iter().chain(x1).all(|p| p[0].is_finite() && p[1].is_finite()) {
        return None;
    }
    let t0 = hartley(x0, None)?;
    let t1 = hartley(x1, None)?;
    let basis = |t: &Mat3, x: &[Point; 4]| -> Option<Mat3> {
        let p: [[f64; 3]; 4] = std::array::from_fn(|i| apply(t, &x[i]));
        let det3 = |a: &[f64; 3], b: &[f64; 3], c: &[f64; 3]| linalg::dot(a, &linalg::cross(b, c));
        let d = det3(&p[0], &p[1], &p[2]);
        // λ by Cramer's rule; each numerator is the determinant of another triple of points.
        let l = [det3(&p[3], &p[1], &p[2]), det3(&p[0], &p[3], &p[2]), det3(&p[0], &p[1], &p[3])];
        if !(d.abs() > 1e-10 && l.iter().all(|v| v.abs() > 1e-10)) {
            return None;
        }
        let mut b = [[0.0; 3]; 3];
        for r in 0..3 {
            for c in 0..3 {
                b[r][c] = l[c] / d * p[c][r];
            }
        }
        Some(b)
    };
    let b0 = basis(&t0, x0)?;
    let b1 = basis(&t1, x1)?;
    // adj(B0) = det(B0) B0⁻¹: the scale is irrelevant.
    let adj = linalg::transpose(&linalg::cofactor(&b0));
    // T1⁻¹ for T1 = [[s, 0, −s cx], [0, s, −s cy], [0, 0, 1]].
    let s1 = t1[0][0];
    let t1i = [[1.0 / s1, 0.0, -t1[0][2] / s1], [0.0, 1.0 / s1, -t1[1][2] / s1], [0.0, 0.0, 1.0]];
    let h = linalg::mul(&linalg::mul(&linalg::mul(&t1i, &b1), &adj), &t0);
    if !(linalg::det(&h).abs() > 1e-14 * linalg::norm(&h).powi(3)) {
        return None;
    }
    linalg::normalize_projective(&h)
}

/// 5-point essential matrix solver (allocation-free, [`super::fivept`]: Householder null space,
/// Gauss–Jordan elimination, degree-10 hidden-variable polynomial). Input: `n ≥ 5` correspondences
/// in calibrated coordinates (with `n > 5` the null space is that of the 4 smallest right singular
/// vectors, by faer's SVD). Output: up to 10 real solutions, each with singular values ∝ (1, 1, 0),
/// unit Frobenius norm, largest entry positive; none for a degenerate sample.
pub fn essential_5pt(x0: &[Point], x1: &[Point]) -> Result<Vec<Mat3>> {
    check_input("5-point essential", x0, x1, None, 5)?;
    let mut out = [[[0.0; 3]; 3]; 10];
    let n = if x0.len() == 5 {
        let a: [Point; 5] = std::array::from_fn(|i| x0[i]);
        let b: [Point; 5] = std::array::from_fn(|i| x1[i]);
        fivept::essential_5pt_minimal(&a, &b, true, &mut out)
    } else {
        let Some(basis) = essential_null_basis(x0, x1)? else { return Ok(vec![]) };
        fivept::solve_from_basis(&basis, true, &mut out)
    };
    Ok(out[..n].to_vec())
}

/// The null space of the epipolar constraints of `n ≥ 5` calibrated correspondences: the right
/// singular vectors of the 4 smallest singular values (faer's SVD), each a row-major E; `None` when
/// the system is rank-deficient (`σ₅ ≤ 1e-12 σ₁`: duplicate or degenerate points).
fn essential_null_basis(x0: &[Point], x1: &[Point]) -> Result<Option<[[f64; 9]; 4]>> {
    let rows: Vec<[f64; 9]> =
        (0..x0.len()).map(|i| epipolar_row(&[x0[i][0], x0[i][1], 1.0], &[x1[i][0], x1[i][1], 1.0], 1.0)).collect();
    let (sv, v) = linalg::svd_right(&rows, 9)?;
    if sv[4] <= 1e-12 * sv[0] {
        return Ok(None);
    }
    Ok(Some(std::array::from_fn(|k| std::array::from_fn(|r| v[r][5 + k]))))
}

/// Non-minimal (optionally weighted) essential matrix: the weighted 8-point least squares in
/// calibrated coordinates (no Hartley normalisation), projected onto the essential manifold.
/// Input: `n ≥ 8` correspondences. Output: zero or one matrix.
pub fn essential_linear(x0: &[Point], x1: &[Point], w: Option<&[f64]>) -> Result<Vec<Mat3>> {
    check_input("weighted essential", x0, x1, w, 8)?;
    let rows: Vec<[f64; 9]> = (0..x0.len())
        .map(|i| epipolar_row(&[x0[i][0], x0[i][1], 1.0], &[x1[i][0], x1[i][1], 1.0], w.map_or(1.0, |w| w[i].sqrt())))
        .collect();
    let (sv, v) = linalg::svd_right(&rows, 9)?;
    if sv[7] <= 1e-12 * sv[0] {
        return Ok(vec![]);
    }
    let e = linalg::from_row_major(&(0..9).map(|r| v[r][8]).collect::<Vec<_>>());
    let e = enforce_essential(&e)?;
    Ok(linalg::normalize_projective(&e).into_iter().collect())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::rng::SplitMix64;
    use crate::geometry::pose;
    use proptest::prelude::*;

    /// A random rotation (Rodrigues) about a uniformly random axis by an angle in ±`max_angle`
    /// radians (the integration tests' `random_rotation`, so both draw the same scenes).
    fn rotation(rng: &mut SplitMix64, max_angle: f64) -> Mat3 {
        let axis = [rng.normal(), rng.normal(), rng.normal()];
        let n = linalg::dot(&axis, &axis).sqrt();
        let a = rng.range(-max_angle, max_angle);
        let k = linalg::skew(&[axis[0] / n, axis[1] / n, axis[2] / n]);
        let k2 = linalg::mul(&k, &k);
        let mut r = linalg::IDENTITY;
        for i in 0..3 {
            for j in 0..3 {
                r[i][j] += a.sin() * k[i][j] + (1.0 - a.cos()) * k2[i][j];
            }
        }
        r
    }

    /// A random two-view scene: (R, t) and `n` calibrated correspondences in front of both cameras.
    fn scene(seed: u64, n: usize) -> (Mat3, [f64; 3], Vec<Point>, Vec<Point>) {
        let mut rng = SplitMix64(seed);
        let r = rotation(&mut rng, 0.5);
        let t = [rng.range(-1.0, 1.0), rng.range(-0.5, 0.5), rng.range(-0.3, 0.3)];
        let (mut a, mut b) = (vec![], vec![]);
        while a.len() < n {
            let x0 = [rng.range(-1.5, 1.5), rng.range(-1.5, 1.5), rng.range(3.0, 8.0)];
            let x1 = linalg::mul_vec(&r, &x0);
            let x1 = [x1[0] + t[0], x1[1] + t[1], x1[2] + t[2]];
            if x1[2] < 0.5 {
                continue;
            }
            a.push([x0[0] / x0[2], x0[1] / x0[2]]);
            b.push([x1[0] / x1[2], x1[1] / x1[2]]);
        }
        (r, t, a, b)
    }

    /// The 5-point essential matrices by the action matrix on faer, the reference that
    /// [`essential_5pt`] is tested against (which computes the same solution set allocation-free,
    /// about 4× faster on exact minimal samples). Input: `n ≥ 5` correspondences in calibrated
    /// coordinates (the null space always by SVD). Output: up to 10 real solutions, each with
    /// singular values ∝ (1, 1, 0), unit Frobenius norm.
    fn essential_5pt_reference(x0: &[Point], x1: &[Point]) -> Result<Vec<Mat3>> {
        check_input("5-point essential", x0, x1, None, 5)?;
        let Some(basis) = essential_null_basis(x0, x1)? else { return Ok(vec![]) };
        let basis: Vec<Mat3> = basis.iter().map(|v| linalg::from_row_major(v)).collect();
        Ok(fivept::essential_from_basis_action(&basis))
    }

    fn dist_projective(a: &Mat3, b: &Mat3) -> f64 {
        let a = linalg::normalize_projective(a).unwrap();
        let b = linalg::normalize_projective(b).unwrap();
        let d: f64 = a.iter().flatten().zip(b.iter().flatten()).map(|(x, y)| (x - y).powi(2)).sum();
        let s: f64 = a.iter().flatten().zip(b.iter().flatten()).map(|(x, y)| (x + y).powi(2)).sum();
        d.min(s).sqrt()
    }

    fn nearest(sols: &[Mat3], truth: &Mat3) -> f64 {
        sols.iter().map(|e| dist_projective(e, truth)).filter(|d| !d.is_nan()).fold(f64::INFINITY, f64::min)
    }

    fn algebraic(f: &Mat3, a: &Point, b: &Point) -> f64 {
        let v = linalg::mul_vec(f, &[a[0], a[1], 1.0]);
        (b[0] * v[0] + b[1] * v[1] + v[2]) / linalg::norm(f)
    }

    // A fixed proptest seed: a few random samples in 10⁵ are ill-conditioned enough to miss the true
    // E (see `five_point_recovery_rate`), which must not make CI flaky.
    proptest! {
        #![proptest_config(ProptestConfig {
            cases: 512,
            rng_seed: proptest::test_runner::RngSeed::Fixed(5),
            ..ProptestConfig::default()
        })]

        /// The allocation-free solver: every solution satisfies the 5 constraints and the essential
        /// constraints to 1e-9, the true E is among them, and the solution set is the action-matrix
        /// reference's (each real solution of one is within 1e-6 of one of the other's, except for
        /// ill-conditioned roots, which both may report or miss).
        #[test]
        fn five_point_fast_matches_reference(seed in any::<u64>()) {
            let (r, t, a, b) = scene(seed, 5);
            let e_true = pose::essential_from_rt(&r, &t);
            let fast = essential_5pt(&a, &b).unwrap();
            let reference = essential_5pt_reference(&a, &b).unwrap();
            for e in &fast {
                for i in 0..5 {
                    prop_assert!(algebraic(e, &a[i], &b[i]).abs() < 1e-9);
                }
                prop_assert!(linalg::det(e).abs() < 1e-9);
                let eet = linalg::mul(e, &linalg::transpose(e));
                let tr = eet[0][0] + eet[1][1] + eet[2][2];
                let c = linalg::mul(&eet, e);
                for i in 0..3 {
                    for j in 0..3 {
                        prop_assert!((2.0 * c[i][j] - tr * e[i][j]).abs() < 1e-9);
                    }
                }
            }
            let best = nearest(&fast, &e_true);
            prop_assert!(best < 1e-7, "best {best}");
            let unmatched_fast = fast.iter().filter(|e| nearest(&reference, e) > 1e-6).count();
            let unmatched_ref = reference.iter().filter(|e| nearest(&fast, e) > 1e-6).count();
            prop_assert!(unmatched_fast <= 1 && unmatched_ref <= 1,
                "fast {} vs reference {} solutions, {unmatched_fast}/{unmatched_ref} unmatched", fast.len(), reference.len());
        }
    }

    /// On 20 000 seeded exact samples the allocation-free solver misses the true E (no solution
    /// within 1e-7) at most as often as the action-matrix reference, and at most twice.
    #[test]
    fn five_point_recovery_rate() {
        let (mut fast_missed, mut ref_missed) = (0, 0);
        for seed in 0..20_000u64 {
            let (r, t, a, b) = scene(seed.wrapping_mul(0x9E37_79B9_7F4A_7C15), 5);
            let e_true = pose::essential_from_rt(&r, &t);
            let missed = |sols: Vec<Mat3>| usize::from(nearest(&sols, &e_true) >= 1e-7);
            fast_missed += missed(essential_5pt(&a, &b).unwrap());
            ref_missed += missed(essential_5pt_reference(&a, &b).unwrap());
        }
        println!("missed: fast {fast_missed}, reference {ref_missed} of 20000");
        assert!(fast_missed <= 2 && fast_missed <= ref_missed, "fast {fast_missed}, reference {ref_missed}");
    }
}
