//! Plain Rust loops compiled for the widest vector instructions the CPU has.
//!
//! [`multiversion!`] defines a function whose body is compiled three times — for AVX-512F, for
//! AVX2 and for the x86-64 baseline — and picks the widest the CPU supports at run time, so that
//! the loops in it are vectorised with 16 (8) lanes instead of the baseline's 4. The bodies used with
//! it only add, multiply, compare, select and take max/min of `f32` lanes, never a fused multiply-add
//! (which Rust does not form on its own), so every version computes exactly the same bits as the
//! baseline and the WASM builds: the output does not depend on the CPU.

/// The instruction set [`multiversion!`] functions run with.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Level {
    Avx512,
    Avx2,
    Baseline,
}

/// The widest level the CPU supports, unless the environment variable `OPENGLUE_SIMD` names a
/// narrower one (`avx2` or `baseline`; for checking that the versions agree). Detected once.
pub fn level() -> Level {
    use std::sync::atomic::{AtomicU8, Ordering};
    static LEVEL: AtomicU8 = AtomicU8::new(0);
    let code = match LEVEL.load(Ordering::Relaxed) {
        0 => {
            let detected = detect();
            let code = match detected {
                Level::Avx512 => 1,
                Level::Avx2 => 2,
                Level::Baseline => 3,
            };
            LEVEL.store(code, Ordering::Relaxed);
            code
        }
        c => c,
    };
    match code {
        1 => Level::Avx512,
        2 => Level::Avx2,
        _ => Level::Baseline,
    }
}

fn detect() -> Level {
    let cpu = {
        #[cfg(target_arch = "x86_64")]
        {
            if std::arch::is_x86_feature_detected!("avx512f") {
                Level::Avx512
            } else if std::arch::is_x86_feature_detected!("avx2") {
                Level::Avx2
            } else {
                Level::Baseline
            }
        }
        #[cfg(not(target_arch = "x86_64"))]
        {
            Level::Baseline
        }
    };
    match (std::env::var("OPENGLUE_SIMD").ok().as_deref(), cpu) {
        (Some("baseline"), _) => Level::Baseline,
        (Some("avx2"), Level::Avx512) => Level::Avx2,
        _ => cpu,
    }
}

/// `multiversion! { /// docs
///     pub(crate) fn name(a: &[f32], b: &mut [f32]) { … } }`
macro_rules! multiversion {
    ($(#[$meta:meta])* $vis:vis fn $name:ident($($arg:ident: $ty:ty),* $(,)?) $body:block) => {
        $(#[$meta])*
        $vis fn $name($($arg: $ty),*) {
            #[inline(always)]
            fn body($($arg: $ty),*) $body
            #[cfg(target_arch = "x86_64")]
            #[target_feature(enable = "avx512f")]
            unsafe fn with_avx512($($arg: $ty),*) {
                body($($arg),*)
            }
            #[cfg(target_arch = "x86_64")]
            #[target_feature(enable = "avx2")]
            unsafe fn with_avx2($($arg: $ty),*) {
                body($($arg),*)
            }
            #[cfg(target_arch = "x86_64")]
            match $crate::simd::level() {
                // SAFETY: level() reports AVX-512F only when the CPU has it.
                $crate::simd::Level::Avx512 => return unsafe { with_avx512($($arg),*) },
                // SAFETY: likewise for AVX2.
                $crate::simd::Level::Avx2 => return unsafe { with_avx2($($arg),*) },
                $crate::simd::Level::Baseline => {}
            }
            body($($arg),*)
        }
    };
}
pub(crate) use multiversion;

/// `a.max(b)` without NaN handling: one vector instruction.
#[inline(always)]
pub(crate) fn max(a: f32, b: f32) -> f32 {
    if a > b {
        a
    } else {
        b
    }
}

/// `a.min(b)` without NaN handling: one vector instruction.
#[inline(always)]
pub(crate) fn min(a: f32, b: f32) -> f32 {
    if a < b {
        a
    } else {
        b
    }
}

/// `e^x` for `x in [−87, 88]` in f32 (Cody–Waite range reduction, Cephes' degree-6 polynomial,
/// within 2 ulp of the exact value), written with plain operations so that it vectorises.
/// OpenCV's own SIFT uses a SIMD polynomial exponential (`v_exp`) for its sample weights too.
#[inline(always)]
pub(crate) fn exp_f32(x: f32) -> f32 {
    let x = max(min(x, 88.376_26), -87.336_55);
    let n = (x * std::f32::consts::LOG2_E + 0.5).floor();
    let r = x - n * 0.693_359_4 - n * -2.121_944_4e-4;
    let z = r * r;
    let p = (((((1.987_569_2e-4 * r + 1.398_199_9e-3) * r + 8.333_452e-3) * r + 4.166_579_6e-2) * r + 1.666_666_5e-1)
        * r
        + 0.5)
        * z
        + r
        + 1.0;
    p * f32::from_bits(((n as i32 + 127) as u32) << 23)
}

#[cfg(test)]
mod tests {
    use super::exp_f32;

    #[test]
    fn exp_f32_is_within_two_ulp_of_f64_exp() {
        let mut worst = 0u32;
        for k in 0..=200_000 {
            let x = -87.0 + 175.0 * k as f32 / 200_000.0;
            let want = (x as f64).exp() as f32;
            let got = exp_f32(x);
            worst = worst.max((got.to_bits() as i64 - want.to_bits() as i64).unsigned_abs() as u32);
        }
        assert!(worst <= 2, "worst ulp distance {worst}");
        assert_eq!(exp_f32(0.0), 1.0);
    }
}
