//! Allocation-free 5-point essential matrix solver (the method of Nistér 2004, hidden variable z).
//!
//! 1. The 5 epipolar constraints `x̃1ᵀ E x̃0 = 0` are rows of a 5×9 matrix `A`; its 4-dimensional
//!    null space (Householder QR of `Aᵀ`: the last 4 columns of `Q`) gives `E = x X + y Y + z Z + W`.
//! 2. `det E = 0` and `2 E Eᵀ E − tr(E Eᵀ) E = 0` are 10 cubic equations over the 20 monomials of
//!    degree ≤ 3 in (x, y, z), ordered
//!    `x³, y³, x²y, xy², x²z, x², y²z, y², xyz, xy | xz², xz, x, yz², yz, y, z³, z², z, 1`.
//! 3. Elimination (partial pivoting) of the first 10 columns, reduced to the identity on rows 4–9
//!    (which is all step 4 needs). Rows 4–9 then read
//!    `m + x p(z) + y q(z) + s(z) = 0` for the leading monomials `x²z, x², y²z, y², xyz, xy`;
//!    subtracting z times the row of `x²` from that of `x²z` (and likewise for y², xy) leaves three
//!    equations linear in `(x, y, 1)` with coefficients polynomial in z: `B(z) [x, y, 1]ᵀ = 0`,
//!    degrees (3, 3, 4) per row.
//! 4. `det B(z)` has degree 10; its real roots (`poly::real_roots`) give z, the null
//!    vector of `B(z)` (the largest cross product of two rows) gives x and y.
//!
//! 5. Each (x, y, z) is polished by Gauss–Newton on the 10 cubic equations and kept only when it
//!    solves them (relative residual ≤ 1e-9); near-double roots of the polynomial are candidates
//!    too, and when one of them fails the sample falls back to the action matrix (faer eigen).
//!    Inside RANSAC (`fallback` false) the roots come from `poly::real_roots_sturm`
//!    instead, without near-double candidates, and a root whose (x, y, z) already solves the
//!    system to the acceptance tolerance is not polished (together ~1.5× faster; the true E is
//!    missed to 1e-7 on 12 of 20 000 random exact samples, to 1e-5 on 1).
//!
//! Everything lives in fixed-size stack arrays (except the rare fallback). Degenerate samples
//! (rank-deficient `A`, a singular elimination block) give no solutions. On 100 000 random exact
//! samples the true E is missed (no solution within 1e-7) in 4 cases, the action-matrix reference
//! (`action`, the fallback's solver) in 21 (`five_point_recovery_rate` in the solvers' tests
//! checks 20 000 of them).

mod action;

use super::linalg::{self, Mat3, Point};
use super::poly;

pub(crate) use action::essential_from_basis_action;

/// Exponents (x, y, z) of the 20 monomials, in the elimination order of the module documentation.
const MONO: [[u8; 3]; 20] = [
    [3, 0, 0],
    [0, 3, 0],
    [2, 1, 0],
    [1, 2, 0],
    [2, 0, 1],
    [2, 0, 0],
    [0, 2, 1],
    [0, 2, 0],
    [1, 1, 1],
    [1, 1, 0],
    [1, 0, 2],
    [1, 0, 1],
    [1, 0, 0],
    [0, 1, 2],
    [0, 1, 1],
    [0, 1, 0],
    [0, 0, 3],
    [0, 0, 2],
    [0, 0, 1],
    [0, 0, 0],
];

/// Exponents of the quadratic polynomials' monomials: x², xy, xz, y², yz, z², x, y, z, 1.
const QUAD: [[u8; 3]; 10] =
    [[2, 0, 0], [1, 1, 0], [1, 0, 1], [0, 2, 0], [0, 1, 1], [0, 0, 2], [1, 0, 0], [0, 1, 0], [0, 0, 1], [0, 0, 0]];

/// Exponents of the linear polynomials' monomials: x, y, z, 1.
const LIN: [[u8; 3]; 4] = [[1, 0, 0], [0, 1, 0], [0, 0, 1], [0, 0, 0]];

/// `QL[q][l]`: index in [`MONO`] of `QUAD[q] · LIN[l]`.
const QL: [[usize; 4]; 10] = {
    let mut t = [[0usize; 4]; 10];
    let mut q = 0;
    while q < 10 {
        let mut l = 0;
        while l < 4 {
            let e = [QUAD[q][0] + LIN[l][0], QUAD[q][1] + LIN[l][1], QUAD[q][2] + LIN[l][2]];
            let mut k = 0;
            while k < 20 {
                if MONO[k][0] == e[0] && MONO[k][1] == e[1] && MONO[k][2] == e[2] {
                    t[q][l] = k;
                }
                k += 1;
            }
            l += 1;
        }
        q += 1;
    }
    t
};

type Lin = [f64; 4];
type Quad = [f64; 10];
type Cubic = [f64; 20];

#[inline]
fn mul_ll(a: &Lin, b: &Lin) -> Quad {
    [
        a[0] * b[0],
        a[0] * b[1] + a[1] * b[0],
        a[0] * b[2] + a[2] * b[0],
        a[1] * b[1],
        a[1] * b[2] + a[2] * b[1],
        a[2] * b[2],
        a[0] * b[3] + a[3] * b[0],
        a[1] * b[3] + a[3] * b[1],
        a[2] * b[3] + a[3] * b[2],
        a[3] * b[3],
    ]
}

#[inline]
fn add_ql(acc: &mut Cubic, q: &Quad, l: &Lin) {
    for i in 0..10 {
        for j in 0..4 {
            acc[QL[i][j]] += q[i] * l[j];
        }
    }
}

#[inline]
fn quad_axpy(acc: &mut Quad, a: &Quad, s: f64) {
    for i in 0..10 {
        acc[i] += s * a[i];
    }
}

/// Orthonormal basis of the null space of the 5×9 matrix with rows `a` (Householder QR of `aᵀ`),
/// or `None` when `a` is numerically rank-deficient (`|R_kk| ≤ 1e-12 · max row norm`).
fn null_space_5x9(a: &[[f64; 9]; 5]) -> Option<[[f64; 9]; 4]> {
    let mut cols = *a; // cols[k] is column k of Aᵀ
    let scale = a.iter().map(|r| r.iter().map(|v| v * v).sum::<f64>()).fold(0.0f64, f64::max).sqrt();
    if !(scale > 0.0 && scale.is_finite()) {
        return None;
    }
    let mut vs = [[0.0f64; 9]; 5];
    let mut vn = [0.0f64; 5];
    for k in 0..5 {
        let nx = cols[k][k..].iter().map(|v| v * v).sum::<f64>().sqrt();
        if !(nx > 1e-12 * scale) {
            return None;
        }
        let alpha = if cols[k][k] > 0.0 { -nx } else { nx };
        let mut v = [0.0f64; 9];
        v[k..].copy_from_slice(&cols[k][k..]);
        v[k] -= alpha;
        let n2: f64 = v[k..].iter().map(|x| x * x).sum();
        // Full-length loops (fixed trip count, unrolled): `v` is exactly zero above `k`, so the
        // extra terms add exact zeros and leave the entries unchanged.
        for j in k + 1..5 {
            let d: f64 = (0..9).map(|i| v[i] * cols[j][i]).sum::<f64>() * 2.0 / n2;
            for i in 0..9 {
                cols[j][i] -= d * v[i];
            }
        }
        vs[k] = v;
        vn[k] = n2;
    }
    let mut out = [[0.0f64; 9]; 4];
    for (j, o) in out.iter_mut().enumerate() {
        o[5 + j] = 1.0;
        for k in (0..5).rev() {
            let v = &vs[k];
            let d: f64 = (0..9).map(|i| v[i] * o[i]).sum::<f64>() * 2.0 / vn[k];
            for i in 0..9 {
                o[i] -= d * v[i];
            }
        }
    }
    Some(out)
}

/// The 5 epipolar rows `x̃1ᵀ E x̃0 = 0` (coefficients of E row-major) of calibrated points.
fn epipolar_rows(x0: &[Point; 5], x1: &[Point; 5]) -> [[f64; 9]; 5] {
    let mut a = [[0.0; 9]; 5];
    for i in 0..5 {
        let p = [x0[i][0], x0[i][1], 1.0];
        let q = [x1[i][0], x1[i][1], 1.0];
        for r in 0..3 {
            for c in 0..3 {
                a[i][3 * r + c] = q[r] * p[c];
            }
        }
    }
    a
}

/// Critical points of `det B(z)` with `|det B| ≤ NEAR_DOUBLE_TOL · Σ|c_i||z|^i` are polished as
/// candidate solutions: a pair of close real solutions of the system can become a complex pair of
/// the rounded polynomial. When such a candidate does not polish to a new solution, the sample is
/// solved again by the action matrix (about 1% of random samples).
const NEAR_DOUBLE_TOL: f64 = 1e-9;

/// A polished solution is kept when its constraint residual is below `ACCEPT_TOL · ‖M‖ · ‖v‖`.
const ACCEPT_TOL: f64 = 1e-9;

/// Monomial values (in [`MONO`] order) and their partial derivatives at `p = (x, y, z)`.
fn monomials(p: &[f64; 3]) -> ([f64; 20], [[f64; 20]; 3]) {
    let w = powers(p);
    let v = monomial_values(&w);
    let mut d = [[0.0; 20]; 3];
    for (k, e) in MONO.iter().enumerate() {
        let e = [e[0] as usize, e[1] as usize, e[2] as usize];
        for a in 0..3 {
            if e[a] > 0 {
                let mut t = e[a] as f64;
                for b in 0..3 {
                    t *= if a == b { w[b][e[b] - 1] } else { w[b][e[b]] };
                }
                d[a][k] = t;
            }
        }
    }
    (v, d)
}

/// Whether `p` solves the 10 cubic constraints to the acceptance tolerance of [`polish`] (the
/// residual without the Jacobian).
fn solves(m: &[[f64; 20]; 10], m_norm: f64, p: &[f64; 3]) -> bool {
    let v = monomial_values(&powers(p));
    let mut norm = 0.0;
    for row in m {
        let f: f64 = row.iter().zip(&v).map(|(a, b)| a * b).sum();
        norm += f * f;
    }
    norm.sqrt() <= ACCEPT_TOL * m_norm * monomial_norm(&v)
}

/// `[1, v, v², v³]` for each of x, y, z.
fn powers(p: &[f64; 3]) -> [[f64; 4]; 3] {
    let pw = |v: f64| [1.0, v, v * v, v * v * v];
    [pw(p[0]), pw(p[1]), pw(p[2])]
}

/// The 20 monomials of [`MONO`] from [`powers`].
fn monomial_values(w: &[[f64; 4]; 3]) -> [f64; 20] {
    std::array::from_fn(|k| {
        let e = MONO[k];
        w[0][e[0] as usize] * w[1][e[1] as usize] * w[2][e[2] as usize]
    })
}

/// Euclidean norm of a monomial vector (the scale of the acceptance test).
fn monomial_norm(v: &[f64; 20]) -> f64 {
    v.iter().map(|x| x * x).sum::<f64>().sqrt()
}

/// Up to 4 Gauss–Newton steps on the 10 cubic constraints `M · monomials(x, y, z) = 0` from the
/// root `p` of the hidden-variable polynomial (whose conditioning can be worse than the system's);
/// a step is kept only when it lowers the residual norm. Returns the point and whether it solves
/// the system: `‖M v‖ ≤ ACCEPT_TOL · ‖M‖_F · ‖v‖`.
fn polish(m: &[[f64; 20]; 10], m_norm: f64, mut p: [f64; 3]) -> ([f64; 3], bool) {
    let residual = |p: &[f64; 3]| {
        let (v, d) = monomials(p);
        let mut f = [0.0; 10];
        let mut j = [[0.0; 3]; 10];
        for r in 0..10 {
            for k in 0..20 {
                f[r] += m[r][k] * v[k];
                for a in 0..3 {
                    j[r][a] += m[r][k] * d[a][k];
                }
            }
        }
        (f, j)
    };
    let (mut f, mut j) = residual(&p);
    let mut norm: f64 = f.iter().map(|v| v * v).sum();
    let vnorm = |p: &[f64; 3]| monomial_norm(&monomial_values(&powers(p)));
    for _ in 0..4 {
        // Converged to rounding level: stop.
        if norm.sqrt() <= 1e-4 * ACCEPT_TOL * m_norm * vnorm(&p) {
            break;
        }
        let mut h = [[0.0; 3]; 3];
        let mut g = [0.0; 3];
        for r in 0..10 {
            for a in 0..3 {
                g[a] -= j[r][a] * f[r];
                for b in 0..3 {
                    h[a][b] += j[r][a] * j[r][b];
                }
            }
        }
        let Some(hi) = linalg::inverse(&h) else { break };
        let s = linalg::mul_vec(&hi, &g);
        let q = [p[0] + s[0], p[1] + s[1], p[2] + s[2]];
        let (nf, nj) = residual(&q);
        let nn: f64 = nf.iter().map(|v| v * v).sum();
        if !(nn < norm) {
            break;
        }
        (p, f, j, norm) = (q, nf, nj, nn);
    }
    (p, norm.sqrt() <= ACCEPT_TOL * m_norm * vnorm(&p))
}

/// Up to 10 essential matrices in the span `x X + y Y + z Z + W` of `basis` (row-major 3×3 each)
/// satisfying the cubic constraints, written to `out` (unit Frobenius norm, largest entry
/// positive); returns their number.
///
/// With `fallback` false the rare action-matrix fallback is skipped (inside RANSAC a missed
/// solution of an ill-conditioned sample costs nothing but that sample).
pub(crate) fn solve_from_basis(basis: &[[f64; 9]; 4], fallback: bool, out: &mut [Mat3; 10]) -> usize {
    // E entries as linear polynomials in x, y, z.
    let mut e = [[[0.0f64; 4]; 3]; 3];
    for i in 0..3 {
        for j in 0..3 {
            for k in 0..4 {
                e[i][j][k] = basis[k][3 * i + j];
            }
        }
    }
    let mut m = [[0.0f64; 20]; 10];
    // det E by the first row.
    let minor = |a: usize, b: usize, c: usize, d: usize| {
        let mut q = mul_ll(&e[1][a], &e[2][b]);
        quad_axpy(&mut q, &mul_ll(&e[1][c], &e[2][d]), -1.0);
        q
    };
    let (m0, m1, m2) = (minor(1, 2, 2, 1), minor(0, 2, 2, 0), minor(0, 1, 1, 0));
    add_ql(&mut m[0], &m0, &e[0][0]);
    let mut n1 = m1;
    n1.iter_mut().for_each(|v| *v = -*v);
    add_ql(&mut m[0], &n1, &e[0][1]);
    add_ql(&mut m[0], &m2, &e[0][2]);
    // E Eᵀ (symmetric) and its trace.
    let mut eet = [[[0.0f64; 10]; 3]; 3];
    for i in 0..3 {
        for j in i..3 {
            let mut q = [0.0; 10];
            for k in 0..3 {
                quad_axpy(&mut q, &mul_ll(&e[i][k], &e[j][k]), 1.0);
            }
            eet[i][j] = q;
            eet[j][i] = q;
        }
    }
    let mut tr = eet[0][0];
    quad_axpy(&mut tr, &eet[1][1], 1.0);
    quad_axpy(&mut tr, &eet[2][2], 1.0);
    // (2 E Eᵀ − tr I) E = 0.
    for i in 0..3 {
        let mut mi = [[0.0f64; 10]; 3];
        for k in 0..3 {
            mi[k] = eet[i][k];
            mi[k].iter_mut().for_each(|v| *v *= 2.0);
        }
        quad_axpy(&mut mi[i], &tr, -1.0);
        for j in 0..3 {
            let row = &mut m[1 + 3 * i + j];
            for k in 0..3 {
                add_ql(row, &mi[k], &e[k][j]);
            }
        }
    }
    let original = m;
    let m_norm = m.iter().flatten().map(|v| v * v).sum::<f64>().sqrt();
    // Elimination of the first 10 columns (partial pivoting, rows addressed through `perm`, no row
    // swaps): forward elimination below each pivot, then back-substitution among the last six
    // pivot rows only — those are the rows B(z) reads, and in the upper-triangular system they
    // depend on no earlier row. About 2/3 of the work of a full Gauss–Jordan.
    let amax = m.iter().flat_map(|r| r[..10].iter()).fold(0.0f64, |a, v| a.max(v.abs()));
    if !(amax > 0.0 && amax.is_finite()) {
        return 0;
    }
    let mut perm: [usize; 10] = std::array::from_fn(|i| i);
    for col in 0..10 {
        let mut p = col;
        for r in col + 1..10 {
            if m[perm[r]][col].abs() > m[perm[p]][col].abs() {
                p = r;
            }
        }
        if !(m[perm[p]][col].abs() > 1e-14 * amax) {
            return 0;
        }
        perm.swap(col, p);
        let pr = perm[col];
        let inv = 1.0 / m[pr][col];
        // Full-length rows (fixed trip count, unrolled): the pivot row's entries left of `col` are
        // exact zeros, so the extra updates change nothing.
        for v in m[pr].iter_mut() {
            *v *= inv;
        }
        let pivot = m[pr];
        for &r in &perm[col + 1..] {
            let f = m[r][col];
            if f == 0.0 {
                continue;
            }
            for (v, p) in m[r].iter_mut().zip(&pivot) {
                *v -= f * p;
            }
        }
    }
    for col in (5..10).rev() {
        let pivot = m[perm[col]];
        for &r in &perm[4..col] {
            let f = m[r][col];
            if f == 0.0 {
                continue;
            }
            for (v, p) in m[r].iter_mut().zip(&pivot) {
                *v -= f * p;
            }
        }
    }
    // B(z): rows (x²z, x²), (y²z, y²), (xyz, xy); ascending coefficients in z.
    let mut b = [[[0.0f64; 5]; 3]; 3];
    for (r, (ez, e0)) in [(4usize, 5usize), (6, 7), (8, 9)].into_iter().enumerate() {
        // Row i of the reduced system (leading monomial i) is m[perm[i]]; columns 10.. are used.
        let (te, tf) = (&m[perm[ez]], &m[perm[e0]]);
        // x: p_e − z p_f with p = T[12] + T[11] z + T[10] z²
        b[r][0] = [te[12], te[11] - tf[12], te[10] - tf[11], -tf[10], 0.0];
        b[r][1] = [te[15], te[14] - tf[15], te[13] - tf[14], -tf[13], 0.0];
        b[r][2] = [te[19], te[18] - tf[19], te[17] - tf[18], te[16] - tf[17], -tf[16]];
    }
    // det B(z), degree 10, by the first row (entry lengths 4, 4, 5).
    let len = |c: usize| if c == 2 { 5 } else { 4 };
    let minor = |i: usize, j: usize, k: usize, l: usize| {
        let (mut p, mut q) = ([0.0f64; 8], [0.0f64; 8]);
        poly::mul_into(&b[1][i][..len(i)], &b[2][j][..len(j)], &mut p);
        poly::mul_into(&b[1][k][..len(k)], &b[2][l][..len(l)], &mut q);
        for (a, c) in p.iter_mut().zip(&q) {
            *a -= c;
        }
        (p, len(i) + len(j) - 1)
    };
    let mut det = [0.0f64; 11];
    let mut prod = [0.0f64; 11];
    for (col, sign, (i, j, k, l)) in [(0usize, 1.0f64, (1, 2, 2, 1)), (1, -1.0, (0, 2, 2, 0)), (2, 1.0, (0, 1, 1, 0))] {
        let (c, n) = minor(i, j, k, l);
        poly::mul_into(&b[0][col][..len(col)], &c[..n], &mut prod);
        for q in 0..(len(col) + n - 1) {
            det[q] += sign * prod[q];
        }
    }
    let mut zs = [0.0f64; 2 * poly::MAX_DEGREE];
    let (n_roots, n_near) = if fallback {
        poly::real_roots_near(&det, NEAR_DOUBLE_TOL, &mut zs)
    } else {
        // Inside RANSAC: the (faster) Sturm isolation, without near-double candidates.
        (poly::real_roots_sturm(&det, &mut zs), 0)
    };
    let mut count = 0;
    let mut near_failed = false;
    for (zi, &z) in zs[..n_roots + n_near].iter().enumerate() {
        let mut bz = [[0.0f64; 3]; 3];
        for r in 0..3 {
            for c in 0..3 {
                bz[r][c] = poly::eval(&b[r][c], z);
            }
        }
        let cands = [linalg::cross(&bz[0], &bz[1]), linalg::cross(&bz[0], &bz[2]), linalg::cross(&bz[1], &bz[2])];
        let mut best = cands[0];
        for c in &cands[1..] {
            if linalg::dot(c, c) > linalg::dot(&best, &best) {
                best = *c;
            }
        }
        let nb = linalg::dot(&best, &best).sqrt();
        if !(best[2].abs() > 1e-14 * nb) {
            continue;
        }
        let p0 = [best[0] / best[2], best[1] / best[2], z];
        // Inside RANSAC a root that already solves the system is used as it is.
        let ([x, y, z], ok) =
            if !fallback && solves(&original, m_norm, &p0) { (p0, true) } else { polish(&original, m_norm, p0) };
        if !ok || count == out.len() {
            if zi >= n_roots {
                near_failed = true;
            }
            continue;
        }
        let mut em = [[0.0; 3]; 3];
        for i in 0..3 {
            for j in 0..3 {
                let k = 3 * i + j;
                em[i][j] = x * basis[0][k] + y * basis[1][k] + z * basis[2][k] + basis[3][k];
            }
        }
        let Some(em) = linalg::normalize_projective(&em) else { continue };
        // Near-double candidates can converge to a solution already found.
        let dup =
            out[..count].iter().any(|o| o.iter().flatten().zip(em.iter().flatten()).all(|(a, b)| (a - b).abs() < 1e-9));
        if !dup {
            out[count] = em;
            count += 1;
        } else if zi >= n_roots {
            near_failed = true;
        }
    }
    if near_failed && fallback {
        // A cluster of solutions the rounded polynomial cannot separate (rare): the action matrix.
        let basis: Vec<Mat3> = basis.iter().map(|v| linalg::from_row_major(v)).collect();
        let sols = essential_from_basis_action(&basis);
        let n = sols.len().min(out.len());
        out[..n].copy_from_slice(&sols[..n]);
        return n;
    }
    count
}

/// 5-point essential matrices of a minimal sample into `out`, allocation-free; returns their
/// number (0 for a degenerate sample or a non-finite coordinate). Input: 5 correspondences
/// `x0[i] ↔ x1[i]` in calibrated coordinates. Output: `out[..n]`, each with singular values
/// ∝ (1, 1, 0), unit Frobenius norm, largest entry positive.
///
/// `fallback` true is the solver of [`super::solvers::essential_5pt`] (near-double roots are
/// candidates, and a sample they leave unresolved is solved again by the action matrix); false is
/// the RANSAC variant of the module documentation (step 5), ~1.5× faster and very rarely missing
/// the true E of an ill-conditioned sample.
pub fn essential_5pt_minimal(x0: &[Point; 5], x1: &[Point; 5], fallback: bool, out: &mut [Mat3; 10]) -> usize {
    if !x0.iter().chain(x1).all(|p| p[0].is_finite() && p[1].is_finite()) {
        return 0;
    }
    match null_space_5x9(&epipolar_rows(x0, x1)) {
        Some(basis) => solve_from_basis(&basis, fallback, out),
        None => 0,
    }
}
