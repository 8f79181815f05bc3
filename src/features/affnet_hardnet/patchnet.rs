//! What the three patch networks share: their `features` body (six `3 × 3` convolution blocks on a
//! `32 × 32` patch), kornia's input standardisation and the grouping of patches into work units.

use std::cell::RefCell;
use std::ops::Range;
use std::sync::Mutex;

use super::stack::{Block, BlockSpec, GroupMaps, Scratch};
use crate::cnn::{standardize_each, Maps};
use crate::core::error::{Error, Result};
use crate::core::parallel::{for_each_unit, SharedMut};
use crate::core::tensor::StateDict;

/// Side of the patches all three networks take (kornia's `PS = 32` for AffNet, `LAFOrienter(32)`
/// and HardNet).
pub const PATCH_SIZE: usize = 32;

/// Values per patch, `32 · 32`.
pub const PATCH_LEN: usize = PATCH_SIZE * PATCH_SIZE;

/// Patches per work unit. Fixed, so that the units (and every result) do not depend on the thread
/// count; 32 patches make the `8 × 8` layers' products 2048 columns wide.
pub const GROUP: usize = 32;

/// The `features` body of AffNet, OriNet (`widths = [16, 32, 64]`) and HardNet (`[32, 64, 128]`):
/// Sequential indices 0–17, i.e. `Conv2d(c_in, c_out, 3, stride, padding=1, bias=False)` at
/// indices 0, 3, 6, 9, 12, 15 (strides 1, 1, 2, 1, 2, 1; widths `w0, w0, w1, w1, w2, w2`), each
/// followed by `BatchNorm2d(affine=False)` and ReLU. Maps: `32² → 32² → 16² → 16² → 8² → 8²`.
pub(crate) fn body(sd: &StateDict, widths: [usize; 3]) -> Result<Vec<Block>> {
    let [a, b, c] = widths;
    let convs = [(1, a, 1), (a, a, 1), (a, b, 2), (b, b, 1), (b, c, 2), (c, c, 1)];
    convs
        .iter()
        .enumerate()
        .map(|(i, &(ci, co, s))| {
            Block::load(
                sd,
                &BlockSpec { conv: 3 * i, channels: (ci, co), shape: (3, s, 1), bias: false, bn: true, relu: true },
            )
        })
        .collect()
}

/// kornia's `_normalize_input` of each patch, `(x − μ)/(σ + 1e-6)` with `μ`, `σ` the mean and
/// unbiased standard deviation of the patch's 1024 values, as a one-channel group
/// `(1, G, 32, 32)`. `patches` holds `G` row-major patches.
pub(crate) fn standardized(patches: Vec<f32>) -> Result<GroupMaps> {
    let g = patches.len() / PATCH_LEN;
    let mut maps = Maps::from_vec(g, 1, PATCH_SIZE, PATCH_SIZE, patches)?;
    standardize_each(&mut maps, 1e-6);
    // With one channel, (N, 1, H, W) and the channel-major (1, G, H, W) are the same array.
    Ok(GroupMaps { channels: 1, group: g, height: PATCH_SIZE, width: PATCH_SIZE, data: maps.data })
}

thread_local! {
    static SCRATCH: RefCell<Scratch> = RefCell::new(Scratch::default());
}

/// Runs `f(items, out, scratch)` on consecutive ranges of [`GROUP`] items of `0..n` (the last one
/// shorter), in parallel, `out` being the range's `per_item` outputs each, and returns all outputs
/// in item order. Every range is computed by the same code whichever thread runs it.
pub(crate) fn map_groups<O, F>(n: usize, per_item: usize, f: F) -> Result<Vec<O>>
where
    O: Copy + Default + Send + Sync,
    F: Fn(Range<usize>, &mut [O], &mut Scratch) -> Result<()> + Sync + Send,
{
    let mut out = vec![O::default(); n * per_item];
    let units = n.div_ceil(GROUP);
    // The error of the lowest failing unit, so that the report does not depend on the threads.
    let first_error: Mutex<Option<(usize, Error)>> = Mutex::new(None);
    let ptr = SharedMut(out.as_mut_ptr());
    for_each_unit(units, |u| {
        let items = u * GROUP..((u + 1) * GROUP).min(n);
        // SAFETY: unit u writes only outputs items.start·per_item .. items.end·per_item of `out`,
        // disjoint from every other unit's.
        let dst = unsafe { std::slice::from_raw_parts_mut(ptr.at(items.start * per_item), items.len() * per_item) };
        let result = SCRATCH.with(|s| f(items, dst, &mut s.borrow_mut()));
        if let Err(e) = result {
            let mut slot = first_error.lock().unwrap_or_else(|p| p.into_inner());
            if slot.as_ref().is_none_or(|(v, _)| u < *v) {
                *slot = Some((u, e));
            }
        }
    });
    match first_error.into_inner().unwrap_or_else(|p| p.into_inner()) {
        Some((_, e)) => Err(e),
        None => Ok(out),
    }
}
