//! kornia's `extract_patches_from_pyramid(img, laf, PS)`: one `PS × PS` patch per LAF, bilinearly
//! sampled from the level of a `pyrdown` pyramid that matches the LAF's scale.
//!
//! - **Cells**: cell `(i, j)` (row `i`, column `j`) samples the image at `c + A·(u_j, u_i)`,
//!   `u_k = (2k + 1)/PS − 1`, LAF `[A | c]` in input pixels (centres at integers); row 0 is the
//!   patch's `−y` side. In f32 as PyTorch's `F.affine_grid(align_corners=False)` builds it:
//!   `u_k = linspace(−1, 1, PS)[k]·(PS − 1)/PS`, `g = (a₀₀u_j + a₀₁u_i, a₁₀u_j + a₁₁u_i)` on the
//!   *normalised* LAF (`A / min(W−1, H−1)`, centre `/ (W−1, H−1)`, each factor rounded to f32 first).
//! - **Level**: `⌊log₂(2s/PS)⌋` clamped to the levels that exist, `s = √|det A + 1e-10|` of the LAF
//!   after normalising and denormalising; the levels are `pyrdown` applied repeatedly while the
//!   shorter side stays ≥ PS (and > 2), level 0 being the image.
//! - **Sampling** (the pyramid atlas of kornia, one level per LAF): `g·k + t` with
//!   `k = (2m/W, 2m/H)`, `m = min(W−1, H−1)`, `t = (2c_n·(W−1, H−1) + 1)/(W, H) − 1`, clamped to the
//!   level's outer pixel centres `±(1 − 1/W_l)`, mapped into the atlas of all levels laid side by
//!   side with a one-pixel replicated border, then `grid_sample(align_corners=False,
//!   padding_mode="border")`: `ix = (g + 1)·(W_atlas/2) − ½` clipped to `[0, W_atlas − 1]`,
//!   bilinear weights `nw = (1 − wy)(1 − wx)`, `ne = (1 − wy)wx`, `sw = wy(1 − wx)`, `se = wy·wx`,
//!   value `nw·p₀₀ + ne·p₀₁ + sw·p₁₀ + se·p₁₁`. Input point `x` is level pixel
//!   `(x + ½)·W_l/W − ½`, clamped to `[0, W_l − 1]` (nearest border pixel outside). With a single
//!   level kornia samples the image directly (`ix = (g·k + t + 1)·(W/2) − ½`, clipped), which is
//!   the same map.

use crate::core::image::GrayImage;
use crate::features::sift::kornia::pyramid::pyrdown;

/// The `pyrdown` levels `extract_patches_from_pyramid` builds for `ps` (level 0 = `img`).
pub fn level_count(w: usize, h: usize, ps: usize) -> usize {
    let max_level = w.min(h) / ps;
    let (mut hl, mut wl) = (h, w);
    let mut n = 1;
    for _ in 1..max_level.max(1) {
        if hl.min(wl) <= 2 {
            break;
        }
        let (h2, w2) = (hl / 2, wl / 2);
        if h2.min(w2) < ps {
            break;
        }
        hl = h2;
        wl = w2;
        n += 1;
    }
    n
}

/// The image pyramid for patch sampling: `levels[0]` is the image.
pub struct PatchPyramid {
    /// The image, then each level kornia's `pyrdown` of the one before.
    pub levels: Vec<GrayImage>,
}

impl PatchPyramid {
    /// Enough levels for every patch size ≥ `min_ps`.
    pub fn new(img: &GrayImage, min_ps: usize) -> PatchPyramid {
        let n = level_count(img.width, img.height, min_ps);
        let mut levels = vec![img.clone()];
        for _ in 1..n {
            let next = pyrdown(levels.last().unwrap());
            levels.push(next);
        }
        PatchPyramid { levels }
    }
}

/// Per patch size: the grid constants of one extraction.
pub struct PatchSampler<'a> {
    pyr: &'a PatchPyramid,
    ps: usize,
    n_levels: usize,
    base: Vec<f32>,
    w: usize,
    h: usize,
    atlas_w: usize,
    atlas_h: usize,
    /// Per level: (lo_x, lo_y, hi_x, hi_y, scale_x, scale_y, offset_x, offset_y), x offset in the atlas.
    consts: Vec<([f32; 8], usize)>,
}

impl<'a> PatchSampler<'a> {
    /// The grid constants of `ps × ps` patches sampled from `pyr`.
    pub fn new(pyr: &'a PatchPyramid, ps: usize) -> PatchSampler<'a> {
        let (w, h) = (pyr.levels[0].width, pyr.levels[0].height);
        let n_levels = level_count(w, h, ps).min(pyr.levels.len());
        // F.affine_grid's base coordinates: linspace(-1, 1, PS)·(PS − 1)/PS in f32 (torch's
        // linspace fills the first half from the start and the second half from the end).
        let step = if ps > 1 { (1.0f32 - -1.0f32) / (ps - 1) as f32 } else { 0.0 };
        let half = ps / 2;
        let base = (0..ps)
            .map(|i| {
                let l = if i < half { -1.0f32 + step * i as f32 } else { 1.0f32 - step * (ps - i - 1) as f32 };
                let l = if ps == 1 { -1.0 } else { l };
                (l * (ps - 1) as f32) / ps as f32
            })
            .collect();
        let atlas_h = h + 2;
        let atlas_w: usize = pyr.levels[..n_levels].iter().map(|l| l.width + 2).sum();
        let mut consts = Vec::with_capacity(n_levels);
        let mut xoff = 0usize;
        for l in &pyr.levels[..n_levels] {
            let (wl, hl) = (l.width as f64, l.height as f64);
            let c = [
                (-1.0 + 1.0 / wl) as f32,
                (-1.0 + 1.0 / hl) as f32,
                (1.0 - 1.0 / wl) as f32,
                (1.0 - 1.0 / hl) as f32,
                (wl / atlas_w as f64) as f32,
                (hl / atlas_h as f64) as f32,
                ((wl + 2.0 * (xoff + 1) as f64) / atlas_w as f64 - 1.0) as f32,
                ((hl + 2.0) / atlas_h as f64 - 1.0) as f32,
            ];
            consts.push((c, xoff));
            xoff += l.width + 2;
        }
        PatchSampler { pyr, ps, n_levels, base, w, h, atlas_w, atlas_h, consts }
    }

    /// The pyramid level kornia samples `laf` from.
    pub fn level_of(&self, laf: &[[f32; 3]; 2]) -> usize {
        let n = self.normalise(laf);
        let (wf, hf) = self.extents();
        let m = wf.min(hf) as f32;
        // denormalize_laf then get_laf_scale.
        let a = [[n[0][0] * m, n[0][1] * m], [n[1][0] * m, n[1][1] * m]];
        let det = a[0][0] * a[1][1] - a[1][0] * a[0][1] + 1e-10f32;
        let s = det.abs().sqrt();
        let scale = 2.0f32 * s / self.ps as f32;
        let l = scale.log2().clamp(0.0, (self.n_levels - 1) as f32);
        l as usize
    }

    fn extents(&self) -> (f64, f64) {
        ((self.w.max(2) - 1) as f64, (self.h.max(2) - 1) as f64)
    }

    /// normalize_laf: `A·f32(1/m)`, centre `·(f32(1/(W−1)), f32(1/(H−1)))`.
    fn normalise(&self, laf: &[[f32; 3]; 2]) -> [[f32; 3]; 2] {
        let (wf, hf) = self.extents();
        let m = wf.min(hf);
        let inv_m = 1.0f32 / m as f32;
        let (iw, ih) = ((1.0 / wf) as f32, (1.0 / hf) as f32);
        [[laf[0][0] * inv_m, laf[0][1] * inv_m, laf[0][2] * iw], [laf[1][0] * inv_m, laf[1][1] * inv_m, laf[1][2] * ih]]
    }

    /// Samples the patch of `laf` into `out` (`PS·PS`, row-major). A non-finite LAF gives zeros.
    pub fn extract(&self, laf: &[[f32; 3]; 2], out: &mut [f32]) {
        let ps = self.ps;
        if laf.iter().flatten().any(|v| !v.is_finite()) {
            out[..ps * ps].fill(0.0);
            return;
        }
        let n = self.normalise(laf);
        let level = self.level_of(laf);
        let (wf, hf) = self.extents();
        let m = wf.min(hf);
        let k = [(2.0 * m / self.w as f64) as f32, (2.0 * m / self.h as f64) as f32];
        let t = [
            (2.0f32 * n[0][2] * wf as f32 + 1.0) / self.w as f32 - 1.0,
            (2.0f32 * n[1][2] * hf as f32 + 1.0) / self.h as f32 - 1.0,
        ];
        fill_patch(self, &n, k, t, level, out);
    }
}

crate::core::simd::multiversion! {
    /// The sampling loop of [`PatchSampler::extract`] (`n`: the normalised LAF, `k`, `t`: the grid's
    /// scale and offset), compiled for the CPU's widest vector unit (`floor` is one instruction).
    fn fill_patch(sp: &PatchSampler<'_>, n: &[[f32; 3]; 2], k: [f32; 2], t: [f32; 2], level: usize, out: &mut [f32]) {
        let ps = sp.ps;
        let direct = sp.n_levels == 1;
        let (c, xoff) = sp.consts[level];
        let plane = &sp.pyr.levels[level];
        for i in 0..ps {
            let uy = sp.base[i];
            for j in 0..ps {
                let ux = sp.base[j];
                let gx = n[0][0] * ux + n[0][1] * uy;
                let gy = n[1][0] * ux + n[1][1] * uy;
                let gx = gx * k[0] + t[0];
                let gy = gy * k[1] + t[1];
                out[i * ps + j] = if direct {
                    sample(plane, gx, gy, plane.width, plane.height, 0, 0)
                } else {
                    let gx = gx.max(c[0]).min(c[2]) * c[4] + c[6];
                    let gy = gy.max(c[1]).min(c[3]) * c[5] + c[7];
                    sample(plane, gx, gy, sp.atlas_w, sp.atlas_h, xoff + 1, 1)
                };
            }
        }
    }
}

/// `grid_sample(bilinear, border, align_corners=False)` at normalised `(gx, gy)` of a canvas of
/// `cw × ch` pixels in which `plane` sits at `(ox, oy)` and is replicated beyond its border.
#[inline(always)]
fn sample(plane: &GrayImage, gx: f32, gy: f32, cw: usize, ch: usize, ox: usize, oy: usize) -> f32 {
    let ix = ((gx + 1.0) * (cw as f32 / 2.0) - 0.5).max(0.0).min((cw - 1) as f32);
    let iy = ((gy + 1.0) * (ch as f32 / 2.0) - 0.5).max(0.0).min((ch - 1) as f32);
    let (x0, y0) = (ix.floor(), iy.floor());
    let (wx, wy) = (ix - x0, iy - y0);
    let (ex, sy) = (1.0 - wx, 1.0 - wy);
    let (nw, ne, sw, se) = (sy * ex, sy * wx, wy * ex, wy * wx);
    let (x0, y0) = (x0 as usize, y0 as usize);
    // Canvas pixel → plane pixel (the replicated guard and rounding overshoot read the border).
    let px = |x: usize| (x as isize - ox as isize).clamp(0, plane.width as isize - 1) as usize;
    let py = |y: usize| (y as isize - oy as isize).clamp(0, plane.height as isize - 1) as usize;
    // Neighbours beyond the canvas have zero weight (grid_sample masks them).
    let x1 = (x0 + 1).min(cw - 1);
    let y1 = (y0 + 1).min(ch - 1);
    let (c0, c1, r0, r1) = (px(x0), px(x1), py(y0), py(y1));
    let v = |x: usize, y: usize| plane.pixels[y * plane.width + x];
    let ne_v = if x0 + 1 < cw { v(c1, r0) } else { 0.0 };
    let sw_v = if y0 + 1 < ch { v(c0, r1) } else { 0.0 };
    let se_v = if x0 + 1 < cw && y0 + 1 < ch { v(c1, r1) } else { 0.0 };
    v(c0, r0) * nw + ne_v * ne + sw_v * sw + se_v * se
}
