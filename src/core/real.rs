//! The scalar types the matcher runs in (`f32`, `f64`) and their hot kernels: matrix products, dot
//! products, the exponential and the log-sum-exps of optimal transport.
//!
//! `f32` is what PyTorch computes in; `f64` runs the identical sequence of operations so that an
//! auditor can measure the f32 rounding error of every output.
//!
//! # The f32 exponential and the instruction set
//! The f32 exponential is a polynomial (Cody–Waite range reduction, degree-6 minimax polynomial on
//! `[-ln2/2, ln2/2]`, within 3 ulp of libm's `expf` in either form below; a unit test checks both)
//! written so that LLVM vectorises it. It is evaluated in two forms:
//! - [`exp_f32`] uses separate multiplies and adds (Rust never contracts them into FMAs), so it
//!   gives the same bits on every CPU and at every level of `crate::core::simd`; the SIFT sample
//!   loops use it.
//! - The f32 [`Real::exp_shifted_sum`], [`Real::logsumexp_plus`] and [`Real::logsumexp_cols_plus`]
//!   (the generic softmax-attention path and Sinkhorn) turn each of its multiply-adds into one
//!   fused multiply-add where the SIMD level has FMA (`Avx2Fma`, `Avx512`), and keep the separate
//!   operations elsewhere (`Baseline` or `Avx2` without FMA, so also under `OPENGLUE_SIMD=baseline`,
//!   and on every other architecture and WASM). The fused form is faster and rounds once instead of
//!   twice, so the two forms differ in the last bits and f32 results built on these functions depend
//!   on the level. The AVX2+FMA and AVX-512 builds run the same fused operations over the same 16
//!   fixed lanes and agree bit for bit. At any one level the overrides give the same bits as the
//!   trait's reference sequences.
//!
//! The other f32 kernels do not depend on the level: [`Real::max_of`] only compares and selects,
//! and [`Real::dot`] and [`Real::axpy`] are multiversioned loops without FMAs, summed over 16 partial
//! sums in a fixed order. [`Real::gemm`] is `matrixmultiply`'s, which picks its own kernels (FMA
//! where the CPU has it) from its own CPU detection, not from the SIMD level or `OPENGLUE_SIMD`.
//! The f64 kernels (`f64::exp`, plain loops) are compiled once for the baseline, so f64 results do
//! not depend on the level at all.

use std::fmt::{Debug, Display};

use num_traits::Float;

use crate::core::simd::{self, Level};

/// A floating-point type the matcher can run in.
pub trait Real:
    Float + Debug + Display + Default + Send + Sync + 'static + std::iter::Sum + std::ops::AddAssign
{
    /// `"f32"` or `"f64"`.
    const NAME: &'static str;

    /// Converts from `f64` with rounding to nearest.
    fn of(v: f64) -> Self;

    /// `C ← α·A·B + β·C` for an `m×k` matrix `A`, a `k×n` matrix `B` and an `m×n` matrix `C`, each
    /// given by a pointer to element (0, 0) and its row and column strides (in elements).
    /// With `β = 0`, `C` is overwritten without being read (NaN in `C` does not propagate).
    ///
    /// # Safety
    /// Every element addressed through the pointers and strides must be inside its allocation, and
    /// `C` must not overlap `A` or `B`.
    #[allow(clippy::too_many_arguments)]
    unsafe fn gemm(
        m: usize,
        k: usize,
        n: usize,
        alpha: Self,
        a: *const Self,
        rsa: isize,
        csa: isize,
        b: *const Self,
        rsb: isize,
        csb: isize,
        beta: Self,
        c: *mut Self,
        rsc: isize,
        csc: isize,
    );

    /// Largest element (NaN ignored); `-inf` for an empty slice.
    fn max_of(x: &[Self]) -> Self;

    /// `x[i] ← exp(x[i] - shift)` for all `i`; returns `Σ x[i]` (summed in a fixed order).
    fn exp_shifted_sum(x: &mut [Self], shift: Self) -> Self;

    /// `logsumexp_j(z[j] + v[j])` with PyTorch's treatment of the maximum (an infinite maximum is
    /// replaced by 0 before it is subtracted), `buf` being `z.len()` elements of work space.
    ///
    /// The default is the reference sequence: `t = z + v` into `buf`, [`Real::max_of`],
    /// [`Real::exp_shifted_sum`], `ln(sum) + max`. Overrides must give bit-identical results.
    fn logsumexp_plus(z: &[Self], v: &[Self], buf: &mut [Self]) -> Self {
        for ((b, &x), &y) in buf.iter_mut().zip(z).zip(v) {
            *b = x + y;
        }
        let mx = finite_or_zero(Self::max_of(buf));
        Self::exp_shifted_sum(buf, mx).ln() + mx
    }

    /// Column-wise `out[j] = logsumexp_i(z[i][c0 + j] + u[i])` for `j < out.len()`, PyTorch's
    /// maximum as in [`Real::logsumexp_plus`]; `z` is row-major with `cols` columns and `u.len()`
    /// rows.
    ///
    /// The default is the reference sequence: per column the maximum of `z + u` over the rows, then
    /// the sum over the rows, in row order, of `exp((z + u) − max)`, then `ln(sum) + max`.
    /// Overrides must give bit-identical results.
    fn logsumexp_cols_plus(z: &[Self], cols: usize, c0: usize, u: &[Self], out: &mut [Self]) {
        let w = out.len();
        let mut mx = vec![Self::neg_infinity(); w];
        for (i, &ui) in u.iter().enumerate() {
            let zrow = &z[i * cols + c0..i * cols + c0 + w];
            for j in 0..w {
                let t = zrow[j] + ui;
                if t > mx[j] {
                    mx[j] = t;
                }
            }
        }
        mx.iter_mut().for_each(|x| *x = finite_or_zero(*x));
        let mut sum = vec![Self::zero(); w];
        let mut buf = vec![Self::zero(); w];
        for (i, &ui) in u.iter().enumerate() {
            let zrow = &z[i * cols + c0..i * cols + c0 + w];
            for j in 0..w {
                buf[j] = (zrow[j] + ui) - mx[j];
            }
            Self::exp_shifted_sum(&mut buf, Self::zero());
            for j in 0..w {
                sum[j] += buf[j];
            }
        }
        for j in 0..w {
            out[j] = sum[j].ln() + mx[j];
        }
    }

    /// `Σ_k a[k]·b[k]` over the common length, in a fixed order (16 partial sums, combined
    /// pairwise) without fused multiply-adds, so every instruction set gives the same bits.
    fn dot(a: &[Self], b: &[Self]) -> Self {
        dot_lanes(a, b)
    }

    /// `y[k] += alpha·x[k]` over the common length (a multiply, then an add).
    fn axpy(y: &mut [Self], alpha: Self, x: &[Self]) {
        axpy_plain(y, alpha, x)
    }

    /// This thread's reusable scratch buffer (see [`with_scratch`]).
    fn scratch() -> &'static std::thread::LocalKey<std::cell::RefCell<Vec<Self>>>;
}

/// PyTorch's treatment of the maximum in `logsumexp`: an infinite maximum is replaced by 0.
#[inline]
pub fn finite_or_zero<T: Float>(mx: T) -> T {
    if mx.is_infinite() {
        T::zero()
    } else {
        mx
    }
}

thread_local! {
    static SCRATCH_F32: std::cell::RefCell<Vec<f32>> = const { std::cell::RefCell::new(Vec::new()) };
    static SCRATCH_F64: std::cell::RefCell<Vec<f64>> = const { std::cell::RefCell::new(Vec::new()) };
}

/// Runs `f` on a scratch slice of `len` elements owned by this thread and reused across calls, so
/// that hot loops neither allocate nor clear their work space. The contents on entry are
/// unspecified (whatever the previous user left); `f` must write before it reads. Nested calls on
/// one thread get a fresh allocation instead of the shared buffer.
pub fn with_scratch<T: Real, R>(len: usize, f: impl FnOnce(&mut [T]) -> R) -> R {
    T::scratch().with(|cell| match cell.try_borrow_mut() {
        Ok(mut buf) => {
            if buf.len() < len {
                buf.resize(len, T::zero());
            }
            f(&mut buf[..len])
        }
        Err(_) => f(&mut vec![T::zero(); len]),
    })
}

impl Real for f32 {
    const NAME: &'static str = "f32";
    fn scratch() -> &'static std::thread::LocalKey<std::cell::RefCell<Vec<f32>>> {
        &SCRATCH_F32
    }
    #[inline]
    fn of(v: f64) -> Self {
        v as f32
    }
    #[inline]
    unsafe fn gemm(
        m: usize,
        k: usize,
        n: usize,
        alpha: f32,
        a: *const f32,
        rsa: isize,
        csa: isize,
        b: *const f32,
        rsb: isize,
        csb: isize,
        beta: f32,
        c: *mut f32,
        rsc: isize,
        csc: isize,
    ) {
        if m == 0 || n == 0 {
            return;
        }
        matrixmultiply::sgemm(m, k, n, alpha, a, rsa, csa, b, rsb, csb, beta, c, rsc, csc)
    }
    fn max_of(x: &[f32]) -> f32 {
        dispatch_f32(|| max_generic(x), || unsafe { max_avx2(x) }, || unsafe { max_avx512(x) })
    }
    fn exp_shifted_sum(x: &mut [f32], shift: f32) -> f32 {
        let p = x.as_mut_ptr();
        let len = x.len();
        // SAFETY: the three closures are alternatives; exactly one runs and it is the only user of x.
        dispatch_f32(
            || exp_sum_generic(unsafe { std::slice::from_raw_parts_mut(p, len) }, shift),
            || unsafe { exp_sum_avx2(std::slice::from_raw_parts_mut(p, len), shift) },
            || unsafe { exp_sum_avx512(std::slice::from_raw_parts_mut(p, len), shift) },
        )
    }
    fn dot(a: &[f32], b: &[f32]) -> f32 {
        let mut out = 0.0;
        dot_f32(a, b, &mut out);
        out
    }
    fn axpy(y: &mut [f32], alpha: f32, x: &[f32]) {
        axpy_f32(y, alpha, x)
    }
    fn logsumexp_plus(z: &[f32], v: &[f32], _buf: &mut [f32]) -> f32 {
        assert_eq!(z.len(), v.len());
        dispatch_f32(
            || lse_plus_impl::<false>(z, v),
            || unsafe { lse_plus_avx2(z, v) },
            || unsafe { lse_plus_avx512(z, v) },
        )
    }
    fn logsumexp_cols_plus(z: &[f32], cols: usize, c0: usize, u: &[f32], out: &mut [f32]) {
        assert!(c0 + out.len() <= cols && z.len() >= u.len() * cols);
        let p = out.as_mut_ptr();
        let len = out.len();
        // SAFETY: the three closures are alternatives; exactly one runs and it is the only user of out.
        dispatch_f32(
            || lse_cols_impl::<false>(z, cols, c0, u, unsafe { std::slice::from_raw_parts_mut(p, len) }),
            || unsafe { lse_cols_avx2(z, cols, c0, u, std::slice::from_raw_parts_mut(p, len)) },
            || unsafe { lse_cols_avx512(z, cols, c0, u, std::slice::from_raw_parts_mut(p, len)) },
        )
    }
}

impl Real for f64 {
    const NAME: &'static str = "f64";
    fn scratch() -> &'static std::thread::LocalKey<std::cell::RefCell<Vec<f64>>> {
        &SCRATCH_F64
    }
    #[inline]
    fn of(v: f64) -> Self {
        v
    }
    #[inline]
    unsafe fn gemm(
        m: usize,
        k: usize,
        n: usize,
        alpha: f64,
        a: *const f64,
        rsa: isize,
        csa: isize,
        b: *const f64,
        rsb: isize,
        csb: isize,
        beta: f64,
        c: *mut f64,
        rsc: isize,
        csc: isize,
    ) {
        if m == 0 || n == 0 {
            return;
        }
        matrixmultiply::dgemm(m, k, n, alpha, a, rsa, csa, b, rsb, csb, beta, c, rsc, csc)
    }
    fn max_of(x: &[f64]) -> f64 {
        let mut m = f64::NEG_INFINITY;
        for &v in x {
            if v > m {
                m = v;
            }
        }
        m
    }
    fn exp_shifted_sum(x: &mut [f64], shift: f64) -> f64 {
        let mut acc = [0.0f64; LANES];
        let mut chunks = x.chunks_exact_mut(LANES);
        for ch in &mut chunks {
            for (l, v) in ch.iter_mut().enumerate() {
                *v = (*v - shift).exp();
                acc[l] += *v;
            }
        }
        for (l, v) in chunks.into_remainder().iter_mut().enumerate() {
            *v = (*v - shift).exp();
            acc[l] += *v;
        }
        reduce_lanes(&acc)
    }
}

/// Number of independent accumulators in reductions. Fixed (not the SIMD width) so that every
/// code path sums in the same order.
const LANES: usize = 16;

#[inline(always)]
fn dot_lanes<T: Real>(a: &[T], b: &[T]) -> T {
    let n = a.len().min(b.len());
    let (a, b) = (&a[..n], &b[..n]);
    let mut acc = [T::zero(); LANES];
    let mut ca = a.chunks_exact(LANES);
    let mut cb = b.chunks_exact(LANES);
    for (x, y) in (&mut ca).zip(&mut cb) {
        for l in 0..LANES {
            acc[l] += x[l] * y[l];
        }
    }
    for (l, (&x, &y)) in ca.remainder().iter().zip(cb.remainder()).enumerate() {
        acc[l] += x * y;
    }
    reduce_lanes(&acc)
}

#[inline(always)]
fn axpy_plain<T: Real>(y: &mut [T], alpha: T, x: &[T]) {
    for (y, &x) in y.iter_mut().zip(x) {
        *y += alpha * x;
    }
}

simd::multiversion! {
    fn dot_f32(a: &[f32], b: &[f32], out: &mut f32) {
        *out = dot_lanes(a, b);
    }
}

simd::multiversion! {
    fn axpy_f32(y: &mut [f32], alpha: f32, x: &[f32]) {
        axpy_plain(y, alpha, x);
    }
}

#[inline(always)]
fn reduce_lanes<T: Real>(acc: &[T; LANES]) -> T {
    // Pairwise tree over the 16 partial sums, in a fixed order.
    let mut s = *acc;
    let mut w = LANES;
    while w > 1 {
        w /= 2;
        for i in 0..w {
            s[i] += s[i + w];
        }
    }
    s[0]
}

/// Runs the build of an f32 primitive that [`simd::level`] allows. The `avx2` and `avx512` builds
/// are `#[target_feature]` functions that may use fused multiply-adds, so they run only at the
/// levels that include FMA as well as their vector width.
#[inline(always)]
fn dispatch_f32<R>(generic: impl FnOnce() -> R, avx2: impl FnOnce() -> R, avx512: impl FnOnce() -> R) -> R {
    match simd::level() {
        Level::Avx512 => avx512(),
        Level::Avx2Fma => avx2(),
        Level::Avx2 | Level::Baseline => generic(),
    }
}

/// `exp(x)` in f32 for all finite and infinite `x`, vectorisable; NaN maps to NaN.
#[inline(always)]
pub fn exp_f32(x: f32) -> f32 {
    exp_f32_impl::<false>(x)
}

/// `a·b + c`, fused (one rounding) when `FUSED`.
#[inline(always)]
fn madd<const FUSED: bool>(a: f32, b: f32, c: f32) -> f32 {
    if FUSED {
        a.mul_add(b, c)
    } else {
        a * b + c
    }
}

/// The exponential with plain (`FUSED = false`) or fused multiply-adds; the fused form is used
/// only in code compiled with the `fma` target feature, where `mul_add` is one instruction.
#[inline(always)]
fn exp_f32_impl<const FUSED: bool>(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    // ln 2 split so that n·LN2_HI is exact for |n| < 2^9.
    const LN2_HI: f32 = 0.693_359_4;
    const LN2_LO: f32 = -2.121_944_4e-4;
    // Adding 1.5·2^23 rounds to the nearest integer (ties to even) in the low mantissa bits.
    const ROUND: f32 = 12_582_912.0;
    let xc = x.clamp(-88.0, 88.8);
    let t = madd::<FUSED>(xc, LOG2E, ROUND);
    let n = t - ROUND;
    let r = madd::<FUSED>(-n, LN2_LO, madd::<FUSED>(-n, LN2_HI, xc));
    let mut p = 1.987_569_1e-4f32;
    p = madd::<FUSED>(p, r, 1.398_199_9e-3);
    p = madd::<FUSED>(p, r, 8.333_452e-3);
    p = madd::<FUSED>(p, r, 4.166_579_6e-2);
    p = madd::<FUSED>(p, r, 1.666_666_5e-1);
    p = madd::<FUSED>(p, r, 0.5);
    let y = madd::<FUSED>(p * r, r, r) + 1.0;
    // 2^n as two factors, so that n = 128 (x close to the overflow threshold) stays finite.
    let ni = t.to_bits() as i32 - ROUND.to_bits() as i32;
    let n1 = ni >> 1;
    let n2 = ni - n1;
    let s1 = f32::from_bits(((n1 + 127) as u32) << 23);
    let s2 = f32::from_bits(((n2 + 127) as u32) << 23);
    let v = y * s1 * s2;
    // Outside the polynomial's range: flush to 0 below e^-88 (the subnormal tail is below 1e-38)
    // and overflow to +inf above ln(f32::MAX).
    let v = if x < -88.0 { 0.0 } else { v };
    let v = if x > 88.722_84 { f32::INFINITY } else { v };
    if x.is_nan() {
        x
    } else {
        v
    }
}

#[inline(always)]
fn max_generic(x: &[f32]) -> f32 {
    let mut acc = [f32::NEG_INFINITY; LANES];
    let mut chunks = x.chunks_exact(LANES);
    for ch in &mut chunks {
        for l in 0..LANES {
            let v = ch[l];
            acc[l] = if v > acc[l] { v } else { acc[l] };
        }
    }
    for (l, &v) in chunks.remainder().iter().enumerate() {
        acc[l] = if v > acc[l] { v } else { acc[l] };
    }
    let mut m = f32::NEG_INFINITY;
    for v in acc {
        if v > m {
            m = v;
        }
    }
    m
}

#[inline(always)]
fn exp_sum_generic(x: &mut [f32], shift: f32) -> f32 {
    exp_sum_impl::<false>(x, shift)
}

#[inline(always)]
fn exp_sum_impl<const FUSED: bool>(x: &mut [f32], shift: f32) -> f32 {
    let mut acc = [0.0f32; LANES];
    let mut chunks = x.chunks_exact_mut(LANES);
    for ch in &mut chunks {
        for l in 0..LANES {
            let e = exp_f32_impl::<FUSED>(ch[l] - shift);
            ch[l] = e;
            acc[l] += e;
        }
    }
    for (l, v) in chunks.into_remainder().iter_mut().enumerate() {
        let e = exp_f32_impl::<FUSED>(*v - shift);
        *v = e;
        acc[l] += e;
    }
    reduce_lanes(&acc)
}

/// [`Real::logsumexp_plus`] for f32 without the buffer: the same maximum (16 lanes, then in lane
/// order), the same exponentials and the same 16-lane sums as `max_generic` and `exp_sum_impl` on
/// `z + v`, so bit-identical to the reference; the row is read twice from L1 instead of being
/// written out and read twice.
#[inline(always)]
fn lse_plus_impl<const FUSED: bool>(z: &[f32], v: &[f32]) -> f32 {
    let n = z.len().min(v.len());
    let (z, v) = (&z[..n], &v[..n]);
    let full = n / LANES * LANES;
    let mut acc = [f32::NEG_INFINITY; LANES];
    for k in (0..full).step_by(LANES) {
        let a: &[f32; LANES] = z[k..k + LANES].try_into().unwrap();
        let b: &[f32; LANES] = v[k..k + LANES].try_into().unwrap();
        for l in 0..LANES {
            let t = a[l] + b[l];
            acc[l] = if t > acc[l] { t } else { acc[l] };
        }
    }
    for (l, k) in (full..n).enumerate() {
        let t = z[k] + v[k];
        acc[l] = if t > acc[l] { t } else { acc[l] };
    }
    let mut mx = f32::NEG_INFINITY;
    for x in acc {
        if x > mx {
            mx = x;
        }
    }
    let mx = finite_or_zero(mx);
    let mut acc = [0.0f32; LANES];
    for k in (0..full).step_by(LANES) {
        let a: &[f32; LANES] = z[k..k + LANES].try_into().unwrap();
        let b: &[f32; LANES] = v[k..k + LANES].try_into().unwrap();
        for l in 0..LANES {
            acc[l] += exp_f32_impl::<FUSED>((a[l] + b[l]) - mx);
        }
    }
    for (l, k) in (full..n).enumerate() {
        acc[l] += exp_f32_impl::<FUSED>((z[k] + v[k]) - mx);
    }
    reduce_lanes(&acc).ln() + mx
}

/// Columns per call of [`lse_cols_impl`]'s register-blocked loop.
const COL_BLOCK: usize = 64;

/// [`Real::logsumexp_cols_plus`] for f32: the reference operations column by column (so
/// bit-identical), vectorised across the columns. Rows are the outer loop so that each row's
/// `COL_BLOCK` columns are read as one contiguous run (prefetch-friendly), with one independent
/// maximum/sum chain per 16 columns.
#[inline(always)]
fn lse_cols_impl<const FUSED: bool>(z: &[f32], cols: usize, c0: usize, u: &[f32], out: &mut [f32]) {
    for (b, out) in out.chunks_mut(COL_BLOCK).enumerate() {
        let c = c0 + b * COL_BLOCK;
        if out.len() == COL_BLOCK {
            // A compile-time width, so that the maxima and sums stay in registers.
            lse_cols_block::<FUSED, COL_BLOCK>(z, cols, c, u, out);
        } else {
            lse_cols_block::<FUSED, 0>(z, cols, c, u, out);
        }
    }
}

/// One block of at most [`COL_BLOCK`] columns of [`lse_cols_impl`]; `W` is the width when known at
/// compile time, 0 otherwise.
#[inline(always)]
fn lse_cols_block<const FUSED: bool, const W: usize>(z: &[f32], cols: usize, c: usize, u: &[f32], out: &mut [f32]) {
    {
        let w = if W > 0 { W } else { out.len() };
        let full = w / LANES * LANES;
        let mut mx = [f32::NEG_INFINITY; COL_BLOCK];
        for (i, &ui) in u.iter().enumerate() {
            let zr = &z[i * cols + c..][..w];
            for k in (0..full).step_by(LANES) {
                let a: &[f32; LANES] = zr[k..k + LANES].try_into().unwrap();
                let m: &mut [f32; LANES] = (&mut mx[k..k + LANES]).try_into().unwrap();
                for l in 0..LANES {
                    let t = a[l] + ui;
                    m[l] = if t > m[l] { t } else { m[l] };
                }
            }
            for k in full..w {
                let t = zr[k] + ui;
                mx[k] = if t > mx[k] { t } else { mx[k] };
            }
        }
        for x in mx.iter_mut() {
            *x = finite_or_zero(*x);
        }
        let mut sum = [0.0f32; COL_BLOCK];
        for (i, &ui) in u.iter().enumerate() {
            let zr = &z[i * cols + c..][..w];
            for k in (0..full).step_by(LANES) {
                let a: &[f32; LANES] = zr[k..k + LANES].try_into().unwrap();
                let m: &[f32; LANES] = mx[k..k + LANES].try_into().unwrap();
                let s: &mut [f32; LANES] = (&mut sum[k..k + LANES]).try_into().unwrap();
                for l in 0..LANES {
                    s[l] += exp_f32_impl::<FUSED>((a[l] + ui) - m[l]);
                }
            }
            for k in full..w {
                sum[k] += exp_f32_impl::<FUSED>((zr[k] + ui) - mx[k]);
            }
        }
        for k in 0..w {
            out[k] = sum[k].ln() + mx[k];
        }
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn lse_plus_avx2(z: &[f32], v: &[f32]) -> f32 {
    lse_plus_impl::<true>(z, v)
}
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,fma")]
unsafe fn lse_plus_avx512(z: &[f32], v: &[f32]) -> f32 {
    lse_plus_impl::<true>(z, v)
}
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn lse_cols_avx2(z: &[f32], cols: usize, c0: usize, u: &[f32], out: &mut [f32]) {
    lse_cols_impl::<true>(z, cols, c0, u, out)
}
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,fma")]
unsafe fn lse_cols_avx512(z: &[f32], cols: usize, c0: usize, u: &[f32], out: &mut [f32]) {
    lse_cols_impl::<true>(z, cols, c0, u, out)
}
#[cfg(not(target_arch = "x86_64"))]
unsafe fn lse_plus_avx2(z: &[f32], v: &[f32]) -> f32 {
    lse_plus_impl::<false>(z, v)
}
#[cfg(not(target_arch = "x86_64"))]
unsafe fn lse_plus_avx512(z: &[f32], v: &[f32]) -> f32 {
    lse_plus_impl::<false>(z, v)
}
#[cfg(not(target_arch = "x86_64"))]
unsafe fn lse_cols_avx2(z: &[f32], cols: usize, c0: usize, u: &[f32], out: &mut [f32]) {
    lse_cols_impl::<false>(z, cols, c0, u, out)
}
#[cfg(not(target_arch = "x86_64"))]
unsafe fn lse_cols_avx512(z: &[f32], cols: usize, c0: usize, u: &[f32], out: &mut [f32]) {
    lse_cols_impl::<false>(z, cols, c0, u, out)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn max_avx2(x: &[f32]) -> f32 {
    max_generic(x)
}
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn max_avx512(x: &[f32]) -> f32 {
    max_generic(x)
}
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn exp_sum_avx2(x: &mut [f32], shift: f32) -> f32 {
    exp_sum_impl::<true>(x, shift)
}
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,fma")]
unsafe fn exp_sum_avx512(x: &mut [f32], shift: f32) -> f32 {
    exp_sum_impl::<true>(x, shift)
}
#[cfg(not(target_arch = "x86_64"))]
unsafe fn max_avx2(x: &[f32]) -> f32 {
    max_generic(x)
}
#[cfg(not(target_arch = "x86_64"))]
unsafe fn max_avx512(x: &[f32]) -> f32 {
    max_generic(x)
}
#[cfg(not(target_arch = "x86_64"))]
unsafe fn exp_sum_avx2(x: &mut [f32], shift: f32) -> f32 {
    exp_sum_generic(x, shift)
}
#[cfg(not(target_arch = "x86_64"))]
unsafe fn exp_sum_avx512(x: &mut [f32], shift: f32) -> f32 {
    exp_sum_generic(x, shift)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exp_f32_is_within_3_ulp_of_libm() {
        let mut worst = 0u32;
        let mut x = -88.0f32;
        while x < 88.7 {
            let want = x.exp();
            for got in [exp_f32(x), exp_f32_impl::<true>(x)] {
                let ulp = (want.to_bits() as i64 - got.to_bits() as i64).unsigned_abs() as u32;
                worst = worst.max(ulp);
            }
            x += 0.000_37;
        }
        assert!(worst <= 3, "worst error {worst} ulp");
    }

    #[test]
    fn exp_f32_special_values() {
        assert_eq!(exp_f32(f32::NEG_INFINITY), 0.0);
        assert_eq!(exp_f32(f32::INFINITY), f32::INFINITY);
        assert_eq!(exp_f32(0.0), 1.0);
        assert!(exp_f32(f32::NAN).is_nan());
        assert_eq!(exp_f32(-100.0), 0.0);
        assert_eq!(exp_f32(89.0), f32::INFINITY);
        assert!(exp_f32(88.7).is_finite());
    }

    #[test]
    fn simd_paths_agree_bitwise() {
        let v: Vec<f32> = (0..1003).map(|i| ((i * 37 % 101) as f32) * -0.37).collect();
        let mut a = v.clone();
        let mut b = v.clone();
        let fused = simd::level() >= Level::Avx2Fma;
        // The portable fused form (software fma where there is no instruction) is bit-identical to
        // the vectorised fused form.
        let sa = if fused { exp_sum_impl::<true>(&mut a, 1.5) } else { exp_sum_impl::<false>(&mut a, 1.5) };
        let sb = <f32 as Real>::exp_shifted_sum(&mut b, 1.5);
        assert_eq!(sa.to_bits(), sb.to_bits());
        assert_eq!(a, b);
        assert_eq!(max_generic(&v), <f32 as Real>::max_of(&v));
    }
}

#[cfg(test)]
mod sinkhorn_primitive_tests {
    use super::*;

    fn data(len: usize, seed: u64) -> Vec<f32> {
        let mut s = seed;
        (0..len)
            .map(|_| {
                s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                ((s >> 40) as f32 / (1u64 << 24) as f32 - 0.5) * 30.0
            })
            .collect()
    }

    /// The f32 overrides are bit-identical to the trait's reference sequences.
    #[test]
    fn logsumexp_overrides_match_the_reference_bitwise() {
        struct Ref;
        impl Ref {
            fn rows(z: &[f32], v: &[f32]) -> f32 {
                let mut buf: Vec<f32> = z.iter().zip(v).map(|(a, b)| a + b).collect();
                let mx = finite_or_zero(<f32 as Real>::max_of(&buf));
                <f32 as Real>::exp_shifted_sum(&mut buf, mx).ln() + mx
            }
            fn cols(z: &[f32], cols: usize, c0: usize, u: &[f32], out: &mut [f32]) {
                let w = out.len();
                let mut mx = vec![f32::NEG_INFINITY; w];
                for (i, &ui) in u.iter().enumerate() {
                    for j in 0..w {
                        let t = z[i * cols + c0 + j] + ui;
                        if t > mx[j] {
                            mx[j] = t;
                        }
                    }
                }
                mx.iter_mut().for_each(|x| *x = finite_or_zero(*x));
                let mut sum = vec![0.0f32; w];
                let mut buf = vec![0.0f32; w];
                for (i, &ui) in u.iter().enumerate() {
                    for j in 0..w {
                        buf[j] = (z[i * cols + c0 + j] + ui) - mx[j];
                    }
                    <f32 as Real>::exp_shifted_sum(&mut buf, 0.0);
                    for j in 0..w {
                        sum[j] += buf[j];
                    }
                }
                for j in 0..w {
                    out[j] = sum[j].ln() + mx[j];
                }
            }
        }
        let (rows, cols) = (45, 150);
        let mut z = data(rows * cols, 5);
        z[3] = f32::NEG_INFINITY;
        for i in 0..rows {
            z[i * cols + 7] = f32::NEG_INFINITY;
        }
        let u = data(rows, 6);
        let v = data(cols, 7);
        let mut buf = vec![0.0f32; cols];
        for i in 0..rows {
            for len in [cols, 37, 16, 3, 0] {
                let (zr, vr) = (&z[i * cols..][..len], &v[..len]);
                let got = <f32 as Real>::logsumexp_plus(zr, vr, &mut buf[..len]);
                assert_eq!(got.to_bits(), Ref::rows(zr, vr).to_bits(), "row {i} len {len}");
            }
        }
        for (c0, w) in [(0, 64), (0, 150), (5, 100), (7, 1), (130, 20), (64, 86)] {
            let mut got = vec![0.0f32; w];
            let mut want = vec![0.0f32; w];
            <f32 as Real>::logsumexp_cols_plus(&z, cols, c0, &u, &mut got);
            Ref::cols(&z, cols, c0, &u, &mut want);
            let (g, e): (Vec<u32>, Vec<u32>) =
                (got.iter().map(|x| x.to_bits()).collect(), want.iter().map(|x| x.to_bits()).collect());
            assert_eq!(g, e, "columns {c0}..{}", c0 + w);
        }
    }
}
