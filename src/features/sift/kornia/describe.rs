//! `SIFTDescriptor(41, num_ang_bins=8, num_spatial_bins=4, rootsift, clipval=0.2)` of a 41×41
//! patch sampled with the oriented LAF.
//!
//! 1. Central differences on the replicate-padded patch, `g_x = (P[i, j+1] − P[i, j−1])/2`,
//!    `g_y = (P[i+1, j] − P[i−1, j])/2`; magnitude and angle as in [`super::orient`] with
//!    `eps = 1e-10`; the magnitude is weighted by kornia's 41×41 Gaussian (σ = 41/√2).
//! 2. Angle bins: `o = 8θ/(2π)` (θ ∈ [π, 3π]), bin `⌊o⌋ mod 8` gets `(1 − frac)·m`, the next bin
//!    `frac·m`.
//! 3. Spatial pooling per angle bin: a 17×17 triangular kernel
//!    `k(i, j) = t_i t_j / 8.5²`, `t_i = 8.5 − |i − 8|`, at stride 10 with zero padding 3, giving
//!    4×4 cells: cell `(cy, cx)` = `Σ k(a, b)·map[10cy + a − 3, 10cx + b − 3]`.
//! 4. Layout: kornia's angle-major `d[a·16 + cy·4 + cx]` (`convert_sift_descriptor_layout` gives
//!    OpenCV's order; OpenGlue keeps kornia's).
//! 5. `d/‖d‖₂` (`max(‖d‖, 1e-12)`; an all-zero vector stays zero), clip to `[0, 0.2]`, `d/‖d‖₂`;
//!    RootSIFT: `√(d/max(‖d‖₁, 1e-12) + 1e-10)` (so a flat patch gives 1e-5 in every entry).

use crate::features::sift::kornia::orient::{gradients, magnitude_orientation};
use crate::features::sift::kornia::pyramid::gaussian_kernel2d_f32;

/// Patch size of the descriptor.
pub const PATCH: usize = 41;
/// Descriptor width.
pub const DIM: usize = 128;
const ANG: usize = 8;
const CELLS: usize = 4;
const KSIZE: usize = 17;
const STRIDE: usize = 10;
const PAD: usize = 3;

/// kornia's `get_sift_pooling_kernel(17)`, row-major.
pub fn pooling_kernel() -> Vec<f32> {
    let ks2 = KSIZE as f32 / 2.0;
    let t: Vec<f32> = (0..KSIZE).map(|i| ks2 - ((i as f32 + 0.5) - ks2).abs()).collect();
    let mut k = Vec::with_capacity(KSIZE * KSIZE);
    for &a in &t {
        for &b in &t {
            k.push(a * b / (ks2 * ks2));
        }
    }
    k
}

/// Reusable descriptor state (weighting window, pooling kernel).
pub struct Describer {
    gk: Vec<f32>,
    pk: Vec<f32>,
    rootsift: bool,
}

impl Describer {
    /// `SIFTDescriptor(41)`'s weighting window and pooling kernel; RootSIFT output when `rootsift`,
    /// else kornia's clipped L2-normalised SIFT.
    pub fn new(rootsift: bool) -> Describer {
        let sigma = (PATCH as f64 / 2f64.sqrt()) as f32;
        Describer { gk: gaussian_kernel2d_f32(PATCH, sigma), pk: pooling_kernel(), rootsift }
    }

    /// The descriptor of a 41×41 patch into `out` (128 values).
    pub fn describe(&self, patch: &[f32], out: &mut [f32]) {
        let n = PATCH;
        let two_pi = std::f64::consts::TAU as f32;
        let (gx, gy) = gradients(patch, n, false);
        // Per pixel, its votes for all 8 angle bins (two non-zero): the 8 angle maps interleaved,
        // so that the pooling below runs the 8 bins as the 8 lanes of one vector. Each lane adds
        // the same terms in the same (ky, kx) order as a per-bin loop would (the zero votes too),
        // so the result is the per-bin pooling's, bit for bit.
        let mut votes = vec![[0f32; ANG]; n * n];
        for k in 0..n * n {
            let (mag, ori) = magnitude_orientation(gx[k], gy[k], 1e-10);
            let mag = mag * self.gk[k];
            let o = (ANG as f32 * ori) / two_pi;
            let f = o.floor();
            let frac = o - f;
            // f is an integer (or NaN, which `as` maps to 0 either way): integer modulo.
            let b0 = (f as i64).rem_euclid(ANG as i64) as usize;
            votes[k][b0] = (1.0 - frac) * mag;
            votes[k][(b0 + 1) % ANG] = frac * mag;
        }
        let mut cells = [[0f32; ANG]; CELLS * CELLS];
        pool_cells(&votes, &self.pk, &mut cells);
        for a in 0..ANG {
            for (c, cell) in cells.iter().enumerate() {
                out[a * CELLS * CELLS + c] = cell[a];
            }
        }
        l2_normalise(&mut out[..DIM]);
        out[..DIM].iter_mut().for_each(|v| *v = v.clamp(0.0, 0.2));
        l2_normalise(&mut out[..DIM]);
        if self.rootsift {
            let l1: f32 = out[..DIM].iter().map(|v| v.abs()).sum();
            let l1 = l1.max(1e-12);
            out[..DIM].iter_mut().for_each(|v| *v = (*v / l1 + 1e-10).sqrt());
        }
    }
}

crate::core::simd::multiversion! {
    /// Step 3 for all angle bins at once: `cells[cy·4 + cx][a] = Σ_{ky, kx} k(ky, kx)·votes[y, x][a]`
    /// with `y = 10cy + ky − 3`, `x = 10cx + kx − 3` inside the patch, summed in (ky, kx) order.
    fn pool_cells(votes: &[[f32; ANG]], pk: &[f32], cells: &mut [[f32; ANG]; CELLS * CELLS]) {
        let n = PATCH as isize;
        for cy in 0..CELLS {
            for cx in 0..CELLS {
                let mut acc = [0f32; ANG];
                for ky in 0..KSIZE {
                    let y = (STRIDE * cy + ky) as isize - PAD as isize;
                    if y < 0 || y >= n {
                        continue;
                    }
                    let krow = &pk[ky * KSIZE..(ky + 1) * KSIZE];
                    for (kx, &kv) in krow.iter().enumerate() {
                        let x = (STRIDE * cx + kx) as isize - PAD as isize;
                        if x >= 0 && x < n {
                            let v = &votes[(y * n + x) as usize];
                            for a in 0..ANG {
                                acc[a] += kv * v[a];
                            }
                        }
                    }
                }
                cells[cy * CELLS + cx] = acc;
            }
        }
    }
}

/// kornia's `_l2_normalize`: zero stays zero, else `x / max(‖x‖₂, 1e-12)`.
fn l2_normalise(d: &mut [f32]) {
    if d.iter().all(|&v| v == 0.0) {
        return;
    }
    let n = d.iter().map(|v| v * v).sum::<f32>().sqrt().max(1e-12);
    d.iter_mut().for_each(|v| *v /= n);
}
