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

use super::linalg::{self, Mat3};
use crate::{Error, Result};

/// 2D point `[x, y]`.
pub type Point = [f64; 2];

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
pub fn hartley(pts: &[Point], w: Option<&[f64]>) -> Option<Mat3> {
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
pub fn enforce_rank2(f: &Mat3) -> Result<Mat3> {
    let (u, s, v) = linalg::svd3(f)?;
    let d = [[s[0], 0.0, 0.0], [0.0, s[1], 0.0], [0.0, 0.0, 0.0]];
    Ok(linalg::mul(&linalg::mul(&u, &d), &linalg::transpose(&v)))
}

/// Projects a 3×3 matrix onto the essential manifold: singular values `(1, 1, 0)`.
pub fn enforce_essential(e: &Mat3) -> Result<Mat3> {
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
pub fn real_roots_cubic(c3: f64, c2: f64, c1: f64, c0: f64) -> Vec<f64> {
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
/// (cyclic Jacobi, [`linalg::sym_eigen`]) is of a fixed 9×9 matrix, against a Householder QR and SVD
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

// ---- 5-point essential (Stewénius, Engels, Nistér 2006) ----------------------------------------
//
// E = x X + y Y + z Z + W over the 4-dimensional null space {X, Y, Z, W} of the 5 epipolar
// constraints. The 10 cubic constraints det E = 0 and 2 E Eᵀ E − tr(E Eᵀ) E = 0 are written over the
// 20 monomials of degree ≤ 3 in (x, y, z): the 10 cubic ones first, then the basis
// B = [x², xy, xz, y², yz, z², x, y, z, 1]. Eliminating the cubic block (10×10 solve) expresses every
// cubic monomial in B, which gives the action matrix of multiplication by x on B; its real
// eigenvectors are B evaluated at the solutions, from which x, y, z are read.

const MONOMIALS: [[u8; 3]; 20] = [
    [3, 0, 0],
    [2, 1, 0],
    [2, 0, 1],
    [1, 2, 0],
    [1, 1, 1],
    [1, 0, 2],
    [0, 3, 0],
    [0, 2, 1],
    [0, 1, 2],
    [0, 0, 3],
    [2, 0, 0],
    [1, 1, 0],
    [1, 0, 1],
    [0, 2, 0],
    [0, 1, 1],
    [0, 0, 2],
    [1, 0, 0],
    [0, 1, 0],
    [0, 0, 1],
    [0, 0, 0],
];

type Poly = [f64; 20];

fn mono_index(e: [u8; 3]) -> usize {
    MONOMIALS.iter().position(|m| *m == e).unwrap_or(19)
}

/// `MONO_MUL[i][j]`: index of the product of monomials i and j, or 255 when its degree exceeds 3.
const MONO_MUL: [[u8; 20]; 20] = {
    let mut t = [[255u8; 20]; 20];
    let mut i = 0;
    while i < 20 {
        let mut j = 0;
        while j < 20 {
            let e = [
                MONOMIALS[i][0] + MONOMIALS[j][0],
                MONOMIALS[i][1] + MONOMIALS[j][1],
                MONOMIALS[i][2] + MONOMIALS[j][2],
            ];
            let mut k = 0;
            while k < 20 {
                if MONOMIALS[k][0] == e[0] && MONOMIALS[k][1] == e[1] && MONOMIALS[k][2] == e[2] {
                    t[i][j] = k as u8;
                }
                k += 1;
            }
            j += 1;
        }
        i += 1;
    }
    t
};

fn poly_mul(p: &Poly, q: &Poly) -> Poly {
    let mut r = [0.0; 20];
    for (i, a) in p.iter().enumerate() {
        if *a == 0.0 {
            continue;
        }
        for (j, b) in q.iter().enumerate() {
            let k = MONO_MUL[i][j];
            if *b != 0.0 && k != 255 {
                r[k as usize] += a * b;
            }
        }
    }
    r
}

fn poly_add(p: &Poly, q: &Poly, s: f64) -> Poly {
    let mut r = *p;
    r.iter_mut().zip(q).for_each(|(a, b)| *a += s * b);
    r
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
        super::fivept::essential_5pt_minimal(&a, &b, true, &mut out)
    } else {
        let rows: Vec<[f64; 9]> =
            (0..x0.len()).map(|i| epipolar_row(&[x0[i][0], x0[i][1], 1.0], &[x1[i][0], x1[i][1], 1.0], 1.0)).collect();
        let (sv, v) = linalg::svd_right(&rows, 9)?;
        if sv[4] <= 1e-12 * sv[0] {
            return Ok(vec![]);
        }
        let basis: [[f64; 9]; 4] = std::array::from_fn(|k| std::array::from_fn(|r| v[r][5 + k]));
        super::fivept::solve_from_basis(&basis, true, &mut out)
    };
    Ok(out[..n].to_vec())
}

/// 5-point essential matrix solver by the action matrix on faer (the reference for
/// [`essential_5pt`], which computes the same solution set allocation-free and ~20× faster).
/// Input: `n ≥ 5` correspondences in calibrated coordinates (with `n > 5` the 4 smallest right
/// singular vectors are used). Output: up to 10 real solutions, each with singular values
/// ∝ (1, 1, 0), unit Frobenius norm.
pub fn essential_5pt_reference(x0: &[Point], x1: &[Point]) -> Result<Vec<Mat3>> {
    check_input("5-point essential", x0, x1, None, 5)?;
    let rows: Vec<[f64; 9]> =
        (0..x0.len()).map(|i| epipolar_row(&[x0[i][0], x0[i][1], 1.0], &[x1[i][0], x1[i][1], 1.0], 1.0)).collect();
    let (sv, v) = linalg::svd_right(&rows, 9)?;
    if sv[4] <= 1e-12 * sv[0] {
        return Ok(vec![]); // rank-deficient sample (duplicate or degenerate points)
    }
    let basis: Vec<Mat3> =
        (0..4).map(|k| linalg::from_row_major(&(0..9).map(|r| v[r][5 + k]).collect::<Vec<_>>())).collect();
    Ok(essential_from_basis_action(&basis))
}

/// The essential matrices in the span `x X + y Y + z Z + W` of `basis` by the action matrix of
/// multiplication by x (eigenvectors by faer); the fallback of [`super::fivept`] for
/// ill-conditioned hidden-variable polynomials.
pub(crate) fn essential_from_basis_action(basis: &[Mat3]) -> Vec<Mat3> {
    // E entries as linear polynomials in x, y, z.
    let (ix, iy, iz, i1) = (mono_index([1, 0, 0]), mono_index([0, 1, 0]), mono_index([0, 0, 1]), 19);
    let mut e = [[[0.0; 20]; 3]; 3];
    for i in 0..3 {
        for j in 0..3 {
            e[i][j][ix] = basis[0][i][j];
            e[i][j][iy] = basis[1][i][j];
            e[i][j][iz] = basis[2][i][j];
            e[i][j][i1] = basis[3][i][j];
        }
    }
    let mut eqs: Vec<Poly> = Vec::with_capacity(10);
    let minor = |a: usize, b: usize, c: usize, d: usize| {
        poly_add(&poly_mul(&e[1][a], &e[2][b]), &poly_mul(&e[1][c], &e[2][d]), -1.0)
    };
    let det = poly_add(
        &poly_add(&poly_mul(&e[0][0], &minor(1, 2, 2, 1)), &poly_mul(&e[0][1], &minor(0, 2, 2, 0)), -1.0),
        &poly_mul(&e[0][2], &minor(0, 1, 1, 0)),
        1.0,
    );
    eqs.push(det);
    let mut eet = [[[0.0; 20]; 3]; 3];
    for i in 0..3 {
        for j in 0..3 {
            for k in 0..3 {
                eet[i][j] = poly_add(&eet[i][j], &poly_mul(&e[i][k], &e[j][k]), 1.0);
            }
        }
    }
    let tr = poly_add(&poly_add(&eet[0][0], &eet[1][1], 1.0), &eet[2][2], 1.0);
    for i in 0..3 {
        for j in 0..3 {
            let mut p = poly_mul(&tr, &e[i][j]);
            p.iter_mut().for_each(|v| *v = -*v);
            for k in 0..3 {
                p = poly_add(&p, &poly_mul(&eet[i][k], &e[k][j]), 2.0);
            }
            eqs.push(p);
        }
    }
    let a: Vec<Vec<f64>> = eqs.iter().map(|p| p[..10].to_vec()).collect();
    let b: Vec<Vec<f64>> = eqs.iter().map(|p| p[10..].to_vec()).collect();
    let Some(x) = linalg::solve(a, b) else { return vec![] };
    // cubic_m = −Σ_j x[m][j] B_j.  Action matrix of multiplication by x on B.
    let mut act = faer::Mat::<f64>::zeros(10, 10);
    let times_x: [(bool, usize); 10] = [
        (true, 0),
        (true, 1),
        (true, 2),
        (true, 3),
        (true, 4),
        (true, 5),
        (false, 0),
        (false, 1),
        (false, 2),
        (false, 6),
    ];
    for (r, (cubic, k)) in times_x.iter().enumerate() {
        for c in 0..10 {
            act[(r, c)] = if *cubic {
                -x[*k][c]
            } else if c == *k {
                1.0
            } else {
                0.0
            };
        }
    }
    let Ok(eig) = act.eigen() else { return vec![] };
    let s = eig.S().column_vector();
    let u = eig.U();
    let mut out = Vec::new();
    for k in 0..10 {
        let lam = s[k];
        if !(lam.im.abs() <= 1e-8 * lam.re.abs().max(1.0)) {
            continue;
        }
        let v1 = u[(9, k)];
        let n1 = v1.re * v1.re + v1.im * v1.im;
        if !(n1 > 1e-20) {
            continue;
        }
        let re = |c: usize| {
            let a = u[(c, k)];
            (a.re * v1.re + a.im * v1.im) / n1
        };
        let (xs, ys, zs) = (re(6), re(7), re(8));
        let mut m = [[0.0; 3]; 3];
        for i in 0..3 {
            for j in 0..3 {
                m[i][j] = xs * basis[0][i][j] + ys * basis[1][i][j] + zs * basis[2][i][j] + basis[3][i][j];
            }
        }
        if let Some(m) = linalg::normalize_projective(&m) {
            out.push(m);
        }
    }
    out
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
