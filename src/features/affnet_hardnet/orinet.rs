//! OriNet with kornia's `LAFOrienter(32, angle_detector=OriNet)`: a learned orientation per LAF,
//! predicted on the LAF's own `32 × 32` patch.
//!
//! **Network** (`features` Sequential of the published `OriNet.pth`):
//! `(G, 1, 32, 32)` standardised patches → the shared body with widths 16, 32, 64
//! (`patchnet`; `(G, 64, 8, 8)`) → `Dropout(0.25)` (identity in eval) →
//! `Conv2d(64, 2, 8, padding=1, bias=True)` (index 19; `(G, 2, 3, 3)`: the padding makes the
//! `8 × 8` kernel fit 3 × 3 times) → `Tanh` → `AdaptiveAvgPool2d(1)` (the mean of the nine values,
//! summed row by row and divided by 3 twice, as PyTorch's kernel does) → `(x, y)` →
//! angle `φ = atan2(x + 1e-8, y + 1e-8)` in radians.
//!
//! **LAF update** (`LAFOrienter.forward`): with `θ = get_laf_orientation(L)` in degrees,
//! `L' = set_laf_orientation(L, rad2deg(φ) + θ)`, i.e. `A' = A·R(rad2deg(φ) + θ − θ)` with
//! `R(α) = [[cos α, sin α], [−sin α, cos α]]`: the LAF turns by `φ` about its centre; its region,
//! centre and scale are kept. The patch is sampled through `L` itself (not its upright frame), so
//! `φ` is relative to `L`'s current orientation, which AffNet kept from the detector.

use super::affnet::check_patches;
use super::frames::{orientation_deg, rad2deg, set_orientation};
use super::patchnet::{body, map_groups, standardized, PATCH_LEN};
use super::stack::{run, Block, BlockSpec, Scratch};
use crate::core::error::Result;
use crate::core::tensor::StateDict;
use crate::features::laf::Laf;
use crate::features::sift::kornia::patches::PatchSampler;
use crate::io::torch::read_torch_checkpoint;

/// kornia's file name of the published weights (torch hub caches them under it).
pub const ORINET_FILE: &str = "OriNet.pth";

/// The OriNet network (eval mode).
#[derive(Debug, Clone)]
pub struct OriNet {
    body: Vec<Block>,
    head: Block,
}

impl OriNet {
    /// Builds the network from a state dict with the published keys (as AffNet's, with
    /// `features.19.weight` `(2, 64, 8, 8)` and `features.19.bias` `(2,)`); other keys are ignored
    /// (kornia loads with `strict=False`).
    pub fn from_state_dict(sd: &StateDict) -> Result<OriNet> {
        let body = body(sd, [16, 32, 64])?;
        let head = Block::load(
            sd,
            &BlockSpec { conv: 19, channels: (64, 2), shape: (8, 1, 1), bias: true, bn: false, relu: false },
        )?;
        Ok(OriNet { body, head })
    }

    /// Reads a torch checkpoint (such as the published `OriNet.pth`) held in memory; `source`
    /// names it in errors.
    pub fn from_checkpoint(bytes: &[u8], source: &str) -> Result<OriNet> {
        OriNet::from_state_dict(&read_torch_checkpoint(bytes, source)?)
    }

    /// The angle `φ` (radians, `(−π, π]`) of each of `N` row-major `32 × 32` patches.
    pub fn forward(&self, patches: &[f32]) -> Result<Vec<f32>> {
        check_patches(patches)?;
        let n = patches.len() / PATCH_LEN;
        map_groups(n, 1, |items, out, scratch| {
            let p = patches[items.start * PATCH_LEN..items.end * PATCH_LEN].to_vec();
            out.copy_from_slice(&self.forward_group(p, scratch)?);
            Ok(())
        })
    }

    fn forward_group(&self, patches: Vec<f32>, scratch: &mut Scratch) -> Result<Vec<f32>> {
        let x = run(&self.body, standardized(patches)?, scratch)?;
        let y = run(std::slice::from_ref(&self.head), x, scratch)?;
        // (2, G, 3, 3): tanh, then the mean of each 3 × 3 map.
        let (g, p) = (y.group, y.height * y.width);
        let pool = |c: usize, i: usize| {
            let s: f32 = y.data[(c * g + i) * p..(c * g + i + 1) * p].iter().map(|v| v.tanh()).sum();
            s / y.height as f32 / y.width as f32
        };
        let out = (0..g).map(|i| (pool(0, i) + 1e-8).atan2(pool(1, i) + 1e-8)).collect();
        scratch.recycle(y.data);
        Ok(out)
    }

    /// The LAF update (see the module docs) of every LAF in `lafs`, patches from `sampler`.
    pub(crate) fn orient(&self, sampler: &PatchSampler<'_>, lafs: &[Laf<f32>]) -> Result<Vec<Laf<f32>>> {
        map_groups(lafs.len(), 1, |items, out, scratch| {
            let lafs = &lafs[items];
            let mut patches = scratch.take();
            patches.resize(lafs.len() * PATCH_LEN, 0.0);
            for (l, p) in lafs.iter().zip(patches.chunks_exact_mut(PATCH_LEN)) {
                sampler.extract(l, p);
            }
            let phi = self.forward_group(patches, scratch)?;
            for ((o, l), &a) in out.iter_mut().zip(lafs).zip(&phi) {
                *o = turn(l, a);
            }
            Ok(())
        })
    }
}

/// `set_laf_orientation(l, rad2deg(φ) + get_laf_orientation(l))`.
pub(crate) fn turn(l: &Laf<f32>, phi: f32) -> Laf<f32> {
    set_orientation(l, rad2deg(phi) + orientation_deg(l))
}
