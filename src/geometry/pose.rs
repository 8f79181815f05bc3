//! Relative pose: E ↔ (R, t), triangulation and the cheirality test.
//!
//! Convention: a 3D point in camera 0's frame `X0` is `X1 = R X0 + t` in camera 1's frame; the
//! essential matrix is `E = [t]ₓ R`, so calibrated points satisfy `x̃1ᵀ E x̃0 = 0`. `t` is returned
//! with unit norm (the scale is not observable).

use super::linalg::{self, Mat3, Point};
use crate::{Error, Result};

/// `E = [t]ₓ R` (not normalised).
pub fn essential_from_rt(r: &Mat3, t: &[f64; 3]) -> Mat3 {
    linalg::mul(&linalg::skew(t), r)
}

/// Depths `(d0, d1)` of the least-squares triangulation of `d1 x̃1 = d0 R x̃0 + t` (midpoint-style
/// solution of the 3×2 system `[R x̃0, −x̃1] [d0, d1]ᵀ = −t`). `None` for parallel rays.
pub fn triangulate_depths(r: &Mat3, t: &[f64; 3], p0: &Point, p1: &Point) -> Option<(f64, f64)> {
    let a = linalg::mul_vec(r, &[p0[0], p0[1], 1.0]);
    let b = [-p1[0], -p1[1], -1.0];
    let (aa, ab, bb) = (linalg::dot(&a, &a), linalg::dot(&a, &b), linalg::dot(&b, &b));
    let (at, bt) = (-linalg::dot(&a, t), -linalg::dot(&b, t));
    let det = aa * bb - ab * ab;
    if !(det.abs() > 1e-12 * aa * bb) {
        return None;
    }
    Some(((at * bb - ab * bt) / det, (aa * bt - ab * at) / det))
}

/// The four `(R, t)` candidates of an essential matrix: `E = U diag(1,1,0) Vᵀ` with
/// `det U = det V = 1`, `R ∈ {U W Vᵀ, U Wᵀ Vᵀ}`, `t = ±u₃`, `W = [[0,−1,0],[1,0,0],[0,0,1]]`.
pub fn decompose_essential(e: &Mat3) -> Result<[(Mat3, [f64; 3]); 4]> {
    if !e.iter().flatten().all(|v| v.is_finite()) {
        return Err(Error::invalid("essential matrix", "non-finite entry"));
    }
    let (mut u, _, mut v) = linalg::svd3(e)?;
    if linalg::det(&u) < 0.0 {
        u.iter_mut().for_each(|r| r[2] = -r[2]);
    }
    if linalg::det(&v) < 0.0 {
        v.iter_mut().for_each(|r| r[2] = -r[2]);
    }
    let w = [[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]];
    let vt = linalg::transpose(&v);
    let r1 = linalg::mul(&linalg::mul(&u, &w), &vt);
    let r2 = linalg::mul(&linalg::mul(&u, &linalg::transpose(&w)), &vt);
    let t = [u[0][2], u[1][2], u[2][2]];
    let tn = [-t[0], -t[1], -t[2]];
    Ok([(r1, t), (r1, tn), (r2, t), (r2, tn)])
}

/// The four `(R, t)` candidates of an essential matrix without an SVD (Horn 1990): `t` is the unit
/// vector orthogonal to the columns of `E` (the largest cross product of two columns), and with
/// `b = ±t ‖E‖_F / √2`, `R = (cof(E) − [b]ₓ E) / |b|²` (`cof` the cofactor matrix), which is exact
/// for an exact essential matrix and close to a rotation for a nearly exact one. Same order as
/// [`decompose_essential`] up to the sign of `t`. `None` for a (numerically) zero or non-finite E.
pub fn decompose_essential_fast(e: &Mat3) -> Option<[(Mat3, [f64; 3]); 4]> {
    let col = |j: usize| [e[0][j], e[1][j], e[2][j]];
    let cands = [linalg::cross(&col(0), &col(1)), linalg::cross(&col(0), &col(2)), linalg::cross(&col(1), &col(2))];
    let mut t = cands[0];
    for c in &cands[1..] {
        if linalg::dot(c, c) > linalg::dot(&t, &t) {
            t = *c;
        }
    }
    let n = linalg::dot(&t, &t).sqrt();
    let en2 = e.iter().flatten().map(|v| v * v).sum::<f64>();
    if !(n > 1e-300 && n.is_finite() && en2 > 0.0) {
        return None;
    }
    let t = [t[0] / n, t[1] / n, t[2] / n];
    let cof = linalg::cofactor(e);
    let bn = (en2 / 2.0).sqrt();
    let rot = |sign: f64| {
        let b = [sign * bn * t[0], sign * bn * t[1], sign * bn * t[2]];
        let be = linalg::mul(&linalg::skew(&b), e);
        let mut r = [[0.0; 3]; 3];
        for i in 0..3 {
            for j in 0..3 {
                r[i][j] = (cof[i][j] - be[i][j]) / (bn * bn);
            }
        }
        r
    };
    let (r1, r2) = (rot(1.0), rot(-1.0));
    let tn = [-t[0], -t[1], -t[2]];
    Some([(r1, t), (r1, tn), (r2, t), (r2, tn)])
}

/// The `(R, t)` of `E` that puts every correspondence (calibrated coordinates) in front of both
/// cameras, by [`decompose_essential_fast`]; `None` when no candidate does.
pub fn cheiral_pose_all(e: &Mat3, x0: &[Point], x1: &[Point]) -> Option<(Mat3, [f64; 3])> {
    let cands = decompose_essential_fast(e)?;
    cands.into_iter().find(|(r, t)| {
        (0..x0.len())
            .all(|i| matches!(triangulate_depths(r, t, &x0[i], &x1[i]), Some((d0, d1)) if d0 > 0.0 && d1 > 0.0))
    })
}

/// Recovers `(R, t, n_front)` from `E` by the cheirality test: of the four decompositions the one
/// with the most correspondences (calibrated coordinates) triangulating in front of both cameras
/// (`d0 > 0`, `d1 > 0`), over the correspondences with `mask[i]` true (all when `None`).
/// Ties keep the first candidate in the order of [`decompose_essential`].
pub fn recover_pose(e: &Mat3, x0: &[Point], x1: &[Point], mask: Option<&[bool]>) -> Result<(Mat3, [f64; 3], usize)> {
    if x0.len() != x1.len() || mask.is_some_and(|m| m.len() != x0.len()) {
        return Err(Error::mismatch("recover_pose", "point and mask lengths differ"));
    }
    let cands = decompose_essential(e)?;
    let mut best = (cands[0].0, cands[0].1, 0usize);
    for (k, (r, t)) in cands.iter().enumerate() {
        let n = (0..x0.len())
            .filter(|&i| mask.is_none_or(|m| m[i]))
            .filter(|&i| matches!(triangulate_depths(r, t, &x0[i], &x1[i]), Some((d0, d1)) if d0 > 0.0 && d1 > 0.0))
            .count();
        if k == 0 || n > best.2 {
            best = (*r, *t, n);
        }
    }
    Ok(best)
}

/// Rotation matrix `exp([ω]ₓ)` (Rodrigues), `ω` an axis-angle vector in radians.
pub fn rotation_exp(w: &[f64; 3]) -> Mat3 {
    let a = linalg::dot(w, w).sqrt();
    let k = linalg::skew(w);
    let k2 = linalg::mul(&k, &k);
    let (s, c) =
        if a < 1e-8 { (1.0 - a * a / 6.0, 0.5 - a * a / 24.0) } else { (a.sin() / a, (1.0 - a.cos()) / (a * a)) };
    let mut r = linalg::IDENTITY;
    for i in 0..3 {
        for j in 0..3 {
            r[i][j] += s * k[i][j] + c * k2[i][j];
        }
    }
    r
}

/// How much of a plane camera 0 can see, for a decomposition `(R, t, n)` of
/// [`decompose_homography`]: the fraction of the calibrated points `x0` (`[x, y]` of
/// `x̃ = (x, y, 1)`, points of the plane) on one side of the plane's horizon, `max(#{nᵀx̃ > 0},
/// #{nᵀx̃ < 0}) / len`. A point on the plane `nᵀX = d` (`d > 0`) seen along `x̃` has depth
/// `d / nᵀx̃`, so it lies in front of camera 0 exactly when `nᵀx̃ > 0` for this `n`, or `< 0` for
/// the partner solution `(R, −t, −n)`; a decomposition whose fraction is below 1 puts some of the
/// plane behind the camera under both signs and is no physical pose for these points. 0 for no
/// points.
pub fn plane_front_fraction(n: &[f64; 3], x0: &[Point]) -> f64 {
    let (mut front, mut behind) = (0usize, 0usize);
    for x in x0 {
        let depth_sign = n[0] * x[0] + n[1] * x[1] + n[2];
        front += usize::from(depth_sign > 0.0);
        behind += usize::from(depth_sign < 0.0);
    }
    if x0.is_empty() {
        0.0
    } else {
        front.max(behind) as f64 / x0.len() as f64
    }
}

/// One solution `(R, t, n)` of [`decompose_homography`]: `H = R + t nᵀ`, `|n| = 1`.
pub type PlanarPose = (Mat3, [f64; 3], [f64; 3]);

/// The four `(R, t, n)` decompositions of a calibrated homography (Ma, Soatto, Košecká, Sastry,
/// *An Invitation to 3-D Vision*, 2004, §5.3.3). A plane `nᵀ X0 = d` (camera 0's frame, `|n| = 1`,
/// `d > 0`) seen by the cameras `X1 = R X0 + t` induces `x̃1 ∼ (R + (t / d) nᵀ) x̃0` on calibrated
/// points; `h` is that matrix up to any non-zero scale (of either sign). It is first normalised to
/// `Ĥ = ±h / σ₂(h)` with the sign making `det Ĥ > 0` (both camera centres on the same side of the
/// plane, as for a plane that both cameras see); each returned `(R, t, n)` satisfies
/// `R + t nᵀ = Ĥ`, so `t` is the translation divided by the plane's distance `d`. With the SVD
/// `Ĥᵀ Ĥ = V diag(σ₁², 1, σ₃²) Vᵀ` and `uᵢ = (√(1 − σ₃²) v₁ ± √(σ₁² − 1) v₃) / √(σ₁² − σ₃²)`, the
/// solutions are `R = [Ĥv₂, Ĥuᵢ, Ĥv₂ × Ĥuᵢ] [v₂, uᵢ, v₂ × uᵢ]ᵀ`, `n = v₂ × uᵢ`, `t = (Ĥ − R) n`, and
/// the same two with `(n, t)` negated: two essential matrices `[t]ₓ R` up to sign. Of the four, those
/// with `nᵀ x̃0 > 0` for the plane's points (in front of camera 0) are physical; generically two are.
/// `None` for a non-finite or singular `h`, or when `σ₁ ≈ σ₃` (relative spread below 1e-12): a
/// rotation without translation, whose plane is not observable.
pub fn decompose_homography(h: &Mat3) -> Option<[PlanarPose; 4]> {
    if !h.iter().flatten().all(|v| v.is_finite()) {
        return None;
    }
    let (_, s, v) = linalg::svd3(h).ok()?;
    if !(s[2] > 1e-12 * s[0]) {
        return None;
    }
    let sign = if linalg::det(h) < 0.0 { -1.0 } else { 1.0 };
    let hn = linalg::scale(h, sign / s[1]);
    let (l1, l3) = ((s[0] / s[1]).powi(2), (s[2] / s[1]).powi(2));
    if !(l1 - l3 > 1e-12 * l1) {
        return None;
    }
    let col = |j: usize| [v[0][j], v[1][j], v[2][j]];
    let (v1, v2, v3) = (col(0), col(1), col(2));
    let (a, b, c) = ((1.0 - l3).max(0.0).sqrt(), (l1 - 1.0).max(0.0).sqrt(), (l1 - l3).sqrt());
    let hv2 = linalg::mul_vec(&hn, &v2);
    let solve = |sb: f64| {
        let u: [f64; 3] = std::array::from_fn(|k| (a * v1[k] + sb * b * v3[k]) / c);
        let hu = linalg::mul_vec(&hn, &u);
        let n = linalg::cross(&v2, &u);
        let (uu, ww) = ([v2, u, n], [hv2, hu, linalg::cross(&hv2, &hu)]);
        // R = W Uᵀ with the columns above: R[i][j] = Σₖ W[i][k] U[j][k].
        let r: Mat3 = std::array::from_fn(|i| std::array::from_fn(|j| (0..3).map(|k| ww[k][i] * uu[k][j]).sum()));
        let hmr = linalg::mul_vec(&hn, &n);
        let rn = linalg::mul_vec(&r, &n);
        let t = [hmr[0] - rn[0], hmr[1] - rn[1], hmr[2] - rn[2]];
        (r, t, n)
    };
    let neg = |p: &PlanarPose| (p.0, p.1.map(|x| -x), p.2.map(|x| -x));
    let (p1, p2) = (solve(1.0), solve(-1.0));
    Some([p1, p2, neg(&p1), neg(&p2)])
}
