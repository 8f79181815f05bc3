//! AffNet (kornia's `LAFAffNetShapeEstimator`): a learned affine shape per LAF, predicted on the
//! LAF's `32 × 32` patch sampled through its upright frame.
//!
//! **Network** (`features` Sequential of the published `AffNet.pth`):
//! `(G, 1, 32, 32)` standardised patches → the shared body with widths 16, 32, 64
//! (`patchnet`; `(G, 64, 8, 8)`) → `Dropout(0.25)` (identity in eval) →
//! `Conv2d(64, 3, 8, padding=0, bias=True)` (index 19; `(G, 3, 1, 1)`) → `Tanh` →
//! `AdaptiveAvgPool2d(1)` (the identity on `1 × 1` maps) → `xy = (x₀, x₁, x₂) ∈ (−1, 1)³`.
//!
//! **LAF update** of an input LAF `L = [A | c]` (kornia 0.9.2 with `preserve_orientation=True`, as
//! OpenGlue constructs it):
//! 1. frame `F = make_upright(L)` (orientation 0, same region); its patch feeds the network;
//! 2. shape in the patch frame `S = [[1 + x₀, 0], [x₁, 1 + x₂]]`; image shape
//!    `A' = (F / scale(F))·S` (`scale(M) = sqrt(|det M + 1e-10|)`);
//! 3. if `[A' | c]` is a valid LAF (finite, `det ≠ 0`): `make_upright(A')`, rescaled by
//!    `scale(L) / scale(A')` and turned to `L`'s orientation `atan2(a01, a00)`; otherwise `L`.
//!
//! So the centre, the scale and the orientation of `L` are kept and only the shape (the ratio
//! and direction of the ellipse's axes) is AffNet's. An input LAF that is not valid comes back as
//! it is.

use super::frames::{compose_with_frame, finalize_preserving, is_valid, make_upright};
use super::patchnet::{body, map_groups, standardized, PATCH_LEN};
use super::stack::{run, Block, BlockSpec, Scratch};
use crate::core::error::{Error, Result};
use crate::core::tensor::StateDict;
use crate::features::laf::Laf;
use crate::features::sift::kornia::patches::PatchSampler;
use crate::io::torch::read_torch_checkpoint;

/// kornia's file name of the published weights (torch hub caches them under it).
pub const AFFNET_FILE: &str = "AffNet.pth";

/// The AffNet network (eval mode).
#[derive(Debug, Clone)]
pub struct AffNet {
    body: Vec<Block>,
    head: Block,
}

impl AffNet {
    /// Builds the network from a state dict with the published keys (`features.{0,3,…,15}.weight`,
    /// `features.{1,4,…,16}.running_mean` / `running_var`, `features.19.weight` `(3, 64, 8, 8)`,
    /// `features.19.bias`); other keys are ignored, as kornia's `strict=False` load does.
    pub fn from_state_dict(sd: &StateDict) -> Result<AffNet> {
        let body = body(sd, [16, 32, 64])?;
        let head = Block::load(
            sd,
            &BlockSpec { conv: 19, channels: (64, 3), shape: (8, 1, 0), bias: true, bn: false, relu: false },
        )?;
        Ok(AffNet { body, head })
    }

    /// Reads a torch checkpoint (`{'state_dict': …}`, such as the published `AffNet.pth`) held in
    /// memory; `source` names it in errors.
    pub fn from_checkpoint(bytes: &[u8], source: &str) -> Result<AffNet> {
        AffNet::from_state_dict(&read_torch_checkpoint(bytes, source)?)
    }

    /// The network's outputs `(x₀, x₁, x₂)` for `N` row-major `32 × 32` patches (`N·1024` values).
    pub fn forward(&self, patches: &[f32]) -> Result<Vec<[f32; 3]>> {
        check_patches(patches)?;
        let n = patches.len() / PATCH_LEN;
        map_groups(n, 1, |items, out, scratch| {
            let p = patches[items.start * PATCH_LEN..items.end * PATCH_LEN].to_vec();
            out.copy_from_slice(&self.forward_group(p, scratch)?);
            Ok(())
        })
    }

    /// One group of patches (row-major, consumed) through the network.
    fn forward_group(&self, patches: Vec<f32>, scratch: &mut Scratch) -> Result<Vec<[f32; 3]>> {
        let x = run(&self.body, standardized(patches)?, scratch)?;
        let y = run(std::slice::from_ref(&self.head), x, scratch)?;
        // (3, G, 1, 1): tanh, then the 1 × 1 average pool, which changes nothing.
        let g = y.group;
        let out = (0..g).map(|i| [y.data[i].tanh(), y.data[g + i].tanh(), y.data[2 * g + i].tanh()]).collect();
        scratch.recycle(y.data);
        Ok(out)
    }

    /// The LAF update (see the module docs) of every LAF in `lafs`, patches from `sampler`.
    pub(crate) fn adapt(&self, sampler: &PatchSampler<'_>, lafs: &[Laf<f32>]) -> Result<Vec<Laf<f32>>> {
        map_groups(lafs.len(), 1, |items, out, scratch| {
            let lafs = &lafs[items];
            let frames: Vec<Laf<f32>> = lafs.iter().map(|l| make_upright(&sanitized(l))).collect();
            let mut patches = scratch.take();
            patches.resize(frames.len() * PATCH_LEN, 0.0);
            for (f, p) in frames.iter().zip(patches.chunks_exact_mut(PATCH_LEN)) {
                sampler.extract(f, p);
            }
            let xy = self.forward_group(patches, scratch)?;
            for (((o, l), f), x) in out.iter_mut().zip(lafs).zip(&frames).zip(&xy) {
                *o = update(l, f, x);
            }
            Ok(())
        })
    }
}

/// Steps 2–3 of the LAF update for input `l`, its frame `f` and the network output `x`.
pub(crate) fn update(l: &Laf<f32>, f: &Laf<f32>, x: &[f32; 3]) -> Laf<f32> {
    let shape = [[1.0 + x[0], 0.0 * x[0]], [x[1], 1.0 + x[2]]];
    let candidate = compose_with_frame(&shape, [l[0][2], l[1][2]], f);
    finalize_preserving(&candidate, l)
}

/// kornia's `_sanitize_laf`: a LAF that is not valid becomes the unit frame at its centre (a
/// non-finite centre coordinate becoming 0), so that its patch can be sampled.
pub(crate) fn sanitized(l: &Laf<f32>) -> Laf<f32> {
    if is_valid(l) {
        return *l;
    }
    let c = |v: f32| if v.is_finite() { v } else { 0.0 };
    [[1.0, 0.0, c(l[0][2])], [0.0, 1.0, c(l[1][2])]]
}

/// `patches` must hold whole `32 × 32` patches.
pub(crate) fn check_patches(patches: &[f32]) -> Result<()> {
    if !patches.len().is_multiple_of(PATCH_LEN) {
        return Err(Error::invalid(
            "patches",
            format!("{} values, expected a multiple of 32 × 32 = {PATCH_LEN}", patches.len()),
        ));
    }
    Ok(())
}
