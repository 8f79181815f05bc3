//! HardNet: a learned 128-D descriptor of a LAF's `32 × 32` patch.
//!
//! **Network** (`features` Sequential of the published `checkpoint_liberty_with_aug.pth`):
//! `(G, 1, 32, 32)` standardised patches → the shared body with widths 32, 64, 128
//! (`patchnet`; `(G, 128, 8, 8)`) → `Dropout(0.3)` (identity in eval) →
//! `Conv2d(128, 128, 8, bias=False)` (index 19; `(G, 128, 1, 1)`) →
//! `BatchNorm2d(128, affine=False)` (index 20, no ReLU) → flatten to `(G, 128)` →
//! `d / max(‖d‖₂, 1e-12)` (kornia's `_l2_normalize`; an all-zero vector stays zero).
//!
//! About 39 M multiply-adds per patch (80 G for 2048 patches), almost all in the `3 × 3` layers.

use super::affnet::check_patches;
use super::patchnet::{body, map_groups, standardized, PATCH_LEN};
use super::stack::{run, Block, BlockSpec, Scratch};
use crate::core::error::Result;
use crate::core::tensor::StateDict;
use crate::features::laf::Laf;
use crate::features::sift::kornia::patches::PatchSampler;
use crate::io::torch::read_torch_checkpoint;

/// kornia's file name of the published weights, HardNet trained on Liberty with augmentation
/// (torch hub caches them under it).
pub const HARDNET_FILE: &str = "checkpoint_liberty_with_aug.pth";

/// Descriptor width.
pub const HARDNET_DIM: usize = 128;

/// The HardNet network (eval mode).
#[derive(Debug, Clone)]
pub struct HardNet {
    body: Vec<Block>,
    head: Block,
}

impl HardNet {
    /// Builds the network from a state dict with the published keys (`features.{0,3,…,15}.weight`,
    /// `features.{1,4,…,16}` and `features.20` `running_mean` / `running_var`,
    /// `features.19.weight` `(128, 128, 8, 8)`); other keys are ignored.
    pub fn from_state_dict(sd: &StateDict) -> Result<HardNet> {
        let body = body(sd, [32, 64, 128])?;
        let head = Block::load(
            sd,
            &BlockSpec { conv: 19, channels: (128, 128), shape: (8, 1, 0), bias: false, bn: true, relu: false },
        )?;
        Ok(HardNet { body, head })
    }

    /// Reads a torch checkpoint (such as the published `checkpoint_liberty_with_aug.pth`) held in
    /// memory; `source` names it in errors.
    pub fn from_checkpoint(bytes: &[u8], source: &str) -> Result<HardNet> {
        HardNet::from_state_dict(&read_torch_checkpoint(bytes, source)?)
    }

    /// Row-major `(N, 128)` unit descriptors of `N` row-major `32 × 32` patches.
    pub fn forward(&self, patches: &[f32]) -> Result<Vec<f32>> {
        check_patches(patches)?;
        let n = patches.len() / PATCH_LEN;
        map_groups(n, HARDNET_DIM, |items, out, scratch| {
            let p = patches[items.start * PATCH_LEN..items.end * PATCH_LEN].to_vec();
            self.forward_group(p, out, scratch)
        })
    }

    /// One group (row-major patches, consumed) into `out` (`G × 128`).
    fn forward_group(&self, patches: Vec<f32>, out: &mut [f32], scratch: &mut Scratch) -> Result<()> {
        let x = run(&self.body, standardized(patches)?, scratch)?;
        let y = run(std::slice::from_ref(&self.head), x, scratch)?;
        // (128, G, 1, 1) → (G, 128).
        let g = y.group;
        for (i, d) in out.chunks_exact_mut(HARDNET_DIM).enumerate() {
            for (c, v) in d.iter_mut().enumerate() {
                *v = y.data[c * g + i];
            }
            let norm = d.iter().map(|v| v * v).sum::<f32>().sqrt();
            if d.iter().any(|&v| v != 0.0) {
                let div = norm.max(1e-12);
                d.iter_mut().for_each(|v| *v /= div);
            }
        }
        scratch.recycle(y.data);
        Ok(())
    }

    /// The descriptors of `lafs`' patches from `sampler`, row-major `(N, 128)`.
    pub(crate) fn describe(&self, sampler: &PatchSampler<'_>, lafs: &[Laf<f32>]) -> Result<Vec<f32>> {
        map_groups(lafs.len(), HARDNET_DIM, |items, out, scratch| {
            let lafs = &lafs[items];
            let mut patches = scratch.take();
            patches.resize(lafs.len() * PATCH_LEN, 0.0);
            for (l, p) in lafs.iter().zip(patches.chunks_exact_mut(PATCH_LEN)) {
                sampler.extract(l, p);
            }
            self.forward_group(patches, out, scratch)
        })
    }
}
