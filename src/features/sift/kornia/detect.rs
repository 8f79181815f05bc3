//! Detection: DoG extrema, `ConvQuadInterp3d(10)` refinement, kornia's border rule and top-k, the
//! LAFs of `ScaleSpaceDetector`, and OpenGlue's `run_nms`.
//!
//! Per octave the DoG volume `R` is `(D = 5, H_o, W_o)`, index `(s, y, x)` (level, row, column).
//!
//! 1. **NMS** (`nms3d_minmax`): a voxel with `1 ≤ s ≤ D−2`, `1 ≤ y ≤ H_o−2`, `1 ≤ x ≤ W_o−2` is a
//!    maximum when strictly greater than its 26 neighbours, a minimum when strictly smaller.
//! 2. **Refinement** (`conv_quad_interp3d(n_iters=10, max_subpixel_shift=0.6, dilation_radius=1)`),
//!    run on `R` for the maxima and on `−R` for the minima (so both are maxima there). At a voxel the
//!    gradient and Hessian are central differences, `g_x = ½(R[x+1] − R[x−1])`,
//!    `H_xx = R[x+1] − 2R + R[x−1]`, `H_xy = ¼(R[x+1,y+1] − R[x−1,y+1] − R[x+1,y−1] + R[x−1,y−1])`
//!    (likewise for `y` and `s`), and `H·δ = −g` is solved by Cramer's rule after scaling the system
//!    by a power of two that brings `max |H|` to `[1, 2)`; it is *solved* when
//!    `|det| > 1e-7·m³`, `m = max |H_ij|`. A solve is only available at voxels within L∞ distance 1
//!    of an extremum of the same sign (kornia precomputes it there). From the extremum: up to 10
//!    times, solve at the current voxel (invalid if unavailable or unsolved), keep `δ` and `g·δ`,
//!    then step the integer centre by ±1 along `x`, then `y`, then `s` where `|δ| > 0.6`, each step
//!    invalid when it leaves the interior. A point still stepping after the last iteration, or with
//!    `|δ| > 1.5` on any axis, is invalid. A valid point is reported at `centre + δ` with value
//!    `R[centre] + ½ g·δ`; an invalid one at its grid voxel with its sampled value.
//! 3. **Candidates**: every maximum (its refined value), and every minimum whose refined `−R`
//!    value exceeds the sampled `R` there (`minima_are_also_good`), reported with that value: so
//!    responses are signed. Scale `σ = 1.6·2^{s/3}` (octave pixels); the candidate is kept when
//!    `x − 3σ ≥ 5`, `x + 3σ ≤ W_o − 6` and likewise in `y` (half the `6σ` frame 5 px inside).
//! 4. **Top-k**: the `num_features` strongest candidates over all octaves by decreasing response
//!    (ties: octave, then voxel order).
//! 5. **LAF** (before orientation): `[[6σ·f_x, 0, x·f_x], [0, 6σ·f_y, y·f_y]]` with the octave's
//!    `f = ((W−1)/(W_o−1), (H−1)/(H_o−1))`, input pixels, centres at integers.
//!
//! OpenGlue's `run_nms` ([`openglue_nms`]) then keeps, among the top-k, the strict maxima of the
//! response within a `d × d` window (`d = nms_diameter`, default 9) of a sparse map: centres are
//! rounded half to even, one detection per rounded pixel survives (the strongest; ties broken as
//! PyTorch's `argsort` of `h·x + y + (1 − ŝ)`, `ŝ` the responses mapped to (0, 1), in f32), its
//! response is written at that pixel, and a detection survives when its pixel's value is strictly
//! greater than every other value in the window (empty pixels are 0, so non-positive responses never
//! survive) and the window lies inside the image. The survivors are ordered by decreasing response
//! and cut to `max_keypoints`.

use crate::core::image::GrayImage;
use crate::core::parallel::for_each_unit;
use crate::features::sift::kornia::pyramid::Octave;
use crate::features::sift::pyramid::{block_extremes, screen_row};

/// A refined scale-space candidate in octave coordinates.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Candidate {
    /// The refined value of step 3 of the module docs (signed; what top-k ranks by).
    pub response: f32,
    /// Refined level coordinate `s` (0..D−1).
    pub s: f32,
    /// Refined column, octave pixels.
    pub x: f32,
    /// Refined row, octave pixels.
    pub y: f32,
    /// Octave index (0 = the doubled image).
    pub octave: usize,
    /// Flat voxel index `(s·H + y)·W + x` of the extremum (kornia's candidate order).
    pub voxel: usize,
}

/// A detection: LAF in input pixels (before orientation) and its signed response.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Detection {
    /// The upright LAF `[A | c]` of [`candidate_laf`].
    pub laf: [[f32; 3]; 2],
    /// The candidate's signed response.
    pub response: f32,
}

const MAX_SHIFT: f32 = 0.6;
const N_ITERS: usize = 10;

/// Strict 3×3×3 maxima (`1`) and minima (`2`) of the volume, as a `(D, H, W)` byte mask.
pub fn nms3d_minmax(vol: &[GrayImage]) -> Vec<u8> {
    let d = vol.len();
    let (w, h) = (vol[0].width, vol[0].height);
    let mut mask = vec![0u8; d * h * w];
    if d < 3 || h < 3 || w < 3 {
        return mask;
    }
    // Work units: bands of 16 interior rows, all levels; each writes its own rows of the mask.
    const ROWS: usize = 16;
    let bands = (h - 2).div_ceil(ROWS);
    let mp = crate::core::parallel::SharedMut(mask.as_mut_ptr());
    for_each_unit(bands, |b| {
        let (mut hi, mut lo) = (vec![vec![0f32; w]; d], vec![vec![0f32; w]; d]);
        let (mut col, mut pass) = (vec![0f32; 2 * w], vec![false; w]);
        for y in 1 + b * ROWS..(1 + (b + 1) * ROWS).min(h - 1) {
            for (p, plane) in vol.iter().enumerate() {
                block_extremes(plane, y, &mut col, &mut hi[p], &mut lo[p]);
            }
            for s in 1..d - 1 {
                // SAFETY: band b writes rows 1 + b·ROWS..1 + (b+1)·ROWS of every level only.
                let out = unsafe { std::slice::from_raw_parts_mut(mp.at((s * h + y) * w), w) };
                let c = vol[s].row(y);
                // Screen with the 3×3×3 max / min including the centre: only a voxel equal to its
                // block's max (min) can be a strict maximum (minimum); those few get the exact
                // 26-neighbour test below, so the mask is unchanged.
                let his = [&hi[s - 1][..], &hi[s][..], &hi[s + 1][..]];
                let los = [&lo[s - 1][..], &lo[s][..], &lo[s + 1][..]];
                screen_row(c, his, los, 1, w - 1, &mut pass);
                'x: for x in 1..w - 1 {
                    if !pass[x] {
                        continue;
                    }
                    let v = c[x];
                    let mut is_max = true;
                    let mut is_min = true;
                    for ds in 0..3 {
                        let plane = &vol[s + ds - 1];
                        for dy in 0..3 {
                            let r = plane.row(y + dy - 1);
                            for dx in 0..3 {
                                if ds == 1 && dy == 1 && dx == 1 {
                                    continue;
                                }
                                let n = r[x + dx - 1];
                                is_max &= v > n;
                                is_min &= v < n;
                            }
                            if !is_max && !is_min {
                                continue 'x;
                            }
                        }
                    }
                    out[x] = (is_max as u8) | ((is_min as u8) << 1);
                }
            }
        }
    });
    mask
}

/// Gradient and Hessian solve at an interior voxel of `sign·R` (kornia's `_solve_cramer_sym3x3`
/// on the CPU): `(δx, δy, δs, g·δ)` when solved.
fn solve_at(vol: &[GrayImage], sign: f32, s: usize, y: usize, x: usize) -> Option<(f32, f32, f32, f32)> {
    let p = |ds: isize, dy: isize, dx: isize| -> f32 {
        let plane = &vol[(s as isize + ds) as usize];
        sign * plane.at((x as isize + dx) as usize, (y as isize + dy) as usize)
    };
    let c = p(0, 0, 0);
    let gx = 0.5f32 * (p(0, 0, 1) - p(0, 0, -1));
    let gy = 0.5f32 * (p(0, 1, 0) - p(0, -1, 0));
    let gs = 0.5f32 * (p(1, 0, 0) - p(-1, 0, 0));
    let dxx = p(0, 0, 1) - 2.0f32 * c + p(0, 0, -1);
    let dyy = p(0, 1, 0) - 2.0f32 * c + p(0, -1, 0);
    let dss = p(1, 0, 0) - 2.0f32 * c + p(-1, 0, 0);
    let dxy = 0.25f32 * (p(0, 1, 1) - p(0, 1, -1) - p(0, -1, 1) + p(0, -1, -1));
    let dxs = 0.25f32 * (p(1, 0, 1) - p(1, 0, -1) - p(-1, 0, 1) + p(-1, 0, -1));
    let dys = 0.25f32 * (p(1, 1, 0) - p(1, -1, 0) - p(-1, 1, 0) + p(-1, -1, 0));
    let (sx, sy, ss) = solve_cramer(dxx, dyy, dss, dxy, dxs, dys, -gx, -gy, -gs)?;
    let gds = gx * sx + gy * sy + gs * ss;
    Some((sx, sy, ss, gds))
}

/// `floor(log2(max |v|))` when that maximum is finite and positive.
fn exponent_of(v: &[f32]) -> Option<f32> {
    let m = v.iter().map(|a| a.abs()).fold(0f32, |a, b| if b > a || b.is_nan() { b } else { a });
    (m.is_finite() && m > 0.0).then(|| m.log2().floor())
}

/// Cramer's rule for the symmetric 3×3 system `H·δ = r` (kornia's scalar CPU path, with its
/// power-of-two scaling and relative determinant floor 1e-7).
#[allow(clippy::too_many_arguments)]
pub fn solve_cramer(
    dxx: f32,
    dyy: f32,
    dss: f32,
    dxy: f32,
    dxs: f32,
    dys: f32,
    r0: f32,
    r1: f32,
    r2: f32,
) -> Option<(f32, f32, f32)> {
    // _scale_to_unit_hessian: 2^-e with e = max(⌊log2 max|H|⌋, min(⌊log2 max|r|⌋ − 63, 0)), |e| ≤ 126.
    let he = exponent_of(&[dxx, dyy, dss, dxy, dxs, dys]).unwrap_or(0.0);
    let re = exponent_of(&[r0, r1, r2]).map(|e| (e - 63.0).min(0.0)).unwrap_or(f32::NEG_INFINITY);
    let e = he.max(re).clamp(-126.0, 126.0);
    let power = e.abs().exp2();
    let f = if e > 0.0 { 1.0 / power } else { power };
    let (dxx, dyy, dss, dxy, dxs, dys, r0, r1, r2) =
        (dxx * f, dyy * f, dss * f, dxy * f, dxs * f, dys * f, r0 * f, r1 * f, r2 * f);
    let cf00 = dyy * dss - dys * dys;
    let cf01 = dxy * dss - dys * dxs;
    let cf02 = dxy * dys - dyy * dxs;
    let det = dxx * cf00 - dxy * cf01 + dxs * cf02;
    let scale = [dxx, dyy, dss, dxy, dxs, dys].iter().map(|a| a.abs()).fold(0f32, f32::max);
    let solved = det.abs() > 1e-7f32 * scale * scale * scale;
    if !solved {
        return None;
    }
    let sx = (r0 * cf00 - dxy * (r1 * dss - dys * r2) + dxs * (r1 * dys - dyy * r2)) / det;
    let sy = (dxx * (r1 * dss - dys * r2) - r0 * cf01 + dxs * (dxy * r2 - r1 * dxs)) / det;
    let ss = (dxx * (dyy * r2 - r1 * dys) - dxy * (dxy * r2 - r1 * dxs) + r0 * cf02) / det;
    Some((sx, sy, ss))
}

/// The refined `(s, x, y)` coordinates and value of the extremum at `(s, y, x)` of `sign·R`, whose
/// mask bit is `bit` (see the module docs).
fn refine(vol: &[GrayImage], mask: &[u8], bit: u8, sign: f32, s0: usize, y0: usize, x0: usize) -> ([f32; 3], f32) {
    let d = vol.len();
    let (w, h) = (vol[0].width, vol[0].height);
    // A solve is available where kornia precomputed it: interior voxels within L∞ 1 of an extremum.
    let available = |s: usize, y: usize, x: usize| -> bool {
        for ss in s - 1..=s + 1 {
            for yy in y - 1..=y + 1 {
                let row = &mask[(ss * h + yy) * w..(ss * h + yy + 1) * w];
                if row[x - 1..=x + 1].iter().any(|&m| m & bit != 0) {
                    return true;
                }
            }
        }
        false
    };
    let (mut s, mut y, mut x) = (s0, y0, x0);
    let mut valid = true;
    let mut shift = [0f32; 3];
    let mut gds = 0f32;
    let mut moved = false;
    for _ in 0..N_ITERS {
        // The current centre is interior while valid (each step checks it).
        let sol = if available(s, y, x) { solve_at(vol, sign, s, y, x) } else { None };
        let Some((sx, sy, ss, g)) = sol else {
            valid = false;
            break;
        };
        shift = [sx, sy, ss];
        gds = g;
        moved = false;
        let step = |v: f32| -> isize {
            if v > MAX_SHIFT {
                1
            } else if v < -MAX_SHIFT {
                -1
            } else {
                0
            }
        };
        let (mx, my, ms) = (step(sx), step(sy), step(ss));
        if mx != 0 {
            moved = true;
            let nx = x as isize + mx;
            if nx < 1 || nx > w as isize - 2 {
                valid = false;
                break;
            }
            x = nx as usize;
        }
        if my != 0 {
            moved = true;
            let ny = y as isize + my;
            if ny < 1 || ny > h as isize - 2 {
                valid = false;
                break;
            }
            y = ny as usize;
        }
        if ms != 0 {
            moved = true;
            let ns = s as isize + ms;
            if ns < 1 || ns > d as isize - 2 {
                valid = false;
                break;
            }
            s = ns as usize;
        }
        if !moved {
            break;
        }
    }
    valid = valid && !moved && shift.iter().all(|v| v.abs() <= 1.5);
    if valid {
        let value = sign * vol[s].at(x, y) + 0.5f32 * gds;
        ([s as f32 + shift[2], x as f32 + shift[0], y as f32 + shift[1]], value)
    } else {
        ([s0 as f32, x0 as f32, y0 as f32], sign * vol[s0].at(x0, y0))
    }
}

/// kornia's detection scale of a refined level coordinate, `1.6·2^{s/3}` in f32.
#[inline]
pub fn level_to_sigma(s: f32) -> f32 {
    1.6f32 * 2f32.powf(s / 3.0f32)
}

/// The kept candidates of one octave's DoG volume, in kornia's voxel order.
pub fn octave_candidates(oct: &Octave, octave: usize) -> Vec<Candidate> {
    let vol = &oct.dog;
    let (w, h) = (vol[0].width, vol[0].height);
    let mask = nms3d_minmax(vol);
    let extrema: Vec<usize> = mask.iter().enumerate().filter(|(_, &m)| m != 0).map(|(i, _)| i).collect();
    // Fixed chunks of extrema per work unit; results in extremum order.
    const CHUNK: usize = 256;
    let units = extrema.len().div_ceil(CHUNK);
    let mut out: Vec<Option<Candidate>> = vec![None; extrema.len()];
    let op = crate::core::parallel::SharedMut(out.as_mut_ptr());
    #[allow(clippy::needless_range_loop)]
    for_each_unit(units, |u| {
        for i in u * CHUNK..((u + 1) * CHUNK).min(extrema.len()) {
            let v = extrema[i];
            let (s, y, x) = (v / (h * w), (v / w) % h, v % w);
            let m = mask[v];
            let cand = if m & 1 != 0 {
                let (c, value) = refine(vol, &mask, 1, 1.0, s, y, x);
                Some((c, value))
            } else {
                let (c, value) = refine(vol, &mask, 2, -1.0, s, y, x);
                // minima_are_also_good: the refined −R must beat the response there.
                (value > vol[s].at(x, y)).then_some((c, value))
            };
            let cand = cand.and_then(|(c, value)| {
                let half = (6.0f32 * level_to_sigma(c[0])) * 0.5f32;
                let (cx, cy) = (c[1], c[2]);
                let good = cx - half >= 5.0
                    && cx + half <= (w as f32 - 1.0 - 5.0)
                    && cy - half >= 5.0
                    && cy + half <= (h as f32 - 1.0 - 5.0);
                good.then_some(Candidate { response: value, s: c[0], x: cx, y: cy, octave, voxel: v })
            });
            // SAFETY: unit u writes slots u·CHUNK..(u+1)·CHUNK only.
            unsafe { *op.at(i) = cand };
        }
    });
    out.into_iter().flatten().collect()
}

/// Ordering of detections: decreasing response, then octave, then voxel.
pub fn rank(cands: &mut [Candidate]) {
    cands.sort_by(|a, b| b.response.total_cmp(&a.response).then(a.octave.cmp(&b.octave)).then(a.voxel.cmp(&b.voxel)));
}

/// The LAF of a candidate (input pixels, before orientation).
pub fn candidate_laf(c: &Candidate, to_image: (f64, f64)) -> [[f32; 3]; 2] {
    let a = 6.0f32 * level_to_sigma(c.s);
    let (fx, fy) = (to_image.0 as f32, to_image.1 as f32);
    [[a * fx, 0.0 * fx, c.x * fx], [0.0 * fy, a * fy, c.y * fy]]
}

/// PyTorch's CPU `argsort` (ascending, `stable=False`) of f32 keys; see [`crate::features::sift::kornia::sort`].
pub use crate::features::sift::kornia::sort::argsort_unstable;

/// OpenGlue's `Features.run_nms` for one image (see the module docs).
///
/// `dets`: the detector's output in its order, `slots` the number of output slots kornia filled
/// with these plus zero padding (`slots ≥ dets.len()`; the padding's zero responses enter the
/// normalisation). Returns indices into `dets`, ordered by decreasing response, at most
/// `max_keypoints` (0 = all).
pub fn openglue_nms(
    dets: &[Detection],
    slots: usize,
    width: usize,
    height: usize,
    diameter: usize,
    max_keypoints: usize,
) -> Vec<usize> {
    if dets.is_empty() {
        return Vec::new();
    }
    let n = dets.len();
    let mut smin = dets.iter().map(|d| d.response).fold(f32::INFINITY, f32::min);
    let mut smax = dets.iter().map(|d| d.response).fold(f32::NEG_INFINITY, f32::max);
    if slots > n {
        smin = smin.min(0.0);
        smax = smax.max(0.0);
    }
    let px: Vec<(i64, i64)> =
        dets.iter().map(|d| (d.laf[0][2].round_ties_even() as i64, d.laf[1][2].round_ties_even() as i64)).collect();
    let xy: Vec<i64> = px.iter().map(|&(x, y)| height as i64 * x + y).collect();
    let keys: Vec<f32> = dets
        .iter()
        .zip(&xy)
        .map(|(d, &v)| {
            let ns = (d.response - smin + 1e-2f32) / (smax - smin + 1e-1f32);
            v as f32 + (1.0f32 - ns)
        })
        .collect();
    let order = argsort_unstable(&keys);
    // First of each run of equal integer keys in the sorted order.
    let mut unique = Vec::with_capacity(n);
    for (k, &i) in order.iter().enumerate() {
        if k == 0 || xy[i] != xy[order[k - 1]] {
            unique.push(i);
        }
    }
    // Sparse score map: last write wins.
    let mut map = vec![0f32; width * height];
    let inside = |x: i64, y: i64| x >= 0 && y >= 0 && (x as usize) < width && (y as usize) < height;
    for &i in &unique {
        let (x, y) = px[i];
        if inside(x, y) {
            map[y as usize * width + x as usize] = dets[i].response;
        }
    }
    let before = (diameter as i64 - 1) / 2;
    let after = diameter as i64 - before - 1;
    let survives = |i: usize| -> bool {
        let (x, y) = px[i];
        if diameter <= 1 {
            return true;
        }
        if x < before || y < before || x + after >= width as i64 || y + after >= height as i64 {
            return false;
        }
        let v = map[y as usize * width + x as usize];
        for yy in y - before..=y + after {
            for xx in x - before..=x + after {
                if (xx, yy) != (x, y)
                    && v.partial_cmp(&map[yy as usize * width + xx as usize]) != Some(std::cmp::Ordering::Greater)
                {
                    return false;
                }
            }
        }
        true
    };
    let mut kept: Vec<usize> = unique.into_iter().filter(|&i| survives(i)).collect();
    // torch.topk (sorted, descending); ties keep the list order.
    kept.sort_by(|&a, &b| dets[b].response.total_cmp(&dets[a].response));
    if max_keypoints > 0 {
        kept.truncate(max_keypoints);
    }
    kept
}
