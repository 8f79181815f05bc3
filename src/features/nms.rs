//! Non-maximum suppression of keypoints.
//!
//! Two flavours:
//!
//! - [`radius_nms`]: greedy radius NMS of sparse keypoints, as OpenGlue's `nms_keypoints`
//!   (models/features/opencv/base.py). Points are visited by decreasing response (ties: lower
//!   input index first); a visited point that has not been dropped is kept and drops every point
//!   `q` with `‖p − q‖ ≤ r` (Euclidean, computed in f64; `r` = diameter / 2, the boundary included
//!   as in scipy's `KDTree.query_ball_point`). With `r ≤ 0` every point is kept (OpenGlue skips NMS
//!   then). Neighbours are found through a uniform grid of cell side `≥ r`, so the cost is one sort
//!   plus, for each kept point, a scan of its 3×3 cell block: kept points are pairwise more than `r`
//!   apart, so each point is scanned by a bounded number of kept points and the whole is
//!   `O(N log N)`.
//!   OpenGlue sorts with numpy's unstable quicksort, so among exactly equal responses it keeps an
//!   arbitrary one; here ties are broken by index, which makes the result deterministic.
//!
//! - [`maxpool_nms`]: SuperPoint's `simple_nms` for a dense `(H, W)` score map with an odd
//!   max-pool kernel `k` (stride 1, padding `k/2` with −∞): `keep = (s == maxpool(s))`, then twice
//!   `supp = maxpool(keep) > 0`, `s' = supp ? 0 : s`, `keep |= (s' == maxpool(s')) & !supp`; the
//!   output is `keep ? s : 0`.
//!
//! Coordinates are pixel `(x, y)`; maps are row-major `(H, W)`.

use std::collections::HashMap;

use crate::core::error::{Error, Result};

/// Greedy radius NMS (see the module docs).
///
/// `points`: `(N, 2)` pixel `(x, y)`; `responses`: `(N,)`; `radius`: suppression radius in pixels
/// (OpenGlue's `nms_diameter / 2`). Returns the indices of the kept points ordered by decreasing
/// response (ties by increasing index). Errors on length mismatch or non-finite values.
pub fn radius_nms(points: &[[f32; 2]], responses: &[f32], radius: f32) -> Result<Vec<usize>> {
    radius_nms_filtered(points, responses, radius, 0, |_| true)
}

/// [`radius_nms`] of the points for which `exists(i)` holds, stopping after `limit` kept points
/// (0 = no limit).
///
/// `exists` is asked only about points that would be kept (in the visiting order, at most once
/// each), so a costly property can be computed for the survivors alone: the result equals
/// `radius_nms` run on the subset `{i : exists(i)}` and truncated to `limit`, because a point that
/// does not exist suppresses nothing and greedy NMS keeps points in response order.
pub fn radius_nms_filtered(
    points: &[[f32; 2]],
    responses: &[f32],
    radius: f32,
    limit: usize,
    mut exists: impl FnMut(usize) -> bool,
) -> Result<Vec<usize>> {
    let limit = if limit == 0 { usize::MAX } else { limit };
    let n = points.len();
    if responses.len() != n {
        return Err(Error::mismatch(
            "radius_nms",
            format!("{n} points but {} responses, expected equal lengths", responses.len()),
        ));
    }
    if let Some(i) = points.iter().position(|p| !p[0].is_finite() || !p[1].is_finite()) {
        return Err(Error::invalid(
            "radius_nms points",
            format!("point #{i} is {:?}, expected finite x, y", points[i]),
        ));
    }
    if let Some(i) = responses.iter().position(|r| !r.is_finite()) {
        return Err(Error::invalid(
            "radius_nms responses",
            format!("response #{i} is {}, expected finite", responses[i]),
        ));
    }
    if !radius.is_finite() {
        return Err(Error::invalid("radius_nms radius", format!("{radius}, expected a finite number")));
    }
    let order = order_by_response(responses);
    if radius <= 0.0 || n < 2 {
        return Ok(order.into_iter().filter(|&i| exists(i)).take(limit).collect());
    }
    let r = radius as f64;
    let r2 = r * r;
    // Cell side: r, enlarged when the extent would need more than 1e12 cells per axis (integer
    // cell indices stay exact; a cell side ≥ r keeps the 3×3 block sufficient).
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for p in points {
        for &v in p {
            lo = lo.min(v as f64);
            hi = hi.max(v as f64);
        }
    }
    let cell = r.max((hi - lo) / 1e12);
    let key = |p: &[f32; 2]| -> (i64, i64) {
        (((p[0] as f64 - lo) / cell).floor() as i64, ((p[1] as f64 - lo) / cell).floor() as i64)
    };
    let mut grid: HashMap<(i64, i64), Vec<u32>> = HashMap::new();
    for (i, p) in points.iter().enumerate() {
        grid.entry(key(p)).or_default().push(i as u32);
    }
    let mut removed = vec![false; n];
    let mut kept = Vec::new();
    for &i in &order {
        if kept.len() == limit {
            break;
        }
        if removed[i] || !exists(i) {
            continue;
        }
        kept.push(i);
        removed[i] = true;
        let (cx, cy) = key(&points[i]);
        let (px, py) = (points[i][0] as f64, points[i][1] as f64);
        for gy in cy - 1..=cy + 1 {
            for gx in cx - 1..=cx + 1 {
                let Some(list) = grid.get_mut(&(gx, gy)) else { continue };
                // Drop suppressed members from the cell so later scans do not revisit them.
                list.retain(|&j| {
                    let j = j as usize;
                    if removed[j] {
                        return false;
                    }
                    let dx = points[j][0] as f64 - px;
                    let dy = points[j][1] as f64 - py;
                    if dx * dx + dy * dy <= r2 {
                        removed[j] = true;
                        false
                    } else {
                        true
                    }
                });
            }
        }
    }
    Ok(kept)
}

/// Indices `0..N` sorted by decreasing response, ties by increasing index (responses finite).
pub fn order_by_response(responses: &[f32]) -> Vec<usize> {
    let mut order: Vec<usize> = (0..responses.len()).collect();
    order.sort_by(|&a, &b| responses[b].total_cmp(&responses[a]).then(a.cmp(&b)));
    order
}

/// SuperPoint-style max-pool NMS of a dense score map (see the module docs).
///
/// `scores`: row-major `(height, width)`; `kernel`: odd max-pool size `k ≥ 1` (SuperPoint's
/// `2·nms_radius + 1`). Returns the suppressed map, same shape: kept scores, zeros elsewhere.
pub fn maxpool_nms(scores: &[f32], width: usize, height: usize, kernel: usize) -> Result<Vec<f32>> {
    if width.checked_mul(height) != Some(scores.len()) {
        return Err(Error::mismatch(
            "maxpool_nms",
            format!("{} scores for a {width}×{height} map, expected width·height", scores.len()),
        ));
    }
    if kernel == 0 || kernel.is_multiple_of(2) {
        return Err(Error::invalid("maxpool_nms kernel", format!("{kernel}, expected an odd size ≥ 1")));
    }
    if let Some(i) = scores.iter().position(|s| s.is_nan()) {
        return Err(Error::invalid("maxpool_nms scores", format!("score #{i} is NaN")));
    }
    let r = kernel / 2;
    let mut tmp = vec![0f32; scores.len()];
    let mut pooled = vec![0f32; scores.len()];
    let mut maxpool = |src: &[f32], dst: &mut [f32]| {
        // Separable max filter: rows into tmp, then columns into dst (the window is clipped at the
        // border, which equals −∞ padding).
        for y in 0..height {
            let row = &src[y * width..(y + 1) * width];
            for x in 0..width {
                let (a, b) = (x.saturating_sub(r), (x + r).min(width - 1));
                tmp[y * width + x] = row[a..=b].iter().copied().fold(f32::NEG_INFINITY, f32::max);
            }
        }
        for y in 0..height {
            let (a, b) = (y.saturating_sub(r), (y + r).min(height - 1));
            for x in 0..width {
                let mut m = f32::NEG_INFINITY;
                for yy in a..=b {
                    m = m.max(tmp[yy * width + x]);
                }
                dst[y * width + x] = m;
            }
        }
    };
    maxpool(scores, &mut pooled);
    let mut keep: Vec<bool> = scores.iter().zip(&pooled).map(|(s, p)| s == p).collect();
    let mut keep_f = vec![0f32; scores.len()];
    let mut supp_scores = vec![0f32; scores.len()];
    let mut pooled_keep = vec![0f32; scores.len()];
    for _ in 0..2 {
        for (kf, &k) in keep_f.iter_mut().zip(&keep) {
            *kf = if k { 1.0 } else { 0.0 };
        }
        maxpool(&keep_f, &mut pooled_keep);
        for i in 0..scores.len() {
            supp_scores[i] = if pooled_keep[i] > 0.0 { 0.0 } else { scores[i] };
        }
        maxpool(&supp_scores, &mut pooled);
        for i in 0..scores.len() {
            let supp = pooled_keep[i] > 0.0;
            keep[i] |= supp_scores[i] == pooled[i] && !supp;
        }
    }
    Ok(scores.iter().zip(&keep).map(|(&s, &k)| if k { s } else { 0.0 }).collect())
}
