//! The scalar types the matcher runs in (`f32`, `f64`) and their hot kernels: matrix products and
//! the exponential.
//!
//! `f32` is what PyTorch computes in; `f64` runs the identical sequence of operations so that an
//! auditor can measure the f32 rounding error of every output.
//!
//! The f32 exponential is a polynomial (Cody–Waite range reduction, degree-6 minimax polynomial on
//! `[-ln2/2, ln2/2]`, max error about 2 ulp) written so that LLVM vectorises it. It only ever uses
//! separate multiplies and adds (Rust never contracts them into FMAs), so the SSE2, AVX2 and AVX-512
//! code paths produce bit-identical results. The f64 exponential is `f64::exp`.

use std::fmt::{Debug, Display};

use num_traits::Float;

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

    /// This thread's reusable scratch buffer (see [`with_scratch`]).
    fn scratch() -> &'static std::thread::LocalKey<std::cell::RefCell<Vec<Self>>>;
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
fn reduce_lanes<T: Real>(acc: &[T; LANES]) -> T {
    // Pairwise tree over the 16 partial sums, in a fixed order.
    let mut s = *acc;
    let mut w = LANES;
    while w > 1 {
        w /= 2;
        for i in 0..w {
            s[i] = s[i] + s[i + w];
        }
    }
    s[0]
}

#[inline(always)]
fn dispatch_f32<R>(
    generic: impl FnOnce() -> R,
    avx2: impl FnOnce() -> R,
    avx512: impl FnOnce() -> R,
) -> R {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx512f") {
            return avx512();
        }
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
            return avx2();
        }
    }
    let _ = (&avx2, &avx512);
    generic()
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
    p = madd::<FUSED>(p, r, 5.000_000_1e-1);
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
        let fused = cfg!(target_arch = "x86_64") && {
            #[cfg(target_arch = "x86_64")]
            let f = std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma");
            #[cfg(not(target_arch = "x86_64"))]
            let f = false;
            f
        };
        // The portable fused form (software fma where there is no instruction) is bit-identical to
        // the vectorised fused form.
        let sa = if fused { exp_sum_impl::<true>(&mut a, 1.5) } else { exp_sum_impl::<false>(&mut a, 1.5) };
        let sb = <f32 as Real>::exp_shifted_sum(&mut b, 1.5);
        assert_eq!(sa.to_bits(), sb.to_bits());
        assert_eq!(a, b);
        assert_eq!(max_generic(&v), <f32 as Real>::max_of(&v));
    }
}
