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
            match $crate::core::simd::level() {
                // SAFETY: level() reports AVX-512F only when the CPU has it.
                $crate::core::simd::Level::Avx512 => return unsafe { with_avx512($($arg),*) },
                // SAFETY: likewise for AVX2.
                $crate::core::simd::Level::Avx2 => return unsafe { with_avx2($($arg),*) },
                $crate::core::simd::Level::Baseline => {}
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
