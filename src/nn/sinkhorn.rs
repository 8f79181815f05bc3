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
//!
//! # How it is evaluated
//! [`log_optimal_transport`] computes the iterations above in the *scaling* domain, which is the
//! same arithmetic rearranged: with `r_i = max_j Z_ij` and the kernel `K_ij = exp(Z_ij − r_i)`
//! (exponentiated once), a row's log-sum-exp is
//!
//! ```text
//! logsumexp_j(Z_ij + v_j) = r_i + w + ln Σ_j K_ij · exp(v_j − w),        w = max_j v_j
//! logsumexp_i(Z_ij + u_i) = w' + ln Σ_i K_ij · exp(u_i + r_i − w'),      w' = max_i (u_i + r_i)
//! ```
//!
//! so an iteration is one pass over `K` (a dot product per row for `u`, then each row's share of
//! the column sums while the row is still in cache) and `M + N` exponentials, instead of two passes
//! and `2 (M+1)(N+1)` exponentials. The column sums are accumulated per unit of 32 rows
//! with the unit's own shift `w_unit = max (u_i + r_i)` over its rows, then combined in unit order
//! with the factors `exp(w_unit − w')`, so the order of every sum is fixed by the sizes alone (not
//! by the thread count).
//!
//! Every factor is at most 1, so nothing overflows; a sum can only lose accuracy by underflow. A
//! row or column whose sum is below `2^−60` (or not finite) is recomputed with the log-domain
//! log-sum-exp above. Otherwise each term lost to underflow is below `e^−87`, so all of them
//! together (at most `M + N + 2` terms) are below 2·10^−16 of the sum. [`log_optimal_transport_log_domain`]
//! is the log-domain formulation itself, operation for operation (PyTorch's); the two agree to
//! rounding (the tests compare them; `cargo bench --bench sinkhorn` times them side by side).

use ndarray::{Array2, ArrayView2};

use crate::core::parallel::{for_each_unit, SharedMut};
use crate::core::real::{finite_or_zero, with_scratch, Real};

/// Rows per work unit of the row updates, columns per work unit of the column updates. In the log
/// domain a column unit reads its `rows × COL_CHUNK` strip twice (maximum, then sum), so the strip
/// is sized to stay in L2 (512 KiB at 2048 rows). Both are fixed, so results do not depend on the
/// thread count.
const ROW_CHUNK: usize = 32;
const COL_CHUNK: usize = 64;

/// A scaling-domain sum below this (2^−60) is recomputed in the log domain (see the module docs).
const TINY: f64 = 8.673_617_379_884_035e-19;

/// `(M+1, N+1)` log assignment of `scores (M, N)` (see the module docs), evaluated in the scaling
/// domain with a log-domain fallback per row and column.
pub fn log_optimal_transport<T: Real>(scores: ArrayView2<'_, T>, dustbin: T, iters: usize, reg: T) -> Array2<T> {
    scaling_domain(scores, dustbin, iters, reg).0
}

/// [`log_optimal_transport`] and the number of row and column updates that fell back to the log
/// domain.
fn scaling_domain<T: Real>(scores: ArrayView2<'_, T>, dustbin: T, iters: usize, reg: T) -> (Array2<T>, usize) {
    let (m, n) = scores.dim();
    if m == 0 || n == 0 {
        return (log_optimal_transport_log_domain(scores, dustbin, iters, reg), 0);
    }
    let fallbacks = std::sync::atomic::AtomicUsize::new(0);
    let fell_back = || {
        fallbacks.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    };
    let (rows, cols) = (m + 1, n + 1);
    let (log_a, log_b, norm) = log_marginals::<T>(m, n);
    let tiny = T::of(TINY);
    let border = dustbin / reg;
    let z_at = |i: usize, j: usize| if i < m && j < n { scores[[i, j]] / reg } else { border };
    // Row i of Z, written into `dst` (cols elements).
    let z_row = |i: usize, dst: &mut [T]| {
        if i < m {
            for (d, &s) in dst[..n].iter_mut().zip(scores.row(i).iter()) {
                *d = s / reg;
            }
            dst[n] = border;
        } else {
            dst.fill(border);
        }
    };

    // K_ij = exp(Z_ij − r_i), r_i = max_j Z_ij (0 if infinite, as logsumexp treats its maximum).
    let mut kernel = Array2::<T>::zeros((rows, cols));
    let mut r = vec![T::zero(); rows];
    {
        let kp = SharedMut(kernel.as_mut_ptr());
        let rp = SharedMut(r.as_mut_ptr());
        for_each_unit(rows.div_ceil(ROW_CHUNK), |unit| {
            for i in unit * ROW_CHUNK..rows.min((unit + 1) * ROW_CHUNK) {
                // SAFETY: the unit writes only its own rows of `kernel` and entries of `r`.
                let row = unsafe { std::slice::from_raw_parts_mut(kp.at(i * cols), cols) };
                z_row(i, row);
                let ri = finite_or_zero(T::max_of(row));
                T::exp_shifted_sum(row, ri);
                unsafe { *rp.at(i) = ri };
            }
        });
    }
    let ks = kernel.as_slice().expect("standard layout");

    // One pass over K per iteration: a unit of ROW_CHUNK rows computes their u_i, then adds its
    // rows' share of the column sums, Σ_{i in unit} K_ij exp(u_i + r_i − w_unit), with its own
    // shift w_unit = max (u_i + r_i) over its rows, while those rows are still in cache. The
    // partial sums are then combined in unit order, rescaled to the common shift
    // w' = max w_unit, so the result does not depend on the thread count.
    let units = rows.div_ceil(ROW_CHUNK);
    let mut u = vec![T::zero(); rows];
    let mut v = vec![T::zero(); cols];
    let mut ev = vec![T::zero(); cols];
    let mut partial = vec![T::zero(); units * cols];
    let mut unit_shift = vec![T::zero(); units];
    let mut factors = vec![T::zero(); units];
    for _ in 0..iters {
        // Rows: u_i = log_a_i − (r_i + w + ln Σ_j K_ij exp(v_j − w)).
        let w = finite_or_zero(T::max_of(&v));
        ev.copy_from_slice(&v);
        T::exp_shifted_sum(&mut ev, w);
        let (up, pp, sp) =
            (SharedMut(u.as_mut_ptr()), SharedMut(partial.as_mut_ptr()), SharedMut(unit_shift.as_mut_ptr()));
        let (v_ref, ev_ref) = (&v, &ev);
        for_each_unit(units, |unit| {
            let (lo, hi) = (unit * ROW_CHUNK, rows.min((unit + 1) * ROW_CHUNK));
            let mut shifted = [T::zero(); ROW_CHUNK];
            for i in lo..hi {
                let s = T::dot(&ks[i * cols..(i + 1) * cols], ev_ref);
                let lse = if s >= tiny && s.is_finite() {
                    (s.ln() + w) + r[i]
                } else {
                    fell_back();
                    with_scratch::<T, _>(2 * cols, |buf| {
                        let (zi, work) = buf.split_at_mut(cols);
                        z_row(i, zi);
                        T::logsumexp_plus(zi, v_ref, work)
                    })
                };
                let ui = log_a[i] - lse;
                // SAFETY: the unit writes only u[i] for its own rows.
                unsafe { *up.at(i) = ui };
                shifted[i - lo] = ui + r[i];
            }
            let shift = finite_or_zero(T::max_of(&shifted[..hi - lo]));
            // SAFETY: the unit writes only its own row of `partial` and entry of `unit_shift`.
            let part = unsafe { std::slice::from_raw_parts_mut(pp.at(unit * cols), cols) };
            part.fill(T::zero());
            for i in lo..hi {
                let e = (shifted[i - lo] - shift).exp();
                T::axpy(part, e, &ks[i * cols..(i + 1) * cols]);
            }
            unsafe { *sp.at(unit) = shift };
        });
        // Columns: v_j = log_b_j − (w' + ln Σ_unit partial_unit,j exp(w_unit − w')).
        let w = finite_or_zero(T::max_of(&unit_shift));
        for (f, &s) in factors.iter_mut().zip(&unit_shift) {
            *f = (s - w).exp();
        }
        let vp = SharedMut(v.as_mut_ptr());
        let (u, partial) = (&u, &partial);
        for_each_unit(cols.div_ceil(COL_CHUNK), |unit| {
            let c0 = unit * COL_CHUNK;
            let width = COL_CHUNK.min(cols - c0);
            let mut sum = [T::zero(); COL_CHUNK];
            for (p, &f) in factors.iter().enumerate() {
                T::axpy(&mut sum[..width], f, &partial[p * cols + c0..][..width]);
            }
            for (jj, &s) in sum[..width].iter().enumerate() {
                let j = c0 + jj;
                let lse = if s >= tiny && s.is_finite() {
                    s.ln() + w
                } else {
                    fell_back();
                    column_lse_log_domain(&z_at, j, u)
                };
                // SAFETY: the unit writes only v[c0 .. c0 + width].
                unsafe { *vp.at(j) = log_b[j] - lse };
            }
        });
    }

    // log_assignment_ij = Z_ij + u_i + v_j − norm, over the kernel's storage.
    let mut out = kernel;
    let op = SharedMut(out.as_mut_ptr());
    for_each_unit(rows.div_ceil(ROW_CHUNK), |unit| {
        let (lo, hi) = (unit * ROW_CHUNK, rows.min((unit + 1) * ROW_CHUNK));
        for (i, &ui) in (lo..hi).zip(&u[lo..hi]) {
            // SAFETY: the unit writes only its own rows.
            let row = unsafe { std::slice::from_raw_parts_mut(op.at(i * cols), cols) };
            z_row(i, row);
            for (x, &vj) in row.iter_mut().zip(&v) {
                *x = ((*x + ui) + vj) - norm;
            }
        }
    });
    (out, fallbacks.into_inner())
}

/// `log_a`, `log_b` and `norm` of the module docs.
fn log_marginals<T: Real>(m: usize, n: usize) -> (Vec<T>, Vec<T>, T) {
    let norm = -T::of((m + n) as f64).ln();
    let mut log_a = vec![norm; m + 1];
    let mut log_b = vec![norm; n + 1];
    log_a[m] += T::of((n as f64).ln());
    log_b[n] += T::of((m as f64).ln());
    (log_a, log_b, norm)
}

/// `logsumexp_i(Z_ij + u_i)` of column `j` in the log domain (the fallback of the column update);
/// `z_at(i, j)` is `Z_ij`.
fn column_lse_log_domain<T: Real>(z_at: &impl Fn(usize, usize) -> T, j: usize, u: &[T]) -> T {
    let rows = u.len();
    with_scratch::<T, _>(2 * rows, |buf| {
        let (zj, work) = buf.split_at_mut(rows);
        for (i, x) in zj.iter_mut().enumerate() {
            *x = z_at(i, j);
        }
        T::logsumexp_plus(zj, u, work)
    })
}

/// The log-domain evaluation of the module docs, operation for operation as PyTorch's
/// `log_otp_solver`: `(M+1, N+1)` log assignment of `scores (M, N)`.
pub fn log_optimal_transport_log_domain<T: Real>(
    scores: ArrayView2<'_, T>,
    dustbin: T,
    iters: usize,
    reg: T,
) -> Array2<T> {
    let (m, n) = scores.dim();
    if m == 0 && n == 0 {
        return Array2::zeros((1, 1));
    }
    let (rows, cols) = (m + 1, n + 1);
    let mut z = Array2::<T>::from_elem((rows, cols), dustbin);
    z.slice_mut(ndarray::s![..m, ..n]).assign(&scores);
    z.mapv_inplace(|x| x / reg);
    let (log_a, log_b, norm) = log_marginals::<T>(m, n);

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

#[cfg(test)]
mod tests {
    use super::*;
    use ndarray::Array2;

    fn scores(m: usize, n: usize, seed: u64, amp: f64) -> Array2<f64> {
        let mut s = seed;
        Array2::from_shape_fn((m, n), |_| {
            s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            ((s >> 11) as f64 / (1u64 << 53) as f64 - 0.5) * amp
        })
    }

    /// The scaling-domain evaluation equals the log-domain one (f64 to 1e-10, f32 to 2e-4 of the
    /// largest |log assignment|, PyTorch's golden tolerance being 1e-4 absolute at scores of a few
    /// units), including inputs whose spread forces the log-domain fallback.
    #[test]
    fn scaling_domain_equals_log_domain() {
        let mut total_fallbacks = 0;
        for (case, &(m, n, amp, dustbin, reg)) in [
            (1, 1, 2.0, 1.0, 1.0),
            (5, 3, 4.0, -2.0, 1.0),
            (40, 57, 10.0, 2.3, 1.0),
            (130, 70, 30.0, 0.5, 0.7),
            (64, 64, 300.0, 1.0, 1.0),
            (33, 80, 3000.0, -50.0, 1.0),
            (200, 3, 1.0e5, 0.0, 1.0),
        ]
        .iter()
        .enumerate()
        {
            let s = scores(m, n, case as u64 + 1, amp);
            for iters in [0, 1, 20, 100] {
                let want = log_optimal_transport_log_domain(s.view(), dustbin, iters, reg);
                let (got, falls) = scaling_domain(s.view(), dustbin, iters, reg);
                total_fallbacks += falls;
                let scale = want.iter().fold(1.0f64, |a, &b| a.max(b.abs()));
                let err = got.iter().zip(&want).map(|(a, b)| (a - b).abs()).fold(0.0, f64::max);
                assert!(err <= 1e-10 * scale, "f64 case {case} iters {iters}: {err} (scale {scale})");

                let s32 = s.mapv(|x| x as f32);
                let want32 = log_optimal_transport_log_domain(s32.view(), dustbin as f32, iters, reg as f32);
                let got32 = log_optimal_transport(s32.view(), dustbin as f32, iters, reg as f32);
                let scale32 = want32.iter().fold(1.0f32, |a, &b| a.max(b.abs()));
                let err32 = got32.iter().zip(&want32).map(|(a, b)| (a - b).abs()).fold(0.0, f32::max);
                assert!(err32 <= 2e-4 * scale32, "f32 case {case} iters {iters}: {err32} (scale {scale32})");
                assert!(got32.iter().all(|x| x.is_finite()), "f32 case {case}: not finite");
            }
        }
        assert!(total_fallbacks > 0, "no case exercised the log-domain fallback");
    }

    /// Non-finite scores give the log-domain result (through the fallback), NaN where it is NaN.
    #[test]
    fn non_finite_scores_follow_the_log_domain() {
        let mut s = scores(6, 5, 9, 4.0);
        s[[2, 3]] = f64::INFINITY;
        s[[4, 1]] = f64::NEG_INFINITY;
        let want = log_optimal_transport_log_domain(s.view(), 1.0, 20, 1.0);
        let got = log_optimal_transport(s.view(), 1.0, 20, 1.0);
        for (a, b) in got.iter().zip(&want) {
            assert!(a.to_bits() == b.to_bits() || (a.is_nan() && b.is_nan()) || (a - b).abs() <= 1e-10, "{a} vs {b}");
        }
    }
}
