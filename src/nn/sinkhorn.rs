//! Optimal transport with dustbins (models/superglue/superglue.py `get_matching_probs` and
//! models/superglue/optimal_transport.py `log_otp_solver`).
//!
//! For scores `S (M, N)` the augmented matrix `Z ((M+1), (N+1))` has `S` in its inner block and the
//! learned `dustbin_score` in its last row and column, divided by `reg`. With
//! `norm = −log(M + N)`, the log marginals are `log_a = norm` (M + 1 entries) except
//! `log_a[M] = norm + log N`, and `log_b = norm` (N + 1 entries) except `log_b[N] = norm + log M`.
//! Starting from `u = 0, v = 0`, each of `iters` iterations does
//!
//! ```text
//! u_i = log_a_i − logsumexp_j(Z_ij + v_j)
//! v_j = log_b_j − logsumexp_i(Z_ij + u_i)
//! ```
//!
//! and the result is `log_assignment_ij = Z_ij + u_i + v_j − norm`.
//!
//! `logsumexp` follows PyTorch: the maximum is subtracted before exponentiating, except that an
//! infinite maximum is replaced by 0. With `M = 0` or `N = 0` the same formulas are evaluated with
//! `log 0 = −∞`; with `M = N = 0` the result is defined as `[[0]]`.

use ndarray::{Array2, ArrayView2};

use crate::parallel::{for_each_unit, SharedMut};
use crate::real::{with_scratch, Real};

/// Rows per work unit of the row update, columns per work unit of the column update. A column
/// unit reads its `rows × COL_CHUNK` strip twice (maximum, then sum), so the strip is sized to stay
/// in L2 (512 KiB at 2048 rows); columns are independent, so the size does not change results.
const ROW_CHUNK: usize = 32;
const COL_CHUNK: usize = 64;

/// `(M+1, N+1)` log assignment of `scores (M, N)` (see the module docs).
pub fn log_optimal_transport<T: Real>(scores: ArrayView2<'_, T>, dustbin: T, iters: usize, reg: T) -> Array2<T> {
    let (m, n) = scores.dim();
    if m == 0 && n == 0 {
        return Array2::zeros((1, 1));
    }
    let (rows, cols) = (m + 1, n + 1);
    let mut z = Array2::<T>::from_elem((rows, cols), dustbin);
    z.slice_mut(ndarray::s![..m, ..n]).assign(&scores);
    z.mapv_inplace(|x| x / reg);

    let norm = -T::of((m + n) as f64).ln();
    let mut log_a = vec![norm; rows];
    let mut log_b = vec![norm; cols];
    log_a[m] += T::of((n as f64).ln());
    log_b[n] += T::of((m as f64).ln());

    let mut u = vec![T::zero(); rows];
    let mut v = vec![T::zero(); cols];
    for _ in 0..iters {
        update_rows(&z, &v, &log_a, &mut u);
        update_cols(&z, &u, &log_b, &mut v);
    }
    let mut out = z;
    for (i, mut row) in out.rows_mut().into_iter().enumerate() {
        for (j, x) in row.iter_mut().enumerate() {
            *x = ((*x + u[i]) + v[j]) - norm;
        }
    }
    out
}

/// `u_i = log_a_i − logsumexp_j(Z_ij + v_j)`.
fn update_rows<T: Real>(z: &Array2<T>, v: &[T], log_a: &[T], u: &mut [T]) {
    let (rows, cols) = z.dim();
    let up = SharedMut(u.as_mut_ptr());
    let zs = z.as_slice().expect("standard layout");
    for_each_unit(rows.div_ceil(ROW_CHUNK), |unit| {
        with_scratch::<T, _>(cols, |buf| {
            for i in unit * ROW_CHUNK..rows.min((unit + 1) * ROW_CHUNK) {
                let lse = T::logsumexp_plus(&zs[i * cols..(i + 1) * cols], v, buf);
                // SAFETY: unit writes only u[i] for its own rows.
                unsafe { *up.at(i) = log_a[i] - lse };
            }
        })
    });
}

/// `v_j = log_b_j − logsumexp_i(Z_ij + u_i)`.
fn update_cols<T: Real>(z: &Array2<T>, u: &[T], log_b: &[T], v: &mut [T]) {
    let (_, cols) = z.dim();
    let vp = SharedMut(v.as_mut_ptr());
    let zs = z.as_slice().expect("standard layout");
    for_each_unit(cols.div_ceil(COL_CHUNK), |unit| {
        let c0 = unit * COL_CHUNK;
        let w = COL_CHUNK.min(cols - c0);
        let mut lse = [T::zero(); COL_CHUNK];
        T::logsumexp_cols_plus(zs, cols, c0, u, &mut lse[..w]);
        for j in 0..w {
            // SAFETY: unit writes only v[c0 .. c0 + w].
            unsafe { *vp.at(c0 + j) = log_b[c0 + j] - lse[j] };
        }
    });
}
