//! From SuperPoint's dense outputs to keypoints and descriptors, as OpenGlue's
//! `SuperPointNet.forward` does after the network.
//!
//! On the `(Hs, Ws) = (8·Hc, 8·Wc)` score map `s` (pixel `(y, x)` = row `y`, column `x`):
//! 1. kornia's `nms2d` with a `k × k` window: a pixel survives when it is *strictly* greater than
//!    every other value of the window spanning `⌊(k−1)/2⌋` pixels before it and `k − 1 − ⌊(k−1)/2⌋`
//!    after it on each axis; pixels whose window leaves the map never survive (kornia's border
//!    convention; NaN never survives and suppresses its neighbours);
//! 2. `F.threshold(s, threshold, 0)` then `nonzero`: a survivor is kept when `s > threshold` and
//!    `s ≠ 0`, in row-major order;
//! 3. `remove_borders(b)`: kept when `b ≤ y < Hs − b` and `b ≤ x < Ws − b`;
//! 4. `top_k_keypoints(k)`: when `max_keypoints` is 0 (OpenGlue's −1) or at least the count, all,
//!    in row-major order; else the `max_keypoints` highest scores in decreasing order, as
//!    `torch.topk`. Among equal scores the earlier pixel (row-major) comes first; `torch.topk`
//!    leaves the order of ties unspecified, so a tie at the cut can keep a different pixel than it;
//! 5. keypoint `(x, y)` = (column, row) as a float; its score is `s[y, x]`;
//! 6. `sample_desc_from_points` on the `(D, Hc, Wc)` normalised coarse descriptors: with
//!    `W = 8·Wc`, `H = 8·Hc`, in the scalar type and this order,
//!    `g_x = ((x − 4) + 0.5) / (W − 4.5) · 2 − 1` (likewise `g_y`), bilinear `grid_sample`
//!    (`align_corners=False`, zero padding; see [`sample_bilinear`]), then
//!    `F.normalize`: divided by `max(‖d‖₂, 1e-12)`.
//!
//! The local affine frame of a keypoint is `[[1, 0, x], [0, 1, y]]` (OpenGlue sets the scale to 1).

use crate::cnn::{sample_bilinear, Maps};
use crate::core::error::{Error, Result};
use crate::core::image::GrayImage;
use crate::core::real::Real;
use crate::features::file::Features;

use super::model::{SuperPoint, CELL};

/// OpenGlue's SuperPoint post-processing parameters (config/features/superpoint_*.yaml).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SuperPointConfig {
    /// Keypoints kept by score (0 = all).
    pub max_keypoints: usize,
    /// NMS window side `k` (≥ 1).
    pub nms_kernel: usize,
    /// Keypoints closer than this to the score map's edge are dropped.
    pub remove_borders: usize,
    /// Scores must be strictly greater than this.
    pub keypoint_threshold: f32,
}

impl Default for SuperPointConfig {
    /// OpenGlue's values: 2048 keypoints, NMS window 9, border 4, threshold 0.005.
    fn default() -> Self {
        SuperPointConfig { max_keypoints: 2048, nms_kernel: 9, remove_borders: 4, keypoint_threshold: 0.005 }
    }
}

impl SuperPointConfig {
    /// Checks `nms_kernel ≥ 1` and a finite threshold.
    pub fn validate(&self) -> Result<()> {
        if self.nms_kernel == 0 {
            return Err(Error::Config("SuperPoint nms_kernel is 0, expected a window side of at least 1".into()));
        }
        if !self.keypoint_threshold.is_finite() {
            return Err(Error::Config(format!(
                "SuperPoint keypoint_threshold is {}, expected a finite number",
                self.keypoint_threshold
            )));
        }
        Ok(())
    }
}

/// Keypoints with scores and descriptors in the network's scalar type.
#[derive(Debug, Clone, PartialEq)]
pub struct Detections<T> {
    /// `(x, y)` = (column, row) of each keypoint's pixel.
    pub keypoints: Vec<[T; 2]>,
    /// The score of each keypoint's pixel.
    pub scores: Vec<T>,
    /// `(N, D)` row-major, each row of unit L2 norm.
    pub descriptors: Vec<T>,
    /// `D`.
    pub descriptor_dim: usize,
}

/// The keypoint pixels `(y, x)` of an `(1, 1, Hs, Ws)` score map with their scores (steps 1–4 of
/// the module docs), in OpenGlue's order.
pub fn select_keypoints<T: Real>(scores: &Maps<T>, config: &SuperPointConfig) -> Result<Vec<(usize, usize, T)>> {
    config.validate()?;
    let (hs, ws) = (scores.height, scores.width);
    let s = scores.plane(0, 0);
    let before = (config.nms_kernel - 1) / 2;
    let after = config.nms_kernel - 1 - before;
    let threshold = T::of(f64::from(config.keypoint_threshold));
    let b = config.remove_borders;
    let mut kept = Vec::new();
    if hs < config.nms_kernel || ws < config.nms_kernel {
        return Ok(kept);
    }
    for y in before..hs - after {
        let row = &s[y * ws..(y + 1) * ws];
        for (x, &v) in row.iter().enumerate().take(ws - after).skip(before) {
            // Cheap rejections first: most pixels are below the threshold.
            if v.is_nan() || v <= threshold || v == T::zero() {
                continue;
            }
            if !is_strict_max(s, ws, y, x, before, after) {
                continue;
            }
            if y < b || y + b >= hs || x < b || x + b >= ws {
                continue;
            }
            kept.push((y, x, v));
        }
    }
    if config.max_keypoints > 0 && config.max_keypoints < kept.len() {
        // Decreasing score, ties by row-major position; scores here are > threshold, so not NaN.
        let order = |a: &(usize, usize, T), c: &(usize, usize, T)| {
            c.2.partial_cmp(&a.2).unwrap_or(std::cmp::Ordering::Equal).then((a.0, a.1).cmp(&(c.0, c.1)))
        };
        kept.select_nth_unstable_by(config.max_keypoints - 1, order);
        kept.truncate(config.max_keypoints);
        kept.sort_unstable_by(order);
    }
    Ok(kept)
}

/// Whether `s[y, x]` is greater than every other value of its window (`before`/`after` pixels
/// on each axis; the window lies inside the map).
#[inline]
fn is_strict_max<T: Real>(s: &[T], ws: usize, y: usize, x: usize, before: usize, after: usize) -> bool {
    let v = s[y * ws + x];
    // The centre row first: its neighbours are the likeliest to be larger.
    let centre = &s[y * ws + x - before..y * ws + x + after + 1];
    if !centre.iter().enumerate().all(|(i, &u)| i == before || v > u) {
        return false;
    }
    (y - before..=y + after)
        .filter(|&r| r != y)
        .all(|r| s[r * ws + x - before..r * ws + x + after + 1].iter().all(|&u| v > u))
}

/// OpenGlue's `sample_desc_from_points` (step 6 of the module docs): the `(N, D)` descriptors of
/// `keypoints` (pixel `(x, y)`) from the `(1, D, Hc, Wc)` coarse map.
pub fn sample_descriptors<T: Real>(coarse: &Maps<T>, keypoints: &[[T; 2]]) -> Vec<T> {
    let cell = T::of(CELL as f64);
    let (w, h) = (T::of(coarse.width as f64) * cell, T::of(coarse.height as f64) * cell);
    let half = T::of(CELL as f64 / 2.0);
    let (one, two, point_five) = (T::one(), T::one() + T::one(), T::of(0.5));
    let (dx, dy) = (w - half - point_five, h - half - point_five);
    let grid: Vec<[T; 2]> = keypoints
        .iter()
        .map(|&[x, y]| [((x - half) + point_five) / dx * two - one, ((y - half) + point_five) / dy * two - one])
        .collect();
    let mut desc = sample_bilinear(coarse, 0, &grid);
    let d = coarse.channels;
    let eps = T::of(1e-12);
    for row in desc.chunks_mut(d.max(1)) {
        let norm = row.iter().fold(T::zero(), |s, &v| s + v * v).sqrt();
        let norm = if norm > eps { norm } else { eps };
        row.iter_mut().for_each(|v| *v = *v / norm);
    }
    desc
}

/// The whole extraction in the network's scalar type: [`SuperPoint::forward`], then the module's
/// steps. Errors on a bad image or configuration and when the network's output at a keypoint is
/// not finite (weights or inputs out of range).
pub fn detect_and_describe<T: Real>(
    image: &GrayImage,
    model: &SuperPoint<T>,
    config: &SuperPointConfig,
) -> Result<Detections<T>> {
    config.validate()?;
    let dense = model.forward(image)?;
    let kept = select_keypoints(&dense.scores, config)?;
    let keypoints: Vec<[T; 2]> = kept.iter().map(|&(y, x, _)| [T::of(x as f64), T::of(y as f64)]).collect();
    let scores: Vec<T> = kept.iter().map(|k| k.2).collect();
    let descriptors = sample_descriptors(&dense.descriptors, &keypoints);
    if let Some(i) = descriptors.iter().position(|v| !v.is_finite()) {
        let d = model.descriptor_dim();
        return Err(Error::invalid(
            "SuperPoint output",
            format!(
                "descriptor of keypoint {} ({:?}) holds {} (a zero or overflowing coarse descriptor); \
                 expected finite values",
                i / d,
                keypoints[i / d],
                descriptors[i]
            ),
        ));
    }
    Ok(Detections { keypoints, scores, descriptors, descriptor_dim: model.descriptor_dim() })
}

/// SuperPoint features of an image of 8-bit grey levels (0..=255 as f32), as OpenGlue's
/// `SuperPointNet` / `SuperPointNetBn` extract them (see the module docs): keypoints `(x, y)`,
/// LAFs `[[1, 0, x], [0, 1, y]]`, responses = scores, `(N, D)` unit descriptors, `image_size` =
/// the image's `[W, H]`.
pub fn superpoint(image: &GrayImage, model: &SuperPoint<f32>, config: &SuperPointConfig) -> Result<Features> {
    let det = detect_and_describe(image, model, config)?;
    let lafs = det.keypoints.iter().map(|&[x, y]| [[1.0, 0.0, x], [0.0, 1.0, y]]).collect();
    Ok(Features {
        keypoints: det.keypoints,
        lafs,
        responses: det.scores,
        descriptors: det.descriptors,
        descriptor_dim: det.descriptor_dim,
        image_size: [image.width as u32, image.height as u32],
    })
}
