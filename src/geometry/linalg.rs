//! Small dense linear algebra for two-view geometry (f64): the point and matrix types every
//! submodule uses, 3×3 helpers, and (crate-internal) SVD, null spaces, linear solves and a
//! symmetric eigensolver for the least-squares fits.
//!
//! 3×3 matrices are row-major `[[f64; 3]; 3]` (`m[row][col]`). Null spaces and singular value
//! decompositions go through faer (`faer::Mat::thin_svd`), run sequentially (faer is built without
//! rayon), so results are deterministic.

use crate::{Error, Result};

/// 2D point `[x, y]`: pixels (x right, y down) or calibrated coordinates, as each function says.
pub type Point = [f64; 2];

/// Row-major 3×3 matrix, `m[row][col]`.
pub type Mat3 = [[f64; 3]; 3];

/// The 3×3 identity.
pub const IDENTITY: Mat3 = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];

/// Matrix product `a b`.
pub fn mul(a: &Mat3, b: &Mat3) -> Mat3 {
    let mut c = [[0.0; 3]; 3];
    for i in 0..3 {
        for j in 0..3 {
            c[i][j] = a[i][0] * b[0][j] + a[i][1] * b[1][j] + a[i][2] * b[2][j];
        }
    }
    c
}

/// Transpose `aᵀ`.
pub fn transpose(a: &Mat3) -> Mat3 {
    let mut t = [[0.0; 3]; 3];
    for i in 0..3 {
        for j in 0..3 {
            t[i][j] = a[j][i];
        }
    }
    t
}

/// Matrix–vector product `a v`.
pub fn mul_vec(a: &Mat3, v: &[f64; 3]) -> [f64; 3] {
    [
        a[0][0] * v[0] + a[0][1] * v[1] + a[0][2] * v[2],
        a[1][0] * v[0] + a[1][1] * v[1] + a[1][2] * v[2],
        a[2][0] * v[0] + a[2][1] * v[1] + a[2][2] * v[2],
    ]
}

/// Determinant (cofactor expansion along the first row).
pub fn det(a: &Mat3) -> f64 {
    a[0][0] * (a[1][1] * a[2][2] - a[1][2] * a[2][1]) - a[0][1] * (a[1][0] * a[2][2] - a[1][2] * a[2][0])
        + a[0][2] * (a[1][0] * a[2][1] - a[1][1] * a[2][0])
}

/// The cofactor matrix: `cof(A)[i][j]` is the signed minor of `A[i][j]`, so that
/// `A⁻¹ = cof(A)ᵀ / det A` (the adjugate is `cof(A)ᵀ`).
pub fn cofactor(a: &Mat3) -> Mat3 {
    let mut c = [[0.0; 3]; 3];
    for i in 0..3 {
        for j in 0..3 {
            let (i1, i2) = ((i + 1) % 3, (i + 2) % 3);
            let (j1, j2) = ((j + 1) % 3, (j + 2) % 3);
            c[i][j] = a[i1][j1] * a[i2][j2] - a[i1][j2] * a[i2][j1];
        }
    }
    c
}

/// Inverse of a 3×3 matrix; `None` when `|det| ≤ 1e-300` or the result is not finite.
pub fn inverse(a: &Mat3) -> Option<Mat3> {
    let d = det(a);
    if !d.is_finite() || d.abs() <= 1e-300 {
        return None;
    }
    let c = cofactor(a);
    let mut r = [[0.0; 3]; 3];
    for i in 0..3 {
        for j in 0..3 {
            r[i][j] = c[j][i] / d;
        }
    }
    r.iter().flatten().all(|v| v.is_finite()).then_some(r)
}

/// Skew-symmetric cross-product matrix `[t]ₓ` with `[t]ₓ v = t × v`.
pub fn skew(t: &[f64; 3]) -> Mat3 {
    [[0.0, -t[2], t[1]], [t[2], 0.0, -t[0]], [-t[1], t[0], 0.0]]
}

/// `s a`.
pub fn scale(a: &Mat3, s: f64) -> Mat3 {
    let mut r = *a;
    r.iter_mut().flatten().for_each(|v| *v *= s);
    r
}

/// Frobenius norm.
pub fn norm(a: &Mat3) -> f64 {
    a.iter().flatten().map(|v| v * v).sum::<f64>().sqrt()
}

/// `a / ‖a‖_F` with the sign chosen so that the entry of largest magnitude is positive (a canonical
/// representative of a projective 3×3 matrix). `None` for a zero or non-finite matrix.
pub fn normalize_projective(a: &Mat3) -> Option<Mat3> {
    let n = norm(a);
    if !n.is_finite() || n == 0.0 {
        return None;
    }
    let mut big = 0.0f64;
    for v in a.iter().flatten() {
        if v.abs() > big.abs() {
            big = *v;
        }
    }
    Some(scale(a, big.signum() / n))
}

/// The 3×3 matrix of the first 9 entries of `v`, row-major (panics when `v` is shorter).
pub fn from_row_major(v: &[f64]) -> Mat3 {
    [[v[0], v[1], v[2]], [v[3], v[4], v[5]], [v[6], v[7], v[8]]]
}

/// Cross product `a × b`.
pub fn cross(a: &[f64; 3], b: &[f64; 3]) -> [f64; 3] {
    [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
}

/// Dot product `a · b`.
pub fn dot(a: &[f64; 3], b: &[f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

/// The singular values and V of [`svd_impl`], without copying out U (the least-squares fits need
/// only the right singular vectors).
pub(crate) fn svd_right<R: AsRef<[f64]>>(rows: &[R], c: usize) -> Result<(Vec<f64>, Vec<Vec<f64>>)> {
    let (_, s, v) = svd_impl(rows, c, false)?;
    Ok((s, v))
}

/// Thin SVD of an `n × c` row-major matrix (`rows.len() == n`, each row of length `c`).
/// Returns `(U (max(n,c)×c), singular values (c, non-increasing), V (c×c))` as row-major vectors
/// of rows, U empty unless `want_u`. Fewer rows than columns are padded with zero rows (this does
/// not change V's null space). Thin: the left singular vectors of the zero singular values beyond
/// `c` are not computed (for the tall systems of the DLT fits, `n = 2 × correspondences`, the full
/// `n × n` U would dominate the cost).
fn svd_impl<R: AsRef<[f64]>>(rows: &[R], c: usize, want_u: bool) -> Result<(Vec<Vec<f64>>, Vec<f64>, Vec<Vec<f64>>)> {
    let n = rows.len().max(c);
    let m = faer::Mat::<f64>::from_fn(n, c, |i, j| if i < rows.len() { rows[i].as_ref()[j] } else { 0.0 });
    if !m.col_iter().all(|col| col.iter().all(|v| v.is_finite())) {
        return Err(Error::invalid("matrix", "non-finite entry in an SVD input"));
    }
    let svd = m.thin_svd().map_err(|_| Error::invalid("matrix", "SVD did not converge"))?;
    let u = svd.U();
    let v = svd.V();
    let s = svd.S().column_vector();
    let uu = if want_u { (0..n).map(|i| (0..c).map(|j| u[(i, j)]).collect()).collect() } else { Vec::new() };
    let vv = (0..c).map(|i| (0..c).map(|j| v[(i, j)]).collect()).collect();
    let ss = (0..c.min(n)).map(|i| s[i]).collect();
    Ok((uu, ss, vv))
}

/// The `k` right singular vectors of the smallest singular values of an `n × c` matrix, ordered
/// from the smallest singular value's vector (index 0) upwards. Each has length `c` and unit norm.
pub(crate) fn null_space<R: AsRef<[f64]>>(rows: &[R], c: usize, k: usize) -> Result<Vec<Vec<f64>>> {
    let (_, v) = svd_right(rows, c)?;
    Ok((0..k).map(|i| (0..c).map(|r| v[r][c - 1 - i]).collect()).collect())
}

/// SVD of a 3×3 matrix: `a = U diag(s) Vᵀ`, `s` non-increasing.
pub(crate) fn svd3(a: &Mat3) -> Result<(Mat3, [f64; 3], Mat3)> {
    let rows: Vec<Vec<f64>> = a.iter().map(|r| r.to_vec()).collect();
    let (u, s, v) = svd_impl(&rows, 3, true)?;
    let to =
        |m: &Vec<Vec<f64>>| [[m[0][0], m[0][1], m[0][2]], [m[1][0], m[1][1], m[1][2]], [m[2][0], m[2][1], m[2][2]]];
    Ok((to(&u), [s[0], s[1], s[2]], to(&v)))
}

/// Solves the square system `a x = b` (`a` row-major `n × n`, `b` with `m` right-hand sides as
/// `n × m` row-major) by Gaussian elimination with partial pivoting. `None` when a pivot is below
/// `1e-14 · max|a|` (numerically singular).
pub(crate) fn solve(mut a: Vec<Vec<f64>>, mut b: Vec<Vec<f64>>) -> Option<Vec<Vec<f64>>> {
    let n = a.len();
    let amax = a.iter().flatten().fold(0.0f64, |m, v| m.max(v.abs()));
    if !(amax.is_finite() && amax > 0.0) {
        return None;
    }
    for col in 0..n {
        let p = (col..n).max_by(|&i, &j| a[i][col].abs().total_cmp(&a[j][col].abs()))?;
        if a[p][col].abs() <= 1e-14 * amax {
            return None;
        }
        a.swap(col, p);
        b.swap(col, p);
        for r in 0..n {
            if r == col {
                continue;
            }
            let f = a[r][col] / a[col][col];
            if f == 0.0 {
                continue;
            }
            for k in col..n {
                a[r][k] -= f * a[col][k];
            }
            for k in 0..b[r].len() {
                b[r][k] -= f * b[col][k];
            }
        }
    }
    for r in 0..n {
        let d = a[r][r];
        b[r].iter_mut().for_each(|v| *v /= d);
    }
    b.iter().flatten().all(|v| v.is_finite()).then_some(b)
}

/// Eigen-decomposition of a symmetric `N × N` matrix by cyclic Jacobi rotations (allocation-free;
/// for the small fixed-size normal matrices of the least-squares fits, where a general SVD's setup
/// costs more than the arithmetic). Returns the eigenvalues in increasing order and the matrix whose
/// column `k` is the unit eigenvector of eigenvalue `k`. Sweeps stop when the off-diagonal part is
/// below `1e-15` of the Frobenius norm (at most 30 sweeps; cyclic Jacobi converges quadratically).
pub(crate) fn sym_eigen<const N: usize>(a: &[[f64; N]; N]) -> ([f64; N], [[f64; N]; N]) {
    let mut a = *a;
    let mut v = [[0.0f64; N]; N];
    for (i, row) in v.iter_mut().enumerate() {
        row[i] = 1.0;
    }
    let total: f64 = a.iter().flatten().map(|x| x * x).sum();
    for _ in 0..30 {
        let off: f64 = (0..N)
            .flat_map(|p| (0..N).filter(move |&q| q != p).map(move |q| (p, q)))
            .map(|(p, q)| a[p][q] * a[p][q])
            .sum();
        if !(off > 1e-30 * total) {
            break;
        }
        for p in 0..N {
            for q in p + 1..N {
                let apq = a[p][q];
                if apq == 0.0 {
                    continue;
                }
                // The rotation that zeroes a[p][q]: tan θ = t, the smaller root of
                // t² + 2ζt − 1 = 0 with ζ = (a_qq − a_pp) / (2 a_pq).
                let zeta = (a[q][q] - a[p][p]) / (2.0 * apq);
                let t = zeta.signum() / (zeta.abs() + (1.0 + zeta * zeta).sqrt());
                let t = if zeta == 0.0 { 1.0 } else { t };
                let c = 1.0 / (1.0 + t * t).sqrt();
                let s = t * c;
                for k in 0..N {
                    let (akp, akq) = (a[k][p], a[k][q]);
                    a[k][p] = c * akp - s * akq;
                    a[k][q] = s * akp + c * akq;
                }
                for k in 0..N {
                    let (apk, aqk) = (a[p][k], a[q][k]);
                    a[p][k] = c * apk - s * aqk;
                    a[q][k] = s * apk + c * aqk;
                }
                for row in v.iter_mut() {
                    let (vkp, vkq) = (row[p], row[q]);
                    row[p] = c * vkp - s * vkq;
                    row[q] = s * vkp + c * vkq;
                }
            }
        }
    }
    let mut order: [usize; N] = std::array::from_fn(|i| i);
    order.sort_by(|&i, &j| a[i][i].total_cmp(&a[j][j]));
    let vals = order.map(|i| a[i][i]);
    let mut vecs = [[0.0f64; N]; N];
    for (k, &i) in order.iter().enumerate() {
        for r in 0..N {
            vecs[r][k] = v[r][i];
        }
    }
    (vals, vecs)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::rng::SplitMix64;
    use proptest::prelude::*;

    proptest! {
        #![proptest_config(ProptestConfig { cases: 256, ..ProptestConfig::default() })]

        /// Cyclic Jacobi on a random symmetric 9×9 matrix: `A v_k = λ_k v_k` to 1e-12 (relative to ‖A‖),
        /// orthonormal eigenvectors, eigenvalues increasing and summing to the trace.
        #[test]
        fn symmetric_eigen_decomposes(seed in any::<u64>()) {
            let mut rng = SplitMix64(seed);
            let mut a = [[0.0f64; 9]; 9];
            for p in 0..9 {
                for q in p..9 {
                    a[p][q] = rng.range(-1.0, 1.0);
                    a[q][p] = a[p][q];
                }
            }
            let (vals, vecs) = sym_eigen(&a);
            let norm = a.iter().flatten().map(|v| v * v).sum::<f64>().sqrt();
            for k in 0..9 {
                for r in 0..9 {
                    let av: f64 = (0..9).map(|c| a[r][c] * vecs[c][k]).sum();
                    prop_assert!((av - vals[k] * vecs[r][k]).abs() < 1e-12 * norm);
                }
                for l in 0..9 {
                    let d: f64 = (0..9).map(|r| vecs[r][k] * vecs[r][l]).sum();
                    let expect = if k == l { 1.0 } else { 0.0 };
                    prop_assert!((d - expect).abs() < 1e-12);
                }
                if k > 0 {
                    prop_assert!(vals[k] >= vals[k - 1]);
                }
            }
            let trace: f64 = (0..9).map(|i| a[i][i]).sum();
            prop_assert!((vals.iter().sum::<f64>() - trace).abs() < 1e-12 * norm);
        }
    }
}
