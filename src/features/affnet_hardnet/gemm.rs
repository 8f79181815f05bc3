//! The product `Y = W·X` of a convolution block with hand-written AVX-512 / AVX2 + FMA kernels.
//!
//! - `W` (`M × K`, the layer's weights) is packed once, when the layer is loaded, as
//!   `[row block of MR][k][MR]` (zero rows pad the last block);
//! - `X` (`K × N`, the im2col matrix of a block of output rows) is written by the caller directly
//!   as panels `[panel of NR columns][k][NR]` (zero columns pad the last panel);
//! - each `MR × NR` tile of `Y` is accumulated in registers: for `k = 0, 1, …, K − 1`,
//!   `y[i][j] ← fma(w[i][k], x[k][j], y[i][j])` from `y = 0`, then stored.
//!
//! Every element of `Y` is therefore the same chain of fused multiply-adds in `k` order whatever
//! the tile sizes, so the AVX-512 (`MR = 8`, `NR = 32`) and AVX2 (`MR = 6`, `NR = 16`) kernels give
//! the same bits, and neither depends on how the columns are blocked or on the threads.
//! Without AVX2 and FMA ([`crate::core::simd::level`] below `Avx2Fma`, or not x86-64) the caller
//! uses the crate's generic gemm instead ([`Kernel::Generic`]).

#[cfg(target_arch = "x86_64")]
use crate::core::simd::{self, Level};

/// Which kernel runs, decided once from the SIMD level.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Kernel {
    /// `Real::gemm` on row-major operands (no packing).
    Generic,
    /// AVX2 + FMA, `6 × 16` tiles.
    #[cfg(target_arch = "x86_64")]
    Avx2,
    /// AVX-512F, `8 × 32` tiles.
    #[cfg(target_arch = "x86_64")]
    Avx512,
}

impl Kernel {
    /// The kernel [`simd::level`] allows.
    pub(crate) fn current() -> Kernel {
        #[cfg(target_arch = "x86_64")]
        {
            match simd::level() {
                Level::Avx512 => return Kernel::Avx512,
                Level::Avx2Fma => return Kernel::Avx2,
                Level::Avx2 | Level::Baseline => {}
            }
        }
        Kernel::Generic
    }

    /// Rows per tile (1 for the generic path, which does not pack).
    pub(crate) fn mr(self) -> usize {
        match self {
            Kernel::Generic => 1,
            #[cfg(target_arch = "x86_64")]
            Kernel::Avx2 => 6,
            #[cfg(target_arch = "x86_64")]
            Kernel::Avx512 => 8,
        }
    }

    /// Columns per panel of `X` for a block of `cols` columns (all of them for the generic
    /// path, whose `X` is plain row-major).
    pub(crate) fn panel(self, cols: usize) -> usize {
        match self {
            Kernel::Generic => cols.max(1),
            #[cfg(target_arch = "x86_64")]
            _ => self.nr(),
        }
    }

    /// Columns per tile.
    #[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
    fn nr(self) -> usize {
        match self {
            Kernel::Generic => 1,
            #[cfg(target_arch = "x86_64")]
            Kernel::Avx2 => 16,
            #[cfg(target_arch = "x86_64")]
            Kernel::Avx512 => 32,
        }
    }
}

/// What is applied to output row `o` before it is stored, in PyTorch's order:
/// `y ← y + bias[o]`, then `y ← y·scale[o] + shift[o]` (a separate multiply and add, as the
/// generic path computes it), then `y ← 0` where `y < 0` (NaN kept).
#[derive(Debug, Clone, Copy, Default)]
pub(crate) struct Epilogue<'a> {
    pub bias: Option<&'a [f32]>,
    pub affine: Option<(&'a [f32], &'a [f32])>,
    pub relu: bool,
}

impl Epilogue<'_> {
    /// The epilogue on `row`, the values of output channel `o` (the generic path's form).
    pub(crate) fn apply(&self, o: usize, row: &mut [f32]) {
        if let Some(bias) = self.bias {
            let v = bias[o];
            row.iter_mut().for_each(|y| *y += v);
        }
        if let Some((scale, shift)) = self.affine {
            let (a, s) = (scale[o], shift[o]);
            row.iter_mut().for_each(|y| *y = *y * a + s);
        }
        if self.relu {
            // A select, not a conditional store, so that it vectorises; NaN passes through.
            row.iter_mut().for_each(|y| *y = if *y < 0.0 { 0.0 } else { *y });
        }
    }
}

/// `w` (`m × k` row-major) packed for `kernel` (see the module docs); the generic path keeps it.
pub(crate) fn pack_weights(kernel: Kernel, w: &[f32], m: usize, k: usize) -> Vec<f32> {
    let mr = kernel.mr();
    if mr == 1 {
        return w.to_vec();
    }
    let blocks = m.div_ceil(mr);
    let mut out = vec![0.0; blocks * k * mr];
    for b in 0..blocks {
        for r in 0..mr.min(m - b * mr) {
            let row = &w[(b * mr + r) * k..(b * mr + r + 1) * k];
            for (c, &v) in row.iter().enumerate() {
                out[(b * k + c) * mr + r] = v;
            }
        }
    }
    out
}

/// `Y[:, col0 .. col0 + cols] = W·X` for one block: `packed_w` from [`pack_weights`], `x` the
/// im2col block in `kernel`'s layout (`⌈cols/NR⌉` panels of `k × NR`), `y` the `m` output rows of
/// length `row_len` (the block's columns start at `col0`); `epi` is applied to each stored value.
#[allow(clippy::too_many_arguments)]
pub(crate) fn multiply(
    epi: &Epilogue<'_>,
    kernel: Kernel,
    packed_w: &[f32],
    m: usize,
    k: usize,
    x: &[f32],
    cols: usize,
    y: &mut [f32],
    row_len: usize,
    col0: usize,
) {
    assert!(y.len() >= m * row_len && col0 + cols <= row_len);
    let nr = kernel.panel(cols);
    assert!(x.len() >= cols.div_ceil(nr) * k * nr);
    assert!(packed_w.len() >= m.div_ceil(kernel.mr()) * k * kernel.mr());
    assert!(epi.bias.is_none_or(|b| b.len() >= m));
    assert!(epi.affine.is_none_or(|(a, s)| a.len() >= m && s.len() >= m));
    match kernel {
        Kernel::Generic => {
            use crate::core::real::Real;
            // SAFETY: W is m × k row-major, X k × cols row-major, and the output block is columns
            // col0..col0 + cols of the m rows of y (checked above).
            unsafe {
                f32::gemm(
                    m,
                    k,
                    cols,
                    1.0,
                    packed_w.as_ptr(),
                    k as isize,
                    1,
                    x.as_ptr(),
                    cols as isize,
                    1,
                    0.0,
                    y.as_mut_ptr().add(col0),
                    row_len as isize,
                    1,
                )
            }
            for o in 0..m {
                epi.apply(o, &mut y[o * row_len + col0..o * row_len + col0 + cols]);
            }
        }
        // SAFETY: `Kernel::current` chose these only when the CPU has the features they enable;
        // the sizes were checked above.
        #[cfg(target_arch = "x86_64")]
        Kernel::Avx2 => unsafe { x86::multiply_avx2(epi, packed_w, m, k, x, cols, y, row_len, col0) },
        #[cfg(target_arch = "x86_64")]
        Kernel::Avx512 => unsafe { x86::multiply_avx512(epi, packed_w, m, k, x, cols, y, row_len, col0) },
    }
}

#[cfg(target_arch = "x86_64")]
// The AVX-512 intrinsics are stable since Rust 1.89, the crate's minimum. Index loops over the
// register arrays are deliberate (they fully unroll).
#[allow(clippy::incompatible_msrv, clippy::needless_range_loop, clippy::too_many_arguments)]
mod x86 {
    use super::Epilogue;
    use std::arch::x86_64::*;

    /// The vector operations of the kernel, each one instruction.
    trait Simd: Copy {
        const LANES: usize;
        unsafe fn zero() -> Self;
        unsafe fn splat(v: f32) -> Self;
        unsafe fn load(p: *const f32) -> Self;
        unsafe fn store(p: *mut f32, v: Self);
        /// `a·b + c`, one rounding.
        unsafe fn fma(a: Self, b: Self, c: Self) -> Self;
        unsafe fn add(a: Self, b: Self) -> Self;
        unsafe fn mul(a: Self, b: Self) -> Self;
        /// `b` where `a > b` is false (so NaN in `b` is kept): with `a = 0`, ReLU.
        unsafe fn max(a: Self, b: Self) -> Self;
    }

    #[derive(Clone, Copy)]
    struct Z(__m512);
    #[derive(Clone, Copy)]
    struct Y(__m256);

    impl Simd for Z {
        const LANES: usize = 16;
        #[inline(always)]
        unsafe fn zero() -> Self {
            Z(_mm512_setzero_ps())
        }
        #[inline(always)]
        unsafe fn splat(v: f32) -> Self {
            Z(_mm512_set1_ps(v))
        }
        #[inline(always)]
        unsafe fn load(p: *const f32) -> Self {
            Z(_mm512_loadu_ps(p))
        }
        #[inline(always)]
        unsafe fn store(p: *mut f32, v: Self) {
            _mm512_storeu_ps(p, v.0)
        }
        #[inline(always)]
        unsafe fn fma(a: Self, b: Self, c: Self) -> Self {
            Z(_mm512_fmadd_ps(a.0, b.0, c.0))
        }
        #[inline(always)]
        unsafe fn add(a: Self, b: Self) -> Self {
            Z(_mm512_add_ps(a.0, b.0))
        }
        #[inline(always)]
        unsafe fn mul(a: Self, b: Self) -> Self {
            Z(_mm512_mul_ps(a.0, b.0))
        }
        #[inline(always)]
        unsafe fn max(a: Self, b: Self) -> Self {
            Z(_mm512_max_ps(a.0, b.0))
        }
    }

    impl Simd for Y {
        const LANES: usize = 8;
        #[inline(always)]
        unsafe fn zero() -> Self {
            Y(_mm256_setzero_ps())
        }
        #[inline(always)]
        unsafe fn splat(v: f32) -> Self {
            Y(_mm256_set1_ps(v))
        }
        #[inline(always)]
        unsafe fn load(p: *const f32) -> Self {
            Y(_mm256_loadu_ps(p))
        }
        #[inline(always)]
        unsafe fn store(p: *mut f32, v: Self) {
            _mm256_storeu_ps(p, v.0)
        }
        #[inline(always)]
        unsafe fn fma(a: Self, b: Self, c: Self) -> Self {
            Y(_mm256_fmadd_ps(a.0, b.0, c.0))
        }
        #[inline(always)]
        unsafe fn add(a: Self, b: Self) -> Self {
            Y(_mm256_add_ps(a.0, b.0))
        }
        #[inline(always)]
        unsafe fn mul(a: Self, b: Self) -> Self {
            Y(_mm256_mul_ps(a.0, b.0))
        }
        #[inline(always)]
        unsafe fn max(a: Self, b: Self) -> Self {
            Y(_mm256_max_ps(a.0, b.0))
        }
    }

    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn multiply_avx512(
        epi: &Epilogue<'_>,
        w: &[f32],
        m: usize,
        k: usize,
        x: &[f32],
        cols: usize,
        y: &mut [f32],
        row_len: usize,
        col0: usize,
    ) {
        multiply::<Z, 8, 32>(epi, w, m, k, x, cols, y, row_len, col0)
    }

    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn multiply_avx2(
        epi: &Epilogue<'_>,
        w: &[f32],
        m: usize,
        k: usize,
        x: &[f32],
        cols: usize,
        y: &mut [f32],
        row_len: usize,
        col0: usize,
    ) {
        multiply::<Y, 6, 16>(epi, w, m, k, x, cols, y, row_len, col0)
    }

    /// All tiles: row blocks outside (the block of `W`, `k × MR`, stays in L1), panels inside.
    #[inline(always)]
    unsafe fn multiply<V: Simd, const MR: usize, const NR: usize>(
        epi: &Epilogue<'_>,
        w: &[f32],
        m: usize,
        k: usize,
        x: &[f32],
        cols: usize,
        y: &mut [f32],
        row_len: usize,
        col0: usize,
    ) {
        const { assert!(NR == 2 * 16 || NR == 2 * 8) };
        let panels = cols.div_ceil(NR);
        for b in 0..m.div_ceil(MR) {
            let wb = w.as_ptr().add(b * k * MR);
            let rows = MR.min(m - b * MR);
            for p in 0..panels {
                let mut acc = [[V::zero(); 2]; MR];
                let xp = x.as_ptr().add(p * k * NR);
                for c in 0..k {
                    let x0 = V::load(xp.add(c * NR));
                    let x1 = V::load(xp.add(c * NR + V::LANES));
                    let wc = wb.add(c * MR);
                    for r in 0..MR {
                        let wv = V::splat(*wc.add(r));
                        acc[r][0] = V::fma(wv, x0, acc[r][0]);
                        acc[r][1] = V::fma(wv, x1, acc[r][1]);
                    }
                }
                let j0 = p * NR;
                let valid = NR.min(cols - j0);
                for r in 0..rows {
                    let o = b * MR + r;
                    for half in &mut acc[r] {
                        if let Some(bias) = epi.bias {
                            *half = V::add(*half, V::splat(bias[o]));
                        }
                        if let Some((scale, shift)) = epi.affine {
                            *half = V::add(V::mul(*half, V::splat(scale[o])), V::splat(shift[o]));
                        }
                        if epi.relu {
                            *half = V::max(V::zero(), *half);
                        }
                    }
                    let dst = y.as_mut_ptr().add(o * row_len + col0 + j0);
                    if valid == NR {
                        V::store(dst, acc[r][0]);
                        V::store(dst.add(V::LANES), acc[r][1]);
                    } else {
                        let mut tmp = [0f32; 32];
                        V::store(tmp.as_mut_ptr(), acc[r][0]);
                        V::store(tmp.as_mut_ptr().add(V::LANES), acc[r][1]);
                        std::ptr::copy_nonoverlapping(tmp.as_ptr(), dst, valid);
                    }
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every kernel the CPU has computes the product; the packed kernels agree bit for bit.
    #[test]
    fn kernels_agree() {
        let mut kernels = vec![Kernel::Generic];
        #[cfg(target_arch = "x86_64")]
        {
            if simd::level() >= Level::Avx2Fma {
                kernels.push(Kernel::Avx2);
            }
            if simd::level() >= Level::Avx512 {
                kernels.push(Kernel::Avx512);
            }
        }
        for &(m, k, cols) in &[(1usize, 1usize, 1usize), (3, 9, 40), (16, 144, 1024), (7, 33, 31), (128, 70, 97)] {
            let w: Vec<f32> = (0..m * k).map(|i| ((i * 7919 % 211) as f32 - 105.0) / 37.0).collect();
            let xr: Vec<f32> = (0..k * cols).map(|i| ((i * 104729 % 199) as f32 - 99.0) / 41.0).collect();
            let (row_len, col0) = (cols + 5, 3);
            let mut results = Vec::new();
            for &kernel in &kernels {
                let nr = kernel.panel(cols);
                let panels = cols.div_ceil(nr);
                let mut x = vec![0.0f32; panels * k * nr];
                for c in 0..k {
                    for j in 0..cols {
                        x[(j / nr * k + c) * nr + j % nr] = xr[c * cols + j];
                    }
                }
                let mut y = vec![f32::NAN; m * row_len];
                let (bias, scale, shift): (Vec<f32>, Vec<f32>, Vec<f32>) = (0..m)
                    .map(|o| (o as f32 * 0.5 - 1.0, 1.0 + o as f32 * 0.25, -0.5))
                    .fold((vec![], vec![], vec![]), |(mut a, mut b, mut c), (x, y, z)| {
                        a.push(x);
                        b.push(y);
                        c.push(z);
                        (a, b, c)
                    });
                let epi = Epilogue { bias: Some(&bias), affine: Some((&scale, &shift)), relu: true };
                multiply(&epi, kernel, &pack_weights(kernel, &w, m, k), m, k, &x, cols, &mut y, row_len, col0);
                for i in 0..m {
                    for j in 0..row_len {
                        let v = y[i * row_len + j];
                        if j < col0 || j >= col0 + cols {
                            assert!(v.is_nan(), "{kernel:?} wrote outside the block");
                            continue;
                        }
                        let acc: f64 = (0..k).map(|c| w[i * k + c] as f64 * xr[c * cols + j - col0] as f64).sum();
                        let want = ((acc + (i as f64 * 0.5 - 1.0)) * (1.0 + i as f64 * 0.25) - 0.5).max(0.0);
                        assert!((v as f64 - want).abs() < 1e-4 * (1.0 + want.abs()), "{kernel:?} {m}×{k}×{cols}");
                    }
                }
                results.push((kernel, y));
            }
            let packed: Vec<_> = results.iter().filter(|(k, _)| *k != Kernel::Generic).collect();
            for pair in packed.windows(2) {
                let bits = |y: &[f32]| y.iter().map(|v| v.to_bits()).collect::<Vec<_>>();
                assert_eq!(bits(&pair[0].1), bits(&pair[1].1), "{:?} vs {:?}", pair[0].0, pair[1].0);
            }
        }
    }
}
