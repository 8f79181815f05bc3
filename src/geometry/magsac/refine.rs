//! Nonlinear refinement of a relative pose on the essential manifold.
//!
//! Parameters: `E = [t]ₓ R` with the rotation updated on the right, `R ← R exp([ω]ₓ)`, and the unit
//! translation in its tangent plane, `t ← (t + δ₁ b₁ + δ₂ b₂) / ‖·‖` with `b₁, b₂` an orthonormal
//! basis of `t^⊥` — 5 parameters, no gauge freedom.
//!
//! Cost: `Σᵢ ρ(|sᵢ|)` over the chosen correspondences, `sᵢ` the signed Sampson distance in pixels of
//! `F = K1⁻ᵀ E K0⁻¹` (`sᵢ = x̃1ᵀ F x̃0 / √((F x̃0)₁² + (F x̃0)₂² + (Fᵀ x̃1)₁² + (Fᵀ x̃1)₂²)`) and `ρ` the
//! MAGSAC++ loss ([`MagsacLoss`]). Minimised by Levenberg–Marquardt on iteratively re-weighted
//! normal equations: with the MAGSAC++ weights `wᵢ = w(|sᵢ|)` (∝ ρ'(s)/s, see
//! [`super`]), the step solves `(JᵀWJ + λ diag(JᵀWJ)) δ = −JᵀW s` with the analytic
//! Jacobian `J = ∂s/∂(ω, δ)`; a step is accepted only when it lowers the cost (so the cost never
//! increases), λ is divided by 10 on success and multiplied by 10 on failure; it stops when a step
//! lowers the cost by less than `CONVERGED` = 1e-6 (relative), when no step does, or after the given
//! number of accepted steps.

use super::loss::MagsacLoss;
use crate::geometry::epipolar::{self, EpipolarTerms};
use crate::geometry::linalg::{self, Mat3, Point};
use crate::geometry::pose;

/// Relative cost decrease below which an accepted step ends the refinement. Later steps of the
/// re-weighted problem keep shaving off ever smaller amounts (at 1e-10 the local optimisation used all
/// of its 12 steps in 261 of 287 calls) without moving the pose measurably: at 1e-6 the poses of
/// `scripts/bench_geometry.py`'s 800 scenes keep their AUC to 0.001, for ~2% less time.
const CONVERGED: f64 = 1e-6;

/// Outcome of [`refine_essential`].
#[derive(Debug, Clone, Copy)]
pub struct RefineStats {
    /// `Σ ρ(|sᵢ|)` at the input pose.
    pub initial_cost: f64,
    /// `Σ ρ(|sᵢ|)` at the returned pose (never above `initial_cost`).
    pub final_cost: f64,
    /// Accepted steps.
    pub iterations: usize,
}

/// Orthonormal basis of the plane orthogonal to the unit vector `t`.
fn tangent_basis(t: &[f64; 3]) -> ([f64; 3], [f64; 3]) {
    let helper = if t[0].abs() < 0.9 { [1.0, 0.0, 0.0] } else { [0.0, 1.0, 0.0] };
    let b1 = linalg::cross(t, &helper);
    let n = linalg::dot(&b1, &b1).sqrt();
    let b1 = [b1[0] / n, b1[1] / n, b1[2] / n];
    (b1, linalg::cross(t, &b1))
}

/// The correspondences of the cost and the calibrations that map E to the pixel F.
struct Pixels<'a> {
    x0: &'a [Point],
    x1: &'a [Point],
    idx: &'a [usize],
    k0i: Mat3,
    k1i: Mat3,
}

impl Pixels<'_> {
    fn f_of(&self, e: &Mat3) -> Mat3 {
        epipolar::fundamental_from_essential_inv(e, &self.k0i, &self.k1i)
    }
    fn cost(&self, r: &Mat3, t: &[f64; 3], loss: &MagsacLoss) -> f64 {
        let f = self.f_of(&pose::essential_from_rt(r, t));
        let mut c = 0.0;
        for &i in self.idx {
            // ρ from the squared distance: no square root, and no division for outliers.
            let terms = EpipolarTerms::new(&f, &self.x0[i], &self.x1[i]);
            c += loss.loss_fast_ratio(terms.e * terms.e, terms.sampson_den());
        }
        c
    }
}

/// Solves the symmetric positive definite 5×5 system `h x = g` by Cholesky; `None` when not SPD.
fn cholesky_solve(h: &[[f64; 5]; 5], g: &[f64; 5]) -> Option<[f64; 5]> {
    let mut l = [[0.0f64; 5]; 5];
    for i in 0..5 {
        for j in 0..=i {
            let mut s = h[i][j];
            for k in 0..j {
                s -= l[i][k] * l[j][k];
            }
            if i == j {
                if !(s > 0.0) {
                    return None;
                }
                l[i][i] = s.sqrt();
            } else {
                l[i][j] = s / l[j][j];
            }
        }
    }
    let mut y = [0.0f64; 5];
    for i in 0..5 {
        let mut s = g[i];
        for k in 0..i {
            s -= l[i][k] * y[k];
        }
        y[i] = s / l[i][i];
    }
    let mut x = [0.0f64; 5];
    for i in (0..5).rev() {
        let mut s = y[i];
        for k in i + 1..5 {
            s -= l[k][i] * x[k];
        }
        x[i] = s / l[i][i];
    }
    x.iter().all(|v| v.is_finite()).then_some(x)
}

/// Refines `(r, t)` (`X1 = R X0 + t`, `|t| = 1`) by minimising `Σ ρ(|sᵢ|)` over the correspondences
/// `idx` of the pixel points `x0`, `x1` with `K0⁻¹ = k0i`, `K1⁻¹ = k1i` (see the module
/// documentation), at most `max_iterations` accepted steps. Returns the refined pose (the input
/// when no step lowers the cost) and the costs before and after.
pub fn refine_essential(
    x0: &[Point],
    x1: &[Point],
    idx: &[usize],
    k0i: &Mat3,
    k1i: &Mat3,
    loss: &MagsacLoss,
    r: &Mat3,
    t: &[f64; 3],
    max_iterations: usize,
) -> (Mat3, [f64; 3], RefineStats) {
    let px = Pixels { x0, x1, idx, k0i: *k0i, k1i: *k1i };
    let tn = linalg::dot(t, t).sqrt();
    let (mut r, mut t) = (*r, [t[0] / tn, t[1] / tn, t[2] / tn]);
    let mut cost = px.cost(&r, &t, loss);
    let initial_cost = cost;
    let mut lambda = 1e-4;
    let mut accepted = 0;
    if !cost.is_finite() || idx.len() < 5 {
        return (r, t, RefineStats { initial_cost, final_cost: cost, iterations: 0 });
    }
    let gens: [Mat3; 3] =
        [linalg::skew(&[1.0, 0.0, 0.0]), linalg::skew(&[0.0, 1.0, 0.0]), linalg::skew(&[0.0, 0.0, 1.0])];
    'outer: for _ in 0..max_iterations {
        // Derivatives of F with respect to the 5 parameters at the current pose:
        // ∂E/∂ωₖ = [t]ₓ R Gₖ (Gₖ the generators) and ∂E/∂δⱼ = [bⱼ]ₓ R.
        let (b1, b2) = tangent_basis(&t);
        let e = pose::essential_from_rt(&r, &t);
        let f = px.f_of(&e);
        let mut df = [[[0.0; 3]; 3]; 5];
        for k in 0..3 {
            df[k] = px.f_of(&linalg::mul(&e, &gens[k]));
        }
        df[3] = px.f_of(&pose::essential_from_rt(&r, &b1));
        df[4] = px.f_of(&pose::essential_from_rt(&r, &b2));
        let mut h = [[0.0f64; 5]; 5];
        let mut g = [0.0f64; 5];
        for &i in idx {
            let (a, b) = (&x0[i], &x1[i]);
            let terms = EpipolarTerms::new(&f, a, b);
            let (l, m, c) = (terms.l, terms.lt, terms.e);
            let d = terms.sampson_den().sqrt();
            if !(d > 0.0) {
                continue;
            }
            // One division per point (the nine entries below divide by d too).
            let inv_d = 1.0 / d;
            let s = c * inv_d;
            let w = loss.weight_fast(s.abs());
            if w <= 0.0 {
                continue;
            }
            // ∂s/∂F_ab = (x1_a x0_b − s/d (l_a x0_b [a<2] + x1_a m_b [b<2])) / d
            let (xa, xb) = ([a[0], a[1], 1.0], [b[0], b[1], 1.0]);
            let sd = s * inv_d;
            let mut gf = [[0.0f64; 3]; 3];
            for p in 0..3 {
                for q in 0..3 {
                    let mut v = xb[p] * xa[q];
                    if p < 2 {
                        v -= sd * l[p] * xa[q];
                    }
                    if q < 2 {
                        v -= sd * xb[p] * m[q];
                    }
                    gf[p][q] = v * inv_d;
                }
            }
            let mut j = [0.0f64; 5];
            for k in 0..5 {
                let mut v = 0.0;
                for p in 0..3 {
                    for q in 0..3 {
                        v += gf[p][q] * df[k][p][q];
                    }
                }
                j[k] = v;
            }
            for p in 0..5 {
                g[p] -= w * j[p] * s;
                for q in 0..=p {
                    h[p][q] += w * j[p] * j[q];
                }
            }
        }
        for p in 0..5 {
            for q in 0..p {
                h[q][p] = h[p][q];
            }
        }
        for _ in 0..8 {
            let mut hd = h;
            for p in 0..5 {
                hd[p][p] += lambda * h[p][p].max(1e-12 * (h[0][0] + h[3][3]).max(1e-300));
            }
            let Some(step) = cholesky_solve(&hd, &g) else {
                lambda *= 10.0;
                continue;
            };
            let rn = linalg::mul(&r, &pose::rotation_exp(&[step[0], step[1], step[2]]));
            let nt = [
                t[0] + step[3] * b1[0] + step[4] * b2[0],
                t[1] + step[3] * b1[1] + step[4] * b2[1],
                t[2] + step[3] * b1[2] + step[4] * b2[2],
            ];
            let nn = linalg::dot(&nt, &nt).sqrt();
            let tn = [nt[0] / nn, nt[1] / nn, nt[2] / nn];
            let c = px.cost(&rn, &tn, loss);
            if c < cost {
                let small = cost - c <= CONVERGED * cost;
                (r, t, cost) = (rn, tn, c);
                accepted += 1;
                lambda = (lambda * 0.1).max(1e-10);
                if small {
                    break 'outer;
                }
                continue 'outer;
            }
            lambda *= 10.0;
        }
        break;
    }
    (r, t, RefineStats { initial_cost, final_cost: cost, iterations: accepted })
}
