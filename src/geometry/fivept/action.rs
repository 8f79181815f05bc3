//! The 5-point essential matrix by the action matrix (Stewénius, Engels, Nistér 2006): the
//! fallback of the allocation-free solver for samples its hidden-variable polynomial cannot
//! resolve, and the reference solver it is tested against.
//!
//! `E = x X + y Y + z Z + W` over the 4-dimensional null space `{X, Y, Z, W}` of the 5 epipolar
//! constraints. The 10 cubic constraints `det E = 0` and `2 E Eᵀ E − tr(E Eᵀ) E = 0` are written over
//! the 20 monomials of degree ≤ 3 in (x, y, z): the 10 cubic ones first, then the basis
//! `B = [x², xy, xz, y², yz, z², x, y, z, 1]` (an order of its own, not the parent module's).
//! Eliminating the cubic block (10×10 solve) expresses every cubic monomial in B, which gives the
//! action matrix of multiplication by x on B; its real eigenvectors are B evaluated at the
//! solutions, from which x, y, z are read. Allocating (faer's eigendecomposition).

use crate::geometry::linalg::{self, Mat3};

/// Exponents (x, y, z) of the 20 monomials: the 10 cubic ones, then the basis B.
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

/// A cubic polynomial in (x, y, z): coefficients in [`MONOMIALS`] order.
type Poly = [f64; 20];

/// Index in [`MONOMIALS`] of the monomial with exponents `e`.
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

/// `p q`, terms of degree above 3 dropped (the products formed here never have any).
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

/// `p + s q`.
fn poly_add(p: &Poly, q: &Poly, s: f64) -> Poly {
    let mut r = *p;
    r.iter_mut().zip(q).for_each(|(a, b)| *a += s * b);
    r
}

/// The essential matrices in the span `x X + y Y + z Z + W` of `basis` (row-major 3×3 each) by the
/// action matrix of multiplication by x; each with unit Frobenius norm, largest entry positive.
/// None when the elimination block is singular or the eigendecomposition fails.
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
