//! The convolution stack the three patch networks share, run on a group of patches at once.
//!
//! AffNet, OriNet and HardNet are `nn.Sequential` stacks of `Conv2d → [BatchNorm2d] → [ReLU]`
//! blocks on `32 × 32` patches (then a network-specific head). Convolving one patch at a time makes
//! the later layers tiny matrix products (an `8 × 8` map has 64 output pixels, the last `8 × 8`
//! convolution a single one), so a *group* of `G` patches is convolved together instead:
//!
//! - activations of a group are stored channel-major, `(C, G, H, W)`: row `c` holds channel `c` of
//!   every patch of the group, patch after patch;
//! - a convolution is one product `Y = W·X` of the `(C_out, C_in·K_h·K_w)` weight matrix with the
//!   im2col matrix `X` whose row `(c, u, v)` and column `(g, i, j)` holds input
//!   `x[c, g, s·i − p + u, s·j − p + v]` (0 outside the map), i.e. PyTorch's
//!   `y[g, o, i, j] = Σ_{c,u,v} w[o, c, u, v] · x[g, c, s·i − p + u, s·j − p + v]`; the output
//!   `(C_out, G·H_o·W_o)` is again channel-major, the next layer's input as it is;
//! - `X` is built and multiplied in blocks of whole output rows (at most [`BLOCK_VALUES`] values of
//!   `X`, so it stays in the core's cache), the element-wise epilogue applied to each value as it is
//!   stored: conv bias (added after the sum, as PyTorch does), eval-mode batch normalisation
//!   `y·α + β'` ([`BatchNorm2d`]) and ReLU.
//!
//! The products use the kernels of [`super::gemm`] (AVX-512 or AVX2 + FMA, the same bits; the
//! crate's generic gemm on other CPUs), sequentially: the parallelism is over groups (see the
//! caller). Block boundaries depend only on the layer shapes and `G`, so a group's result is the
//! same whichever thread computes it.

use super::gemm::{multiply, pack_weights, Epilogue, Kernel};
use crate::cnn::conv::ConvShape;
use crate::cnn::{BatchNorm2d, Conv2d};
use crate::core::error::{Error, Result};
use crate::core::tensor::StateDict;

/// Upper bound on the im2col values built per product (256 Ki f32 = 1 MiB).
pub(crate) const BLOCK_VALUES: usize = 1 << 18;

/// One `Conv2d → [BatchNorm2d] → [ReLU]` block.
#[derive(Debug, Clone)]
pub(crate) struct Block {
    conv: Conv2d<f32>,
    bn: Option<BatchNorm2d<f32>>,
    relu: bool,
    /// The product's kernel and the weights packed for it.
    kernel: Kernel,
    packed: Vec<f32>,
}

/// Where a block's tensors are in a state dict and what it does.
pub(crate) struct BlockSpec {
    /// Index of the convolution in the `features` Sequential (`features.{conv}.weight`).
    pub conv: usize,
    /// `C_in`, `C_out`.
    pub channels: (usize, usize),
    /// Kernel size, stride, padding.
    pub shape: (usize, usize, usize),
    /// The convolution has a bias.
    pub bias: bool,
    /// A `BatchNorm2d(affine=False)` follows, at index `conv + 1`.
    pub bn: bool,
    /// A ReLU follows.
    pub relu: bool,
}

impl Block {
    /// Loads the block's tensors (`features.{i}.weight`, `.bias`, `features.{i+1}.running_mean`,
    /// `.running_var`), refusing missing, mis-shaped and non-finite tensors by name.
    pub(crate) fn load(sd: &StateDict, spec: &BlockSpec) -> Result<Block> {
        let (k, s, p) = spec.shape;
        let prefix = format!("features.{}", spec.conv);
        let conv = Conv2d::load(sd, &prefix, spec.channels.0, spec.channels.1, ConvShape::square(k, s, p), spec.bias)?;
        let bn = if spec.bn {
            Some(BatchNorm2d::load(sd, &format!("features.{}", spec.conv + 1), spec.channels.1, false)?)
        } else {
            None
        };
        let kernel = Kernel::current();
        let k = conv.weight.len() / conv.outputs.max(1);
        let packed = pack_weights(kernel, &conv.weight, conv.outputs, k);
        Ok(Block { conv, bn, relu: spec.relu, kernel, packed })
    }
}

/// The activations of a group of patches, channel-major `(C, G, H, W)`.
#[derive(Debug, Clone, Default)]
pub(crate) struct GroupMaps {
    pub channels: usize,
    pub group: usize,
    pub height: usize,
    pub width: usize,
    pub data: Vec<f32>,
}

impl GroupMaps {
    /// Values per channel row, `G·H·W`.
    pub(crate) fn row_len(&self) -> usize {
        self.group * self.height * self.width
    }
}

/// Reusable buffers of one worker.
#[derive(Default)]
pub(crate) struct Scratch {
    cols: Vec<f32>,
    /// Activation buffers for reuse (at most [`SPARES`]).
    spares: Vec<Vec<f32>>,
}

/// Buffers a worker keeps: a block's input and output, and the patches of the next group.
const SPARES: usize = 3;

impl Scratch {
    /// Hands a finished activation buffer back for reuse.
    pub(crate) fn recycle(&mut self, buffer: Vec<f32>) {
        self.spares.push(buffer);
        if self.spares.len() > SPARES {
            let smallest = (0..self.spares.len()).min_by_key(|&i| self.spares[i].capacity()).unwrap_or(0);
            self.spares.swap_remove(smallest);
        }
    }

    /// The largest spare buffer (empty when there is none), cleared.
    pub(crate) fn take(&mut self) -> Vec<f32> {
        let largest = (0..self.spares.len()).max_by_key(|&i| self.spares[i].capacity());
        let mut v = largest.map(|i| self.spares.swap_remove(i)).unwrap_or_default();
        v.clear();
        v
    }
}

/// Runs `blocks` in order on `x` (consumed; its buffer is recycled).
pub(crate) fn run(blocks: &[Block], mut x: GroupMaps, scratch: &mut Scratch) -> Result<GroupMaps> {
    for b in blocks {
        let y = forward(b, &x, scratch)?;
        scratch.recycle(std::mem::take(&mut x.data));
        x = y;
    }
    Ok(x)
}

/// One block on a group (see the module docs).
fn forward(b: &Block, x: &GroupMaps, scratch: &mut Scratch) -> Result<GroupMaps> {
    let conv = &b.conv;
    if x.channels != conv.inputs {
        return Err(Error::invalid(
            "patch network input",
            format!("{} channels, expected {}", x.channels, conv.inputs),
        ));
    }
    let (ho, wo) = conv.shape.output_size(x.height, x.width).ok_or_else(|| {
        Error::invalid("patch network input", format!("{}×{} maps are smaller than the kernel", x.height, x.width))
    })?;
    let (m, k) = (conv.outputs, conv.weight.len() / conv.outputs.max(1));
    let total = x.group * ho * wo;
    let mut data = scratch.take();
    data.resize(m * total, 0.0);
    let out_rows = x.group * ho;
    let rows_per_block = (BLOCK_VALUES / (k * wo).max(1)).clamp(1, out_rows.max(1));
    let mut r0 = 0;
    while r0 < out_rows {
        let rows = rows_per_block.min(out_rows - r0);
        let cols = rows * wo;
        let nr = b.kernel.panel(cols);
        let len = cols.div_ceil(nr) * k * nr;
        // Not cleared: im2col writes every column of the block; the padding columns of the last
        // panel only feed products that are not stored.
        if scratch.cols.len() < len {
            scratch.cols.resize(len, 0.0);
        }
        im2col(conv, x, ho, wo, r0, rows, nr, &mut scratch.cols);
        let col0 = r0 * wo;
        let epi = Epilogue {
            bias: b.conv.bias.as_deref(),
            affine: b.bn.as_ref().map(|bn| (&bn.scale[..], &bn.shift[..])),
            relu: b.relu,
        };
        multiply(&epi, b.kernel, &b.packed, m, k, &scratch.cols[..len], cols, &mut data, total, col0);
        r0 += rows;
    }
    Ok(GroupMaps { channels: m, group: x.group, height: ho, width: wo, data })
}

/// Fills `out` with the im2col matrix (`K × rows·W_o`) of the output rows `r0..r0 + rows` of the
/// group (output row `(g, i)` is flattened as `g·H_o + i`), in panels of `nr` columns:
/// element `(r, j)` at `((j / nr)·K + r)·nr + j % nr` (`nr = cols`: plain row-major). Columns past
/// the end of the last panel are not written.
#[allow(clippy::too_many_arguments)]
fn im2col(conv: &Conv2d<f32>, x: &GroupMaps, ho: usize, wo: usize, r0: usize, rows: usize, nr: usize, out: &mut [f32]) {
    let ConvShape { kernel: (kh, kw), stride: (sh, sw), padding: (ph, pw), .. } = conv.shape;
    let (h, w) = (x.height, x.width);
    let k = conv.inputs * kh * kw;
    let plane = h * w;
    let row_len = x.row_len();
    if (kh, kw) == (h, w) && (ph, pw) == (0, 0) {
        // A kernel as large as the map (the 8 × 8 heads): column g is image g's C·H·W values.
        for t in 0..rows {
            let g = r0 + t;
            let base = (t / nr) * k * nr + t % nr;
            for c in 0..conv.inputs {
                let src = &x.data[c * row_len + g * plane..][..plane];
                for (p, &v) in src.iter().enumerate() {
                    out[base + (c * plane + p) * nr] = v;
                }
            }
        }
        return;
    }
    // Per output row of the block: its image's offset in a channel row, and its first input row.
    let origin: Vec<(usize, isize)> =
        (r0..r0 + rows).map(|q| ((q / ho) * plane, ((q % ho) * sh) as isize - ph as isize)).collect();
    for c in 0..conv.inputs {
        let channel = &x.data[c * row_len..(c + 1) * row_len];
        for u in 0..kh {
            // Per output row: the input row it reads for this u, if inside the map.
            for (t, &(image, top)) in origin.iter().enumerate() {
                let iy = top + u as isize;
                let src = (iy >= 0 && iy < h as isize).then(|| &channel[image + iy as usize * w..][..w]);
                let j0 = t * wo;
                for v in 0..kw {
                    let r = (c * kh + u) * kw + v;
                    let x_off = v as isize - pw as isize;
                    if j0 % nr + wo > nr {
                        // A row that straddles two panels (widths that do not divide them).
                        for j in 0..wo {
                            let jj = j0 + j;
                            out[((jj / nr) * k + r) * nr + jj % nr] = source(src, j, sw, x_off);
                        }
                        continue;
                    }
                    let start = ((j0 / nr) * k + r) * nr + j0 % nr;
                    let dst = &mut out[start..start + wo];
                    match (src, wo) {
                        (None, _) => dst.fill(0.0),
                        (Some(s), 32) => fill_row::<32>(dst, s, sw, x_off),
                        (Some(s), 16) => fill_row::<16>(dst, s, sw, x_off),
                        (Some(s), 8) => fill_row::<8>(dst, s, sw, x_off),
                        (Some(_), _) => {
                            for (j, d) in dst.iter_mut().enumerate() {
                                *d = source(src, j, sw, x_off);
                            }
                        }
                    }
                }
            }
        }
    }
}

/// Input value of output column `j` (`0` outside the row or when there is no row).
#[inline(always)]
fn source(src: Option<&[f32]>, j: usize, stride: usize, x_off: isize) -> f32 {
    let ix = (j * stride) as isize + x_off;
    match src {
        Some(s) if ix >= 0 && (ix as usize) < s.len() => s[ix as usize],
        _ => 0.0,
    }
}

/// `dst[j] = src[stride·j + x_off]` for `j < N` (0 outside `src`), with `N` known so that the
/// copy compiles to a few vector moves.
#[inline(always)]
fn fill_row<const N: usize>(dst: &mut [f32], src: &[f32], stride: usize, x_off: isize) {
    let dst: &mut [f32; N] = dst.try_into().expect("a row of N values");
    // The 3 × 3, padding-1 layers: shifted copies (stride 1) and deinterleaved ones (stride 2) of
    // whole input rows, written with constant lengths so that they compile to vector moves.
    match (stride, x_off, src.len()) {
        (1, 0, w) if w >= N => dst.copy_from_slice(&src[..N]),
        (1, -1, w) if w == N => {
            dst[0] = 0.0;
            dst[1..].copy_from_slice(&src[..N - 1]);
        }
        (1, 1, w) if w == N => {
            dst[..N - 1].copy_from_slice(&src[1..]);
            dst[N - 1] = 0.0;
        }
        (2, 0, w) if w == 2 * N => (0..N).for_each(|j| dst[j] = src[2 * j]),
        (2, 1, w) if w == 2 * N => (0..N).for_each(|j| dst[j] = src[2 * j + 1]),
        (2, -1, w) if w == 2 * N => {
            dst[0] = 0.0;
            (1..N).for_each(|j| dst[j] = src[2 * j - 1]);
        }
        _ => {
            for (j, d) in dst.iter_mut().enumerate() {
                *d = source(Some(src), j, stride, x_off);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cnn::Maps;
    use crate::core::tensor::Tensor;

    /// A group through one block equals the crate's per-image `Conv2d` + `BatchNorm2d` + ReLU.
    #[test]
    fn group_block_equals_per_image_layers() {
        let mut sd = StateDict::new("test");
        let (ci, co) = (3, 5);
        let w: Vec<f64> = (0..co * ci * 9).map(|i| ((i * 37 % 23) as f64 - 11.0) / 17.0).collect();
        sd.tensors.insert("features.0.weight".into(), Tensor::new(vec![co, ci, 3, 3], w));
        sd.tensors.insert("features.0.bias".into(), Tensor::new(vec![co], (0..co).map(|i| i as f64 * 0.1).collect()));
        sd.tensors.insert("features.1.running_mean".into(), Tensor::new(vec![co], vec![0.1, -0.2, 0.3, 0.0, 0.5]));
        sd.tensors.insert("features.1.running_var".into(), Tensor::new(vec![co], vec![1.0, 2.0, 0.5, 1.5, 0.25]));
        for (stride, pad) in [(1, 1), (2, 1), (1, 0)] {
            let spec =
                BlockSpec { conv: 0, channels: (ci, co), shape: (3, stride, pad), bias: true, bn: true, relu: true };
            let block = Block::load(&sd, &spec).unwrap();
            let (g, h, wd) = (4, 7, 6);
            let nchw: Vec<f32> = (0..g * ci * h * wd).map(|i| ((i * 7919 % 101) as f32 - 50.0) / 25.0).collect();
            let maps = Maps::from_vec(g, ci, h, wd, nchw.clone()).unwrap();
            let mut want = block.conv.forward(&maps).unwrap();
            block.bn.as_ref().unwrap().forward(&mut want).unwrap();
            want.relu();
            // NCHW → CGHW.
            let mut cghw = vec![0.0; nchw.len()];
            for n in 0..g {
                for c in 0..ci {
                    let src = &nchw[(n * ci + c) * h * wd..][..h * wd];
                    cghw[(c * g + n) * h * wd..][..h * wd].copy_from_slice(src);
                }
            }
            let x = GroupMaps { channels: ci, group: g, height: h, width: wd, data: cghw };
            let got = run(std::slice::from_ref(&block), x, &mut Scratch::default()).unwrap();
            assert_eq!((got.height, got.width), (want.height, want.width));
            for n in 0..g {
                for o in 0..co {
                    for p in 0..got.height * got.width {
                        let a = got.data[(o * g + n) * got.height * got.width + p];
                        let b = want.plane(n, o)[p];
                        assert!((a - b).abs() <= 1e-5 * (1.0 + b.abs()), "stride {stride} pad {pad}: {a} vs {b}");
                    }
                }
            }
        }
    }
}
