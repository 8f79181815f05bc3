//! SuperPoint's convolutions as direct (implicit-GEMM) kernels on zero-padded planes, with the
//! bias, the eval-mode batch normalisation, the ReLU and (where it follows) the 2×2 max pooling
//! applied to each output tile before it is stored.
//!
//! # Layout
//! A [`Padded`] map keeps every channel of an `H × W` map inside a zero border of one pixel: plane
//! `c` holds `(H + 2)` rows of `S = W + 2` values, value `(y, x)` at `(y + 1)·S + x + 1`, and planes
//! follow each other at a stride `P ≥ (H + 2)·S` (rounded up to an odd number of 64-byte lines, so
//! that the same position of consecutive planes falls into different L1 cache sets).
//!
//! Output position `(y, x)` of a 3×3 convolution with padding 1 is indexed by the *flat* position
//! `q = y·S + x`; its tap `(u, v)` of input channel `c` is then the input value at
//! `c·P + q + u·S + v`, so a run of consecutive flat positions reads a run of consecutive inputs
//! for every `(c, u, v)` and no im2col copy is made. The flat domain `0 ≤ q < H·S` includes two
//! columns per row (`x = W, W + 1`) that are not output pixels: they are computed (from finite
//! padding and neighbouring values) and never stored, so the output's zero border stays intact. A
//! 1×1 convolution reads its one tap at `q + S + 1`.
//!
//! # What is computed
//! For output channel `o`: `acc = Σ_k w[o, k]·x_k` over `k = (c, u, v)` in PyTorch's weight order
//! (`c` outer, then `u`, then `v`), starting from 0, one multiply-add per term; then
//! `v = acc + b[o]`; with batch normalisation `v = v·α[o] + β'[o]` (a multiply, then an add:
//! `cnn::BatchNorm2d`'s folded terms); with ReLU `v = max(v, 0)` (NaN stays NaN). A pooled
//! convolution ([`PackedConv::forward_pooled`]) then keeps the maximum of each 2×2 block of
//! those values (NaN if any is NaN; `⌊H/2⌋ × ⌊W/2⌋` outputs), as `nn.MaxPool2d(2, 2)` after the
//! layer does, without storing the full-resolution map. [`first_stage`] also computes the
//! 1-channel first convolution band by band into per-thread scratch, so that SuperPoint's
//! full-resolution 64-channel maps are never stored at all.
//!
//! # Kernels and bits
//! The multiply-adds are fused (one rounding each) in the AVX-512 kernel (8 output channels × 48
//! positions per register tile, from `Level::Avx512`) and the AVX2 kernel (4 × 24, from
//! `Level::Avx2Fma`). Both run every output element's terms in the same order, so they give the
//! same bits. The portable kernel (every other level and target, and every f64 run) multiplies and
//! adds separately, so its f32 results differ from theirs in the last bits. Work units are fixed
//! by the shapes (runs of [`UNIT`] flat positions, or one pooled output row) and no sum crosses a
//! unit, so results do not depend on the thread count.

use crate::cnn::{BatchNorm2d, Conv2d, Maps};
use crate::core::error::{Error, Result};
use crate::core::parallel::{for_each_unit, SharedMut};
use crate::core::real::{with_scratch, Real};
use crate::core::simd::{self, Level};

/// Output channels per packed weight block (the AVX-512 register tile's height).
pub(crate) const BLOCK: usize = 8;
/// Flat positions per work unit of an unpooled convolution: a multiple of every kernel's tile
/// width (48, 24, 16).
pub(crate) const UNIT: usize = 384;
/// Values after the last plane, so that the last tile's reads (at most 48 + 2 positions beyond
/// the last plane's flat domain) stay inside the buffer.
const SLACK: usize = 64;
/// Positions per tile of the portable kernel.
const PORTABLE_TILE: usize = 16;

/// A plane stride of at least `len` values: an odd number of 16-value (64-byte) lines.
fn plane_stride(len: usize) -> usize {
    (len.div_ceil(16) | 1) * 16
}

/// A stack of zero-bordered planes (see the module docs).
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Padded<T> {
    /// Channels `C`.
    pub channels: usize,
    /// Rows `H` (without the border).
    pub height: usize,
    /// Columns `W` (without the border).
    pub width: usize,
    /// Plane stride `P`.
    pub plane: usize,
    /// `C·P + SLACK` values.
    pub data: Vec<T>,
}

impl<T: Real> Padded<T> {
    /// All zeros.
    pub fn zeros(channels: usize, height: usize, width: usize) -> Padded<T> {
        let plane = plane_stride((height + 2) * (width + 2));
        Padded { channels, height, width, plane, data: vec![T::zero(); channels * plane + SLACK] }
    }

    /// Row stride `S = W + 2`.
    #[inline]
    pub fn stride(&self) -> usize {
        self.width + 2
    }

    /// Index of value `(c, y, x)` (inside the border).
    #[inline]
    pub fn index(&self, c: usize, y: usize, x: usize) -> usize {
        c * self.plane + (y + 1) * self.stride() + x + 1
    }

    /// Row `y` of channel `c`: `W` values.
    #[inline]
    pub fn row(&self, c: usize, y: usize) -> &[T] {
        let i = self.index(c, y, 0);
        &self.data[i..i + self.width]
    }

    /// The same values without the border, as `(1, C, H, W)` [`Maps`].
    pub fn to_maps(&self) -> Maps<T> {
        let mut data = Vec::with_capacity(self.channels * self.height * self.width);
        for c in 0..self.channels {
            for y in 0..self.height {
                data.extend_from_slice(self.row(c, y));
            }
        }
        Maps { batch: 1, channels: self.channels, height: self.height, width: self.width, data }
    }
}

/// One bit per flat position `q < rows·stride`, 8 per byte (bit `q mod 8` of byte `q / 8`): set
/// for output pixels (`q mod stride < width`), clear for the two extra columns; followed by 16
/// zero bytes, so that [`mask_bits`] can read 64 bits at any position of a tile.
fn store_mask(rows: usize, stride: usize, width: usize) -> Vec<u8> {
    let n = rows * stride;
    let mut mask = vec![0u8; n.div_ceil(8) + 16];
    for q in 0..n {
        if q % stride < width {
            mask[q / 8] |= 1 << (q % 8);
        }
    }
    mask
}

/// The store-mask bits of positions `q, q + 1, …` (at least 56 of them) in bit 0, 1, ….
#[inline(always)]
fn mask_bits(mask: &[u8], q: usize) -> u64 {
    let i = q / 8;
    u64::from_le_bytes(mask[i..i + 8].try_into().unwrap()) >> (q % 8)
}

/// A convolution (3×3 with padding 1, or 1×1; stride 1) packed for the kernels, with what is
/// applied to its outputs.
#[derive(Debug, Clone)]
pub(crate) struct PackedConv<T> {
    /// Input channels.
    pub inputs: usize,
    /// Output channels.
    pub outputs: usize,
    /// Taps per input channel: 9 (3×3) or 1 (1×1).
    pub taps: usize,
    /// `⌈outputs/8⌉` blocks of `inputs·taps` rows of [`BLOCK`] weights (zero for missing outputs).
    weights: Vec<T>,
    /// Bias per output (padded with zeros to whole blocks).
    bias: Vec<T>,
    /// Batch normalisation `(α, β')` per output, if any (padded to whole blocks).
    norm: Option<(Vec<T>, Vec<T>)>,
    /// Whether the ReLU follows.
    relu: bool,
}

impl<T: Real> PackedConv<T> {
    /// Packs the convolutions `parts` (stacked along the outputs, each optionally followed by its
    /// batch normalisation; all with the same input count and kernel, and all with or all without
    /// normalisation), followed by the ReLU when `relu`.
    pub fn new(parts: &[(&Conv2d<T>, Option<&BatchNorm2d<T>>)], relu: bool) -> Result<PackedConv<T>> {
        let first = parts.first().ok_or_else(|| Error::Config("no convolution to pack".into()))?.0;
        let taps = match first.shape.kernel {
            (3, 3) => 9,
            (1, 1) => 1,
            k => return Err(Error::Config(format!("kernel {k:?} is not packed, expected 3×3 or 1×1"))),
        };
        let with_norm = parts[0].1.is_some();
        for (c, bn) in parts {
            let pad = if taps == 9 { (1, 1) } else { (0, 0) };
            if c.inputs != first.inputs
                || c.shape.kernel != first.shape.kernel
                || c.shape.stride != (1, 1)
                || c.shape.dilation != (1, 1)
                || c.shape.padding != pad
                || bn.is_some() != with_norm
                || bn.is_some_and(|b| b.channels() != c.outputs)
            {
                return Err(Error::Config("convolutions packed together must have one geometry".into()));
            }
        }
        let outputs: usize = parts.iter().map(|p| p.0.outputs).sum();
        let k = first.inputs * taps;
        let blocks = outputs.div_ceil(BLOCK);
        let mut weights = vec![T::zero(); blocks * k * BLOCK];
        let mut bias = vec![T::zero(); blocks * BLOCK];
        let mut scale = vec![T::zero(); blocks * BLOCK];
        let mut shift = vec![T::zero(); blocks * BLOCK];
        let mut o = 0;
        for (c, bn) in parts {
            for r in 0..c.outputs {
                let (b, i) = (o / BLOCK, o % BLOCK);
                for (j, &w) in c.weight[r * k..(r + 1) * k].iter().enumerate() {
                    weights[(b * k + j) * BLOCK + i] = w;
                }
                bias[o] = c.bias.as_ref().map_or(T::zero(), |b| b[r]);
                if let Some(bn) = bn {
                    scale[o] = bn.scale[r];
                    shift[o] = bn.shift[r];
                }
                o += 1;
            }
        }
        let norm = with_norm.then_some((scale, shift));
        Ok(PackedConv { inputs: first.inputs, outputs, taps, weights, bias, norm, relu })
    }

    /// The read offset of every term `k = (c, u, v)` relative to a flat position, for input
    /// channels `first ..` of planes `plane` apart with rows `stride` apart.
    fn offsets(&self, first: usize, plane: usize, stride: usize) -> Vec<usize> {
        let taps: Vec<usize> = if self.taps == 9 {
            (0..3).flat_map(|u| (0..3).map(move |v| u * stride + v)).collect()
        } else {
            vec![stride + 1]
        };
        (0..self.inputs).flat_map(|c| taps.iter().map(move |t| (first + c) * plane + t)).collect()
    }

    fn check(&self, input: &Padded<T>, first: usize, out: (usize, usize, usize)) -> Result<()> {
        if input.channels < first + self.inputs || out.0 != self.outputs {
            return Err(Error::mismatch(
                "SuperPoint convolution",
                format!(
                    "{} → {} channels on maps of {} channels (from channel {first}) into {} channels",
                    self.inputs, self.outputs, input.channels, out.0
                ),
            ));
        }
        Ok(())
    }

    /// Runs the convolution on channels `first .. first + inputs` of `input` into `out` (same
    /// `H × W`, `outputs` channels, border left at zero).
    pub fn forward(&self, input: &Padded<T>, first: usize, out: &mut Padded<T>) -> Result<()> {
        self.check(input, first, (out.channels, out.height, out.width))?;
        if (input.height, input.width) != (out.height, out.width) {
            return Err(Error::mismatch("SuperPoint convolution", "input and output sizes differ"));
        }
        let s = input.stride();
        let offsets = self.offsets(first, input.plane, s);
        let mask = store_mask(out.height, s, out.width);
        let job = Job {
            src: &input.data,
            offsets: &offsets,
            conv: self,
            out: SharedMut(out.data.as_mut_ptr()),
            out_plane: out.plane,
            shift: (s + 1) as isize,
            mask: &mask,
            stride: s,
        };
        let level = simd::level();
        let n = out.height * s;
        // Units store disjoint flat positions: tiles start at multiples of the tile width, and
        // only the domain's last tile reaches past its unit, into positions whose mask is clear.
        for_each_unit(n.div_ceil(UNIT), |u| job.store_run(level, u * UNIT, n.min((u + 1) * UNIT)));
        Ok(())
    }

    /// The convolution followed by 2×2 max pooling: `(H, W)` → `(⌊H/2⌋, ⌊W/2⌋)`, one work unit
    /// per pooled row (two convolution rows, pooled in registers).
    pub fn forward_pooled(&self, input: &Padded<T>) -> Result<Padded<T>> {
        let (h, w) = (input.height / 2, input.width / 2);
        self.check(input, 0, (self.outputs, h, w))?;
        let mut out = Padded::zeros(self.outputs, h, w);
        let s = input.stride();
        let offsets = self.offsets(0, input.plane, s);
        let job = Job {
            src: &input.data,
            offsets: &offsets,
            conv: self,
            out: SharedMut(out.data.as_mut_ptr()),
            out_plane: out.plane,
            shift: 0,
            mask: &[],
            stride: s,
        };
        let (level, out_stride) = (simd::level(), out.stride());
        // Unit i writes pooled row i of every channel only.
        for_each_unit(h, |i| job.pool_row(level, 2 * i * s, input.width, (i + 1) * out_stride + 1));
        Ok(out)
    }
}

/// SuperPoint's first stage without its full-resolution maps: `conv_b(conv_a(image))` pooled
/// 2×2, with `conv_a` (1 input channel) computed for the four rows `2i − 1 .. 2i + 2` that pooled
/// row `i` needs, into per-thread scratch (rows outside the image are the zero padding), then
/// `conv_b` pooled from it. Each `conv_a` value equals the unfused layer's (same terms, same
/// order); rows shared by neighbouring units are computed twice.
pub(crate) fn first_stage<T: Real>(
    conv_a: &PackedConv<T>,
    conv_b: &PackedConv<T>,
    image: &Padded<T>,
) -> Result<Padded<T>> {
    let (h, w) = (image.height, image.width);
    let (ho, wo) = (h / 2, w / 2);
    conv_a.check(image, 0, (conv_b.inputs, 4, w))?;
    let mut out = Padded::zeros(conv_b.outputs, ho, wo);
    let s = image.stride();
    // The scratch: conv_a's channels as planes of 4 rows of S values (plus read slack).
    let plane = plane_stride(4 * s + SLACK);
    let scratch_len = conv_a.outputs * plane + SLACK;
    let offsets_a = conv_a.offsets(0, image.plane, s);
    let offsets_b = conv_b.offsets(0, plane, s);
    let mask = store_mask(h, s, w);
    let level = simd::level();
    let (dst, out_plane, out_stride) = (SharedMut(out.data.as_mut_ptr()), out.plane, out.stride());
    for_each_unit(ho, |i| {
        with_scratch::<T, _>(scratch_len, |scratch| {
            // Scratch row r is image row 2i − 1 + r; its border columns and the rows outside the
            // image are zero, everything else is overwritten below.
            let first_row = (2 * i) as isize - 1;
            for c in 0..conv_a.outputs {
                let p = &mut scratch[c * plane..(c + 1) * plane];
                for r in 0..4 {
                    let y = first_row + r as isize;
                    let row = &mut p[r * s..(r + 1) * s];
                    if y < 0 || y >= h as isize {
                        row.fill(T::zero());
                    } else {
                        row[0] = T::zero();
                        row[s - 1] = T::zero();
                    }
                }
                p[4 * s..].fill(T::zero());
            }
            scratch[conv_a.outputs * plane..].fill(T::zero());
            let (y0, y1) = (first_row.max(0) as usize, (first_row + 4).min(h as isize) as usize);
            let job_a = Job {
                src: &image.data,
                offsets: &offsets_a,
                conv: conv_a,
                out: SharedMut(scratch.as_mut_ptr()),
                out_plane: plane,
                // Image position q = y·S + x goes to scratch row y − first_row, column x + 1.
                shift: 1 - first_row * s as isize,
                mask: &mask,
                stride: s,
            };
            job_a.store_run(level, y0 * s, y1 * s);
            let job_b = Job {
                src: scratch,
                offsets: &offsets_b,
                conv: conv_b,
                out: dst,
                out_plane,
                shift: 0,
                mask: &[],
                stride: s,
            };
            // Convolution row 2i is centred on scratch row 1, so its flat positions start at 0.
            job_b.pool_row(level, 0, w, (i + 1) * out_stride + 1);
        })
    });
    Ok(out)
}

/// One convolution call, shared by its work units.
struct Job<'a, T> {
    /// The input values; the tile at flat position `q` reads `src[q + offsets[k]]`.
    src: &'a [T],
    offsets: &'a [usize],
    conv: &'a PackedConv<T>,
    /// The output buffer.
    out: SharedMut<T>,
    /// Output plane stride.
    out_plane: usize,
    /// Store mode: output `(o, q)` goes to `out[o·out_plane + q + shift]`.
    shift: isize,
    /// Store mode: which flat positions are stored (see [`store_mask`]).
    mask: &'a [u8],
    /// Input row stride `S` (pool mode: the second row of a tile is `S` positions on).
    stride: usize,
}

impl<T: Real> Job<'_, T> {
    /// Store mode: flat positions `q0 .. q1` of every output channel, tiles starting at `q0`.
    fn store_run(&self, level: Level, q0: usize, q1: usize) {
        #[cfg(target_arch = "x86_64")]
        if let Some(job) = self.as_f32() {
            if level >= Level::Avx512 {
                // SAFETY: level() reports Avx512 only when the CPU has AVX-512F, AVX2 and FMA.
                unsafe { x86::store_run_avx512(job, q0, q1) };
                return;
            }
            if level >= Level::Avx2Fma {
                // SAFETY: level() reports Avx2Fma or above only when the CPU has AVX2 and FMA.
                unsafe { x86::store_run_avx2(job, q0, q1) };
                return;
            }
        }
        let _ = level;
        let mut q = q0;
        while q < q1 {
            for b in 0..self.conv.outputs.div_ceil(BLOCK) {
                let acc = self.accumulate_portable(q, b);
                let bits = mask_bits(self.mask, q);
                for (i, a) in acc.iter().enumerate().take(self.valid(b)) {
                    let o = b * BLOCK + i;
                    for (l, &v) in a.iter().enumerate() {
                        if bits & (1 << l) != 0 {
                            let at = (o * self.out_plane + q + l) as isize + self.shift;
                            // SAFETY: a stored position of output o, inside the output buffer and
                            // owned by this unit.
                            unsafe { *self.out.at(at as usize) = self.activate(o, v) };
                        }
                    }
                }
            }
            q += PORTABLE_TILE;
        }
    }

    /// Pool mode: the convolution rows at flat positions `q_row ..` and `q_row + S ..` (`width`
    /// columns), pooled into `out[o·out_plane + out_row + j]` for `j < ⌊width/2⌋`.
    fn pool_row(&self, level: Level, q_row: usize, width: usize, out_row: usize) {
        #[cfg(target_arch = "x86_64")]
        if let Some(job) = self.as_f32() {
            if level >= Level::Avx512 {
                // SAFETY: as in `store_run`.
                unsafe { x86::pool_row_avx512(job, q_row, width, out_row) };
                return;
            }
            if level >= Level::Avx2Fma {
                // SAFETY: as in `store_run`.
                unsafe { x86::pool_row_avx2(job, q_row, width, out_row) };
                return;
            }
        }
        let _ = level;
        let pooled = width / 2;
        let max = |a: T, b: T| if a > b || a.is_nan() { a } else { b };
        for x0 in (0..2 * pooled).step_by(PORTABLE_TILE) {
            let n = (PORTABLE_TILE / 2).min(pooled - x0 / 2);
            for b in 0..self.conv.outputs.div_ceil(BLOCK) {
                let top = self.accumulate_portable(q_row + x0, b);
                let bottom = self.accumulate_portable(q_row + x0 + self.stride, b);
                for i in 0..self.valid(b) {
                    let o = b * BLOCK + i;
                    for j in 0..n {
                        let v = [top[i][2 * j], top[i][2 * j + 1], bottom[i][2 * j], bottom[i][2 * j + 1]]
                            .map(|v| self.activate(o, v));
                        let m = max(max(v[0], v[1]), max(v[2], v[3]));
                        // SAFETY: pooled position j of this unit's row of output o.
                        unsafe { *self.out.at(o * self.out_plane + out_row + x0 / 2 + j) = m };
                    }
                }
            }
        }
    }

    /// Outputs of block `b` that exist.
    #[inline]
    fn valid(&self, b: usize) -> usize {
        BLOCK.min(self.conv.outputs - b * BLOCK)
    }

    /// Bias, batch norm and ReLU of output `o`.
    #[inline]
    fn activate(&self, o: usize, acc: T) -> T {
        let conv = self.conv;
        let mut v = acc + conv.bias[o];
        if let Some((scale, shift)) = &conv.norm {
            v = v * scale[o] + shift[o];
        }
        if conv.relu && v < T::zero() {
            v = T::zero();
        }
        v
    }

    /// The portable kernel's sums: [`PORTABLE_TILE`] positions from `q` of the 8 outputs of block `b`.
    fn accumulate_portable(&self, q: usize, b: usize) -> [[T; PORTABLE_TILE]; BLOCK] {
        let k = self.offsets.len();
        let w = &self.conv.weights[b * k * BLOCK..(b + 1) * k * BLOCK];
        let mut acc = [[T::zero(); PORTABLE_TILE]; BLOCK];
        for (j, &off) in self.offsets.iter().enumerate() {
            let x: &[T; PORTABLE_TILE] = self.src[q + off..q + off + PORTABLE_TILE].try_into().unwrap();
            let wj = &w[j * BLOCK..(j + 1) * BLOCK];
            for (a, &wi) in acc.iter_mut().zip(wj) {
                for l in 0..PORTABLE_TILE {
                    a[l] += wi * x[l];
                }
            }
        }
        acc
    }

    /// This job as an f32 job (None for f64).
    #[cfg(target_arch = "x86_64")]
    fn as_f32(&self) -> Option<&Job<'_, f32>> {
        if std::any::TypeId::of::<T>() == std::any::TypeId::of::<f32>() {
            // SAFETY: T is f32, so the two types are the same.
            Some(unsafe { &*(self as *const Job<'_, T> as *const Job<'_, f32>) })
        } else {
            None
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use std::arch::x86_64::*;

    use super::{mask_bits, Job, PackedConv, BLOCK};

    /// AVX-512 tile: 48 positions (3 vectors) × 8 outputs.
    const TILE_512: usize = 48;
    /// AVX2 tile: 24 positions (3 vectors) × 4 outputs.
    const TILE_256: usize = 24;

    /// Multiply-adds of one term into accumulator rows `$i`. The indices are literals so that
    /// the accumulators are plain registers: a loop index makes the compiler keep a copy of them
    /// in memory, stored on every multiply-add.
    macro_rules! fma_rows {
        ($fma:ident, $set1:ident, $acc:ident, $w:ident, $x0:ident, $x1:ident, $x2:ident; $($i:literal)*) => {
            $(
                let wi = $set1(*$w.add($i));
                $acc[$i][0] = $fma(wi, $x0, $acc[$i][0]);
                $acc[$i][1] = $fma(wi, $x1, $acc[$i][1]);
                $acc[$i][2] = $fma(wi, $x2, $acc[$i][2]);
            )*
        };
    }

    /// # Safety
    /// The CPU has AVX-512F, AVX2 and FMA; the job's reads and stores are in bounds.
    #[target_feature(enable = "avx512f,avx2,fma")]
    pub(super) unsafe fn store_run_avx512(job: &Job<'_, f32>, q0: usize, q1: usize) {
        let mut q = q0;
        while q < q1 {
            let bits = mask_bits(job.mask, q);
            let masks = [bits as u16, (bits >> 16) as u16, (bits >> 32) as u16];
            for b in 0..job.conv.outputs.div_ceil(BLOCK) {
                let acc = sums_512(job, q, b);
                let valid = job.valid(b);
                macro_rules! store {
                    ($($i:literal)*) => {$(
                        if $i < valid {
                            let o = b * BLOCK + $i;
                            let y = activate_512(job.conv, o, acc[$i]);
                            let at = (o * job.out_plane + q) as isize + job.shift;
                            let dst = job.out.0.wrapping_offset(at);
                            for v in 0..3 {
                                _mm512_mask_storeu_ps(dst.wrapping_add(16 * v), masks[v], y[v]);
                            }
                        }
                    )*};
                }
                store!(0 1 2 3 4 5 6 7);
            }
            q += TILE_512;
        }
    }

    /// # Safety
    /// As [`store_run_avx512`]; the pooled row lies inside the output.
    #[target_feature(enable = "avx512f,avx2,fma")]
    pub(super) unsafe fn pool_row_avx512(job: &Job<'_, f32>, q_row: usize, width: usize, out_row: usize) {
        let pooled = width / 2;
        let even = _mm512_setr_epi32(0, 2, 4, 6, 8, 10, 12, 14, 16, 18, 20, 22, 24, 26, 28, 30);
        let odd = _mm512_setr_epi32(1, 3, 5, 7, 9, 11, 13, 15, 17, 19, 21, 23, 25, 27, 29, 31);
        let mut top = [[0.0f32; TILE_512]; BLOCK];
        for x0 in (0..2 * pooled).step_by(TILE_512) {
            let n = (TILE_512 / 2).min(pooled - x0 / 2);
            let m_lo = (((1u32 << n.min(16)) - 1) & 0xffff) as u16;
            let m_hi = ((1u32 << n.saturating_sub(16)) - 1) as u16;
            let q = q_row + x0;
            for b in 0..job.conv.outputs.div_ceil(BLOCK) {
                let valid = job.valid(b);
                let acc = sums_512(job, q, b);
                macro_rules! keep {
                    ($($i:literal)*) => {$(
                        let y = activate_512(job.conv, b * BLOCK + $i, acc[$i]);
                        for v in 0..3 {
                            _mm512_storeu_ps(top[$i].as_mut_ptr().add(16 * v), y[v]);
                        }
                    )*};
                }
                keep!(0 1 2 3 4 5 6 7);
                let acc = sums_512(job, q + job.stride, b);
                macro_rules! pool {
                    ($($i:literal)*) => {$(
                        if $i < valid {
                            let o = b * BLOCK + $i;
                            let y = activate_512(job.conv, o, acc[$i]);
                            let t = top[$i].as_ptr();
                            let m0 = max_nan_512(_mm512_loadu_ps(t), y[0]);
                            let m1 = max_nan_512(_mm512_loadu_ps(t.add(16)), y[1]);
                            let m2 = max_nan_512(_mm512_loadu_ps(t.add(32)), y[2]);
                            let p01 = max_nan_512(
                                _mm512_permutex2var_ps(m0, even, m1),
                                _mm512_permutex2var_ps(m0, odd, m1),
                            );
                            let p2 = max_nan_512(_mm512_permutexvar_ps(even, m2), _mm512_permutexvar_ps(odd, m2));
                            let dst = job.out.at(o * job.out_plane + out_row + x0 / 2);
                            _mm512_mask_storeu_ps(dst, m_lo, p01);
                            _mm512_mask_storeu_ps(dst.wrapping_add(16), m_hi, p2);
                        }
                    )*};
                }
                pool!(0 1 2 3 4 5 6 7);
            }
        }
    }

    /// The sums of the 8 outputs of block `b` at the 48 positions from `q`.
    #[inline(always)]
    unsafe fn sums_512(job: &Job<'_, f32>, q: usize, b: usize) -> [[__m512; 3]; BLOCK] {
        let k = job.offsets.len();
        let src = job.src.as_ptr().add(q);
        let w = job.conv.weights.as_ptr().add(b * k * BLOCK);
        let mut acc = [[_mm512_setzero_ps(); 3]; BLOCK];
        for (j, &off) in job.offsets.iter().enumerate() {
            let x = src.add(off);
            let x0 = _mm512_loadu_ps(x);
            let x1 = _mm512_loadu_ps(x.add(16));
            let x2 = _mm512_loadu_ps(x.add(32));
            let wj = w.add(j * BLOCK);
            fma_rows!(_mm512_fmadd_ps, _mm512_set1_ps, acc, wj, x0, x1, x2; 0 1 2 3 4 5 6 7);
        }
        acc
    }

    /// Bias, batch norm and ReLU of output `o` (padded outputs have zero parameters).
    #[inline(always)]
    unsafe fn activate_512(conv: &PackedConv<f32>, o: usize, acc: [__m512; 3]) -> [__m512; 3] {
        let bias = _mm512_set1_ps(conv.bias[o]);
        // A match, not `Option::map`: a closure would not inherit the target features.
        #[allow(clippy::manual_map)]
        let norm = match &conv.norm {
            Some((s, t)) => Some((_mm512_set1_ps(s[o]), _mm512_set1_ps(t[o]))),
            None => None,
        };
        // A loop, not `acc.map(…)`: a closure would not inherit the caller's target features, and
        // its intrinsics would become function calls.
        let mut out = acc;
        for y in out.iter_mut() {
            *y = _mm512_add_ps(*y, bias);
            if let Some((s, t)) = norm {
                *y = _mm512_add_ps(_mm512_mul_ps(*y, s), t);
            }
            if conv.relu {
                // max(0, y) returns its second operand when either is NaN, so NaN stays NaN.
                *y = _mm512_max_ps(_mm512_setzero_ps(), *y);
            }
        }
        out
    }

    /// `max(a, b)`, NaN when either is NaN.
    #[inline(always)]
    unsafe fn max_nan_512(a: __m512, b: __m512) -> __m512 {
        // vmaxps returns its second operand when either is NaN, so only a NaN `a` needs a fix.
        let m = _mm512_max_ps(a, b);
        _mm512_mask_mov_ps(m, _mm512_cmp_ps_mask::<_CMP_UNORD_Q>(a, a), a)
    }

    /// # Safety
    /// The CPU has AVX2 and FMA; the job's reads and stores are in bounds.
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn store_run_avx2(job: &Job<'_, f32>, q0: usize, q1: usize) {
        let lanes = _mm256_setr_epi32(1, 2, 4, 8, 16, 32, 64, 128);
        let mut q = q0;
        while q < q1 {
            let bits = mask_bits(job.mask, q);
            let mut masks = [_mm256_setzero_si256(); 3];
            for (v, m) in masks.iter_mut().enumerate() {
                let byte = _mm256_set1_epi32(((bits >> (8 * v)) & 0xff) as i32);
                *m = _mm256_cmpeq_epi32(_mm256_and_si256(byte, lanes), lanes);
            }
            for b in 0..job.conv.outputs.div_ceil(BLOCK) {
                for half in [0, 4] {
                    if b * BLOCK + half >= job.conv.outputs {
                        break;
                    }
                    let acc = sums_256(job, q, b, half);
                    let valid = 4.min(job.conv.outputs - b * BLOCK - half);
                    macro_rules! store {
                        ($($i:literal)*) => {$(
                            if $i < valid {
                                let o = b * BLOCK + half + $i;
                                let y = activate_256(job.conv, o, acc[$i]);
                                let at = (o * job.out_plane + q) as isize + job.shift;
                                let dst = job.out.0.wrapping_offset(at);
                                for v in 0..3 {
                                    _mm256_maskstore_ps(dst.wrapping_add(8 * v), masks[v], y[v]);
                                }
                            }
                        )*};
                    }
                    store!(0 1 2 3);
                }
            }
            q += TILE_256;
        }
    }

    /// # Safety
    /// As [`store_run_avx2`]; the pooled row lies inside the output.
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn pool_row_avx2(job: &Job<'_, f32>, q_row: usize, width: usize, out_row: usize) {
        let pooled = width / 2;
        let index = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
        let mut top = [[0.0f32; TILE_256]; 4];
        for x0 in (0..2 * pooled).step_by(TILE_256) {
            let n = (TILE_256 / 2).min(pooled - x0 / 2) as i32;
            let m_lo = _mm256_cmpgt_epi32(_mm256_set1_epi32(n), index);
            let m_hi = _mm256_cmpgt_epi32(_mm256_set1_epi32(n - 8), index);
            let q = q_row + x0;
            for b in 0..job.conv.outputs.div_ceil(BLOCK) {
                for half in [0, 4] {
                    if b * BLOCK + half >= job.conv.outputs {
                        break;
                    }
                    let valid = 4.min(job.conv.outputs - b * BLOCK - half);
                    let acc = sums_256(job, q, b, half);
                    macro_rules! keep {
                        ($($i:literal)*) => {$(
                            let y = activate_256(job.conv, b * BLOCK + half + $i, acc[$i]);
                            for v in 0..3 {
                                _mm256_storeu_ps(top[$i].as_mut_ptr().add(8 * v), y[v]);
                            }
                        )*};
                    }
                    keep!(0 1 2 3);
                    let acc = sums_256(job, q + job.stride, b, half);
                    macro_rules! pool {
                        ($($i:literal)*) => {$(
                            if $i < valid {
                                let o = b * BLOCK + half + $i;
                                let y = activate_256(job.conv, o, acc[$i]);
                                let t = top[$i].as_ptr();
                                let m0 = max_nan_256(_mm256_loadu_ps(t), y[0]);
                                let m1 = max_nan_256(_mm256_loadu_ps(t.add(8)), y[1]);
                                let m2 = max_nan_256(_mm256_loadu_ps(t.add(16)), y[2]);
                                let p01 = max_nan_256(pick::<0x88>(m0, m1), pick::<0xdd>(m0, m1));
                                let p2 = max_nan_256(pick::<0x88>(m2, m2), pick::<0xdd>(m2, m2));
                                let dst = job.out.at(o * job.out_plane + out_row + x0 / 2);
                                _mm256_maskstore_ps(dst, m_lo, p01);
                                _mm256_maskstore_ps(dst.wrapping_add(8), m_hi, p2);
                            }
                        )*};
                    }
                    pool!(0 1 2 3);
                }
            }
        }
    }

    /// The even (`0x88`) or odd (`0xdd`) lanes of `a` then of `b`, in order.
    #[inline(always)]
    unsafe fn pick<const IMM: i32>(a: __m256, b: __m256) -> __m256 {
        // shuffle_ps works within 128-bit halves: [a0 a2 b0 b2 | a4 a6 b4 b6] for the even lanes;
        // the 64-bit permutation 0, 2, 1, 3 puts a's pairs before b's.
        let s = _mm256_shuffle_ps::<IMM>(a, b);
        _mm256_castpd_ps(_mm256_permute4x64_pd::<0xd8>(_mm256_castps_pd(s)))
    }

    /// The sums of outputs `half .. half + 4` of block `b` at the 24 positions from `q`.
    #[inline(always)]
    unsafe fn sums_256(job: &Job<'_, f32>, q: usize, b: usize, half: usize) -> [[__m256; 3]; 4] {
        let k = job.offsets.len();
        let src = job.src.as_ptr().add(q);
        let w = job.conv.weights.as_ptr().add(b * k * BLOCK + half);
        let mut acc = [[_mm256_setzero_ps(); 3]; 4];
        for (j, &off) in job.offsets.iter().enumerate() {
            let x = src.add(off);
            let x0 = _mm256_loadu_ps(x);
            let x1 = _mm256_loadu_ps(x.add(8));
            let x2 = _mm256_loadu_ps(x.add(16));
            let wj = w.add(j * BLOCK);
            fma_rows!(_mm256_fmadd_ps, _mm256_set1_ps, acc, wj, x0, x1, x2; 0 1 2 3);
        }
        acc
    }

    /// [`activate_512`] for AVX2.
    #[inline(always)]
    unsafe fn activate_256(conv: &PackedConv<f32>, o: usize, acc: [__m256; 3]) -> [__m256; 3] {
        let bias = _mm256_set1_ps(conv.bias[o]);
        // A match, not `Option::map`: a closure would not inherit the target features.
        #[allow(clippy::manual_map)]
        let norm = match &conv.norm {
            Some((s, t)) => Some((_mm256_set1_ps(s[o]), _mm256_set1_ps(t[o]))),
            None => None,
        };
        let mut out = acc;
        for y in out.iter_mut() {
            *y = _mm256_add_ps(*y, bias);
            if let Some((s, t)) = norm {
                *y = _mm256_add_ps(_mm256_mul_ps(*y, s), t);
            }
            if conv.relu {
                *y = _mm256_max_ps(_mm256_setzero_ps(), *y);
            }
        }
        out
    }

    /// [`max_nan_512`] for AVX2.
    #[inline(always)]
    unsafe fn max_nan_256(a: __m256, b: __m256) -> __m256 {
        let m = _mm256_max_ps(a, b);
        _mm256_blendv_ps(m, a, _mm256_cmp_ps::<_CMP_UNORD_Q>(a, a))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cnn::conv::ConvShape;
    use crate::cnn::max_pool2d;
    use crate::core::tensor::{StateDict, Tensor};

    fn lcg(seed: u64, n: usize) -> Vec<f64> {
        let mut s = seed;
        (0..n)
            .map(|_| {
                s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                (s >> 40) as f64 / (1u64 << 24) as f64 - 0.5
            })
            .collect()
    }

    fn layer(cin: usize, cout: usize, k: usize, norm: bool, seed: u64) -> (Conv2d<f32>, Option<BatchNorm2d<f32>>) {
        let mut sd = StateDict::new("test");
        sd.tensors.insert("c.weight".into(), Tensor::new(vec![cout, cin, k, k], lcg(seed, cout * cin * k * k)));
        sd.tensors.insert("c.bias".into(), Tensor::new(vec![cout], lcg(seed + 1, cout)));
        for (name, off) in [("running_mean", 0.0), ("running_var", 1.0), ("weight", 1.0), ("bias", 0.0)] {
            let v = lcg(seed + 2, cout).iter().map(|x| x + off).collect();
            sd.tensors.insert(format!("n.{name}"), Tensor::new(vec![cout], v));
        }
        let conv = Conv2d::load(&sd, "c", cin, cout, ConvShape::square(k, 1, k / 2), true).unwrap();
        let bn = norm.then(|| BatchNorm2d::load(&sd, "n", cout, true).unwrap());
        (conv, bn)
    }

    fn padded(c: usize, h: usize, w: usize, seed: u64) -> Padded<f32> {
        let mut p = Padded::zeros(c, h, w);
        let v = lcg(seed, c * h * w);
        for ch in 0..c {
            for y in 0..h {
                for x in 0..w {
                    let i = p.index(ch, y, x);
                    p.data[i] = v[(ch * h + y) * w + x] as f32;
                }
            }
        }
        p
    }

    /// The reference: `cnn`'s im2col convolution, batch norm, ReLU (and max pooling).
    fn reference(conv: &Conv2d<f32>, bn: Option<&BatchNorm2d<f32>>, relu: bool, x: &Maps<f32>) -> Maps<f32> {
        let mut y = conv.forward(x).unwrap();
        if let Some(bn) = bn {
            bn.forward(&mut y).unwrap();
        }
        if relu {
            y.relu();
        }
        y
    }

    fn close(got: &Maps<f32>, want: &Maps<f32>) {
        assert_eq!((got.channels, got.height, got.width), (want.channels, want.height, want.width));
        for (g, e) in got.data.iter().zip(&want.data) {
            assert!((g - e).abs() <= 1e-5 * (1.0 + e.abs()), "{g} vs {e}");
        }
    }

    fn borders_are_zero(p: &Padded<f32>) {
        let s = p.stride();
        for c in 0..p.channels {
            for (i, &v) in p.data[c * p.plane..(c + 1) * p.plane].iter().enumerate() {
                let (y, x) = (i / s, i % s);
                if y == 0 || y > p.height || x == 0 || x > p.width {
                    assert_eq!(v, 0.0, "channel {c}, padded position ({y}, {x})");
                }
            }
        }
    }

    /// Runs `f` once per SIMD level the CPU has (the portable kernel included) and checks that
    /// the AVX-512 and AVX2 results agree bit for bit.
    fn each_level(f: impl Fn(Level) -> Padded<f32>) -> Padded<f32> {
        let portable = f(Level::Baseline);
        let top = simd::level();
        let fused: Vec<Padded<f32>> =
            [Level::Avx2Fma, Level::Avx512].into_iter().filter(|&l| l <= top).map(&f).collect();
        if let [a, b] = fused.as_slice() {
            let bits = |p: &Padded<f32>| p.data.iter().map(|v| v.to_bits()).collect::<Vec<_>>();
            assert!(bits(a) == bits(b), "AVX-512 and AVX2 kernels differ");
        }
        fused.into_iter().next_back().unwrap_or(portable)
    }

    fn store(packed: &PackedConv<f32>, x: &Padded<f32>, first: usize, level: Level) -> Padded<f32> {
        let mut out = Padded::zeros(packed.outputs, x.height, x.width);
        let s = x.stride();
        let offsets = packed.offsets(first, x.plane, s);
        let mask = store_mask(x.height, s, x.width);
        let job = Job {
            src: &x.data,
            offsets: &offsets,
            conv: packed,
            out: SharedMut(out.data.as_mut_ptr()),
            out_plane: out.plane,
            shift: (s + 1) as isize,
            mask: &mask,
            stride: s,
        };
        let n = x.height * s;
        for u in 0..n.div_ceil(UNIT) {
            job.store_run(level, u * UNIT, n.min((u + 1) * UNIT));
        }
        out
    }

    fn pooled(packed: &PackedConv<f32>, x: &Padded<f32>, level: Level) -> Padded<f32> {
        let mut out = Padded::zeros(packed.outputs, x.height / 2, x.width / 2);
        let s = x.stride();
        let offsets = packed.offsets(0, x.plane, s);
        let job = Job {
            src: &x.data,
            offsets: &offsets,
            conv: packed,
            out: SharedMut(out.data.as_mut_ptr()),
            out_plane: out.plane,
            shift: 0,
            mask: &[],
            stride: s,
        };
        for i in 0..x.height / 2 {
            job.pool_row(level, 2 * i * s, x.width, (i + 1) * out.stride() + 1);
        }
        out
    }

    /// The packed kernels equal `cnn`'s layers (up to rounding) at every level, keep the
    /// border at zero, and the SIMD kernels agree bit for bit; pooling included.
    #[test]
    fn packed_convolution_matches_the_layers() {
        for (cin, cout, k, norm, relu, h, w) in [
            (3, 13, 3, true, true, 7, 11),
            (5, 65, 1, false, false, 9, 5),
            (16, 8, 3, false, true, 12, 50),
            (2, 20, 3, true, true, 9, 101),
        ] {
            let (conv, bn) = layer(cin, cout, k, norm, 7 + cin as u64);
            let x = padded(cin + 2, h, w, 3);
            let packed = PackedConv::new(&[(&conv, bn.as_ref())], relu).unwrap();
            let xm = x.to_maps();
            let sub = Maps::from_vec(1, cin, h, w, xm.data[2 * h * w..].to_vec()).unwrap();
            let want = reference(&conv, bn.as_ref(), relu, &sub);
            let got = each_level(|level| store(&packed, &x, 2, level));
            let mut api = Padded::zeros(cout, h, w);
            packed.forward(&x, 2, &mut api).unwrap();
            assert_eq!(api, got, "forward uses the widest kernel");
            close(&got.to_maps(), &want);
            borders_are_zero(&got);
            if k == 3 && h >= 2 && w >= 2 {
                let x0 = Padded { channels: cin, data: x.data[2 * x.plane..].to_vec(), ..x.clone() };
                let got = each_level(|level| pooled(&packed, &x0, level));
                assert_eq!(packed.forward_pooled(&x0).unwrap(), got);
                close(&got.to_maps(), &max_pool2d(&want, 2, 2).unwrap());
                borders_are_zero(&got);
            }
        }
    }

    /// The fused first stage equals conv_a, then conv_b pooled.
    #[test]
    fn first_stage_equals_the_two_layers() {
        for (h, w) in [(8, 8), (13, 21), (30, 67)] {
            let (ca, na) = layer(1, 16, 3, true, 11);
            let (cb, nb) = layer(16, 24, 3, true, 12);
            let pa = PackedConv::new(&[(&ca, na.as_ref())], true).unwrap();
            let pb = PackedConv::new(&[(&cb, nb.as_ref())], true).unwrap();
            let x = padded(1, h, w, 5);
            let mut a = Padded::zeros(16, h, w);
            pa.forward(&x, 0, &mut a).unwrap();
            let want = pb.forward_pooled(&a).unwrap();
            assert_eq!(first_stage(&pa, &pb, &x).unwrap(), want, "{h}×{w}");
        }
    }

    #[test]
    fn a_nan_propagates_through_pooling() {
        let (conv, _) = layer(1, 8, 3, false, 3);
        let packed = PackedConv::new(&[(&conv, None)], false).unwrap();
        let mut x = padded(1, 6, 40, 1);
        let i = x.index(0, 2, 19);
        x.data[i] = f32::NAN;
        for out in [each_level(|level| pooled(&packed, &x, level)), pooled(&packed, &x, Level::Baseline)] {
            check_nan(&out);
        }
    }

    fn check_nan(out: &Padded<f32>) {
        for c in 0..8 {
            for (y, xx) in [(0, 9), (1, 9), (1, 10), (0, 10)] {
                assert!(out.row(c, y)[xx].is_nan(), "pooled ({y}, {xx}) of channel {c}");
            }
            assert!(!out.row(c, 2)[5].is_nan());
        }
    }
}
