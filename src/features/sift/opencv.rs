//! OpenCV's SIFT (`cv::SIFT`, modules/features2d/src/sift.dispatch.cpp and sift.simd.hpp), as
//! `cv2.SIFT_create(contrastThreshold=-10000, edgeThreshold=-10000)` runs it: nOctaveLayers
//! `L = 3`, σ = 1.6, float (`sift_wt = float`) scale space. Written from the algorithm's definition
//! and checked against cv2 (tests/features_sift_opencv.rs); no OpenCV code is copied.
//!
//! 1. Base image: the 8-bit grey input as f32 in 0..255, upsampled ×2 (`INTER_LINEAR`), blurred
//!    with `σ₀ = sqrt(max(σ² − (2·0.5)², 0.01))` (0.5 is the assumed camera blur).
//! 2. Octaves: `nOct = cvRound(log2(min(2W, 2H)) − 2) + 1`; in each, `L + 3` Gaussian images with
//!    incremental blurs `σ_i = σ·k^(i−1)·sqrt(k² − 1)`, `k = 2^(1/L)`; octave `o > 0` starts from
//!    image `L` of octave `o − 1` downsampled with `INTER_NEAREST`. DoG `D_i = G_{i+1} − G_i`.
//! 3. Extrema: DoG layers `1..=L`, pixels at least 5 from the border; `v > 0` and `v ≥` all 26
//!    neighbours, or `v < 0` and `v ≤` all 26 (OpenCV's pre-threshold `⌊0.5·c/L·255⌋` with
//!    `c = −10000` passes everything).
//! 4. Refinement (≤ 5 steps): with `D` scaled by 1/255, gradient by central differences (×½),
//!    Hessian by second differences (cross terms ×¼); offset `x̂ = −H⁻¹∇D` by Cramer's rule in f32
//!    (zero when `det H = 0`); stop when all `|x̂| < 0.5`, else move by `cvRound(x̂)` and reject when
//!    leaving layers `1..=L` or the border. Not converged after 5 steps: rejected. Contrast
//!    `D̂ = D + ½∇D·x̂`; the contrast test `|D̂|·L < c` never rejects; the edge test
//!    `det ≤ 0 || tr²·e ≥ (e+1)²·det` with `e = −10000` rejects exactly the points with
//!    `det(H_xy) ≤ 0`. Keypoint (octave coordinates scaled by `2^o`): `pt = (c + x̂_c, r + x̂_r)·2^o`,
//!    `size = 2σ·2^((layer + x̂_s)/L)·2^o`, `response = |D̂|`.
//! 5. Orientation: on Gaussian image `layer`, radius `cvRound(4.5·s)`, weight
//!    `exp(−(i² + j²)/(2(1.5·s)²))`, `s = size/2/2^o`; gradients `dx = I(x+1) − I(x−1)`,
//!    `dy = I(y−1) − I(y+1)`, angle by OpenCV's `fastAtan2` (a degree-7 polynomial, degrees);
//!    36 bins (`cvRound(angle/10)`), smoothed with `[1, 4, 6, 4, 1]/16` circularly; each local peak
//!    `≥ 0.8·max` gives a keypoint with parabolic bin interpolation, `angle = 360 − 10·bin` degrees.
//! 6. Duplicates (equal pt, size, angle) removed after sorting by x, y, size (descending), angle,
//!    response (descending), octave (descending) — OpenCV's `removeDuplicatedSorted`; then pt and
//!    size are halved (the doubled base image), which maps a doubled-image pixel `p` to `p/2`.
//! 7. Descriptor (4×4 cells × 8 orientation bins) on Gaussian image `layer` of the keypoint's
//!    octave: cell width `3·s`, samples within `radius = cvRound(3s·√2·5/2)` rotated by the keypoint
//!    angle, Gaussian weight `exp(−(c_rot² + r_rot²)/8)` in cell units, trilinear interpolation
//!    over (row, column, orientation); L2 normalise, clip at 0.2·‖h‖, renormalise to 512 and round
//!    to `0..=255` (OpenCV's float descriptors hold these integers).
//!
//! Keypoint coordinates are pixel `(x, y)` of the input image, pixel centres at integers (OpenCV's
//! convention; note the ×2 upsampling makes OpenCV's `p/2` mapping biased by +0.25 px relative to
//! exact pixel-centre geometry — reproduced as is). Angles are degrees, OpenCV's clockwise-positive
//! convention in y-down images.

use std::sync::Mutex;

use super::pyramid::{
    block_extremes, cv_round, downsample_nearest_half, gaussian_blur, gaussian_blur_and_difference, screen_row,
    upsample2_linear, BufferPool, GrayImage,
};
use crate::core::parallel::for_each_unit;

const N_LAYERS: usize = 3;
const SIGMA: f32 = 1.6;
const INIT_SIGMA: f32 = 0.5;
const IMG_BORDER: usize = 5;
const MAX_INTERP_STEPS: usize = 5;
const ORI_HIST_BINS: usize = 36;
const ORI_SIG_FCTR: f32 = 1.5;
const ORI_RADIUS: f32 = 4.5;
const ORI_PEAK_RATIO: f32 = 0.8;
const DESCR_WIDTH: usize = 4;
const DESCR_HIST_BINS: usize = 8;
const DESCR_SCL_FCTR: f32 = 3.0;
const DESCR_MAG_THR: f32 = 0.2;
const INT_DESCR_FCTR: f32 = 512.0;
/// Descriptor length, 4·4·8.
pub const DESCRIPTOR_DIM: usize = DESCR_WIDTH * DESCR_WIDTH * DESCR_HIST_BINS;
const CONTRAST_THRESHOLD: f32 = -10000.0;
const EDGE_THRESHOLD: f32 = -10000.0;

/// One keypoint as OpenCV reports it (after the halving of step 6).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CvKeypoint {
    /// Pixel `(x, y)` in the input image (pixel centres at integers).
    pub pt: [f32; 2],
    /// Diameter in input pixels (OpenCV's `KeyPoint::size`).
    pub size: f32,
    /// Degrees in `[0, 360)`, OpenCV's convention.
    pub angle: f32,
    /// `|D̂|` (OpenCV's `KeyPoint::response`).
    pub response: f32,
    /// Pyramid octave index (0 = the doubled image, i.e. OpenCV's octave −1).
    pub pyr_octave: usize,
    /// Scale-space layer `1..=3`.
    pub layer: usize,
    /// OpenCV's packed `octave` before the halving (used only for OpenCV's sort order).
    packed_octave: i32,
}

/// The scale space: per octave the Gaussian images the keypoints live on and the DoG layers.
pub struct Pyramid {
    /// `gauss[o][i]` is Gaussian image `i + 1` of octave `o`, `i in 0..L`: the layers `1..=L` that
    /// orientation and descriptor read (images `0`, `L + 1` and `L + 2` only feed the DoG).
    gauss: Vec<Vec<GrayImage>>,
    /// `dog[o][i] = G_{i+1} − G_i`, `i in 0..L+2`.
    pub dog: Vec<Vec<GrayImage>>,
}

impl Pyramid {
    /// Gaussian image `layer` (`1..=L`) of octave `o`.
    #[inline]
    pub fn gaussian(&self, o: usize, layer: usize) -> &GrayImage {
        &self.gauss[o][layer - 1]
    }
}

/// Builds OpenCV's Gaussian and DoG pyramids from an 8-bit-valued grey image (row-major
/// `(h, w)`, values 0..255 as f32). `w, h ≥ 1`.
pub fn build_pyramid(pixels: &[f32], w: usize, h: usize) -> Pyramid {
    let src = GrayImage { width: w, height: h, pixels: pixels.to_vec() };
    let dbl = upsample2_linear(&src);
    let sig_diff = (SIGMA * SIGMA - INIT_SIGMA * INIT_SIGMA * 4.0).max(0.01).sqrt();
    let base = gaussian_blur(&dbl, sig_diff as f64);
    drop(dbl);
    let n_oct = (cv_round((base.width.min(base.height) as f64).ln() / 2f64.ln() - 2.0) + 1).max(1) as usize;
    let sigma = SIGMA as f64;
    let k = 2f64.powf(1.0 / N_LAYERS as f64);
    let mut sig = [sigma; N_LAYERS + 3];
    for (i, s) in sig.iter_mut().enumerate().skip(1) {
        let prev = k.powf((i - 1) as f64) * sigma;
        let total = prev * k;
        *s = (total * total - prev * prev).sqrt();
    }
    let mut pool = BufferPool::default();
    let mut gauss: Vec<Vec<GrayImage>> = Vec::with_capacity(n_oct);
    let mut dog: Vec<Vec<GrayImage>> = Vec::with_capacity(n_oct);
    let mut first = Some(base);
    for o in 0..n_oct {
        let start = if o == 0 {
            first.take().unwrap()
        } else {
            let prev = &gauss[o - 1][N_LAYERS - 1];
            if prev.width < 2 || prev.height < 2 {
                break;
            }
            downsample_nearest_half(prev)
        };
        let mut kept = Vec::with_capacity(N_LAYERS);
        let mut diffs = Vec::with_capacity(N_LAYERS + 2);
        let mut current = start;
        for (i, s) in sig.iter().enumerate().skip(1) {
            // G_i from G_{i−1}, and D_{i−1} = G_i − G_{i−1} with it.
            let (next, d) = gaussian_blur_and_difference(&current, *s, &mut pool);
            diffs.push(d);
            let done = std::mem::replace(&mut current, next);
            if (1..=N_LAYERS).contains(&(i - 1)) {
                kept.push(done);
            } else {
                pool.give(done.pixels);
            }
        }
        pool.give(current.pixels);
        gauss.push(kept);
        dog.push(diffs);
    }
    Pyramid { gauss, dog }
}

/// OpenCV's `fastAtan2(y, x)` in degrees, `[0, 360]`. Written with selects instead of branches so
/// that sample loops using it vectorise (the same operations either way).
#[inline(always)]
pub fn fast_atan2_deg(y: f32, x: f32) -> f32 {
    const R2D: f32 = (180.0 / std::f64::consts::PI) as f32;
    let p1 = 0.999_787_84_f32 * R2D;
    let p3 = -0.325_808_4_f32 * R2D;
    let p5 = 0.155_578_65_f32 * R2D;
    let p7 = -0.044_326_556_f32 * R2D;
    let eps = f64::EPSILON as f32;
    let (ax, ay) = (x.abs(), y.abs());
    let steep = ax < ay;
    let (num, den) = if steep { (ax, ay) } else { (ay, ax) };
    let c = num / (den + eps);
    let c2 = c * c;
    let t = (((p7 * c2 + p5) * c2 + p3) * c2 + p1) * c;
    let a = if steep { 90.0 - t } else { t };
    let a = if x < 0.0 { 180.0 - a } else { a };
    if y < 0.0 {
        360.0 - a
    } else {
        a
    }
}

#[inline]
fn round_f32(v: f32) -> i32 {
    v.round_ties_even() as i32
}

/// Step 4 for the extremum at (layer, r, c) of octave `o`; returns the keypoint (octave
/// coordinates ×2^o, before the halving) and the final integer (layer, r, c).
fn adjust_local_extremum(
    dog: &[GrayImage],
    o: usize,
    mut layer: usize,
    mut r: usize,
    mut c: usize,
) -> Option<(CvKeypoint, usize, usize, usize)> {
    let img_scale = 1.0f32 / 255.0;
    let deriv_scale = img_scale * 0.5;
    let second_deriv_scale = img_scale;
    let cross_deriv_scale = img_scale * 0.25;
    let (mut xi, mut xr, mut xc) = (0f32, 0f32, 0f32);
    let mut i = 0;
    let (w, h) = (dog[layer].width, dog[layer].height);
    while i < MAX_INTERP_STEPS {
        let (img, prev, next) = (&dog[layer], &dog[layer - 1], &dog[layer + 1]);
        let d = [
            (img.at(c + 1, r) - img.at(c - 1, r)) * deriv_scale,
            (img.at(c, r + 1) - img.at(c, r - 1)) * deriv_scale,
            (next.at(c, r) - prev.at(c, r)) * deriv_scale,
        ];
        let v2 = img.at(c, r) * 2.0;
        let dxx = (img.at(c + 1, r) + img.at(c - 1, r) - v2) * second_deriv_scale;
        let dyy = (img.at(c, r + 1) + img.at(c, r - 1) - v2) * second_deriv_scale;
        let dss = (next.at(c, r) + prev.at(c, r) - v2) * second_deriv_scale;
        let dxy = (img.at(c + 1, r + 1) - img.at(c - 1, r + 1) - img.at(c + 1, r - 1) + img.at(c - 1, r - 1))
            * cross_deriv_scale;
        let dxs = (next.at(c + 1, r) - next.at(c - 1, r) - prev.at(c + 1, r) + prev.at(c - 1, r)) * cross_deriv_scale;
        let dys = (next.at(c, r + 1) - next.at(c, r - 1) - prev.at(c, r + 1) + prev.at(c, r - 1)) * cross_deriv_scale;
        let a = [[dxx, dxy, dxs], [dxy, dyy, dys], [dxs, dys, dss]];
        let x = solve3(&a, &d);
        xi = -x[2];
        xr = -x[1];
        xc = -x[0];
        if xi.abs() < 0.5 && xr.abs() < 0.5 && xc.abs() < 0.5 {
            break;
        }
        let big = (i32::MAX / 3) as f32;
        if xi.abs() > big || xr.abs() > big || xc.abs() > big {
            return None;
        }
        let nc = c as i64 + round_f32(xc) as i64;
        let nr = r as i64 + round_f32(xr) as i64;
        let nl = layer as i64 + round_f32(xi) as i64;
        if nl < 1
            || nl > N_LAYERS as i64
            || nc < IMG_BORDER as i64
            || nc >= (w - IMG_BORDER) as i64
            || nr < IMG_BORDER as i64
            || nr >= (h - IMG_BORDER) as i64
        {
            return None;
        }
        c = nc as usize;
        r = nr as usize;
        layer = nl as usize;
        i += 1;
    }
    if i >= MAX_INTERP_STEPS {
        return None;
    }
    let (img, prev, next) = (&dog[layer], &dog[layer - 1], &dog[layer + 1]);
    let d = [
        (img.at(c + 1, r) - img.at(c - 1, r)) * deriv_scale,
        (img.at(c, r + 1) - img.at(c, r - 1)) * deriv_scale,
        (next.at(c, r) - prev.at(c, r)) * deriv_scale,
    ];
    let t = d[0] * xc + d[1] * xr + d[2] * xi;
    let contr = img.at(c, r) * img_scale + t * 0.5;
    if contr.abs() * (N_LAYERS as f32) < CONTRAST_THRESHOLD {
        return None;
    }
    let v2 = img.at(c, r) * 2.0;
    let dxx = (img.at(c + 1, r) + img.at(c - 1, r) - v2) * second_deriv_scale;
    let dyy = (img.at(c, r + 1) + img.at(c, r - 1) - v2) * second_deriv_scale;
    let dxy =
        (img.at(c + 1, r + 1) - img.at(c - 1, r + 1) - img.at(c + 1, r - 1) + img.at(c - 1, r - 1)) * cross_deriv_scale;
    let tr = dxx + dyy;
    let det = dxx * dyy - dxy * dxy;
    if det <= 0.0 || tr * tr * EDGE_THRESHOLD >= (EDGE_THRESHOLD + 1.0) * (EDGE_THRESHOLD + 1.0) * det {
        return None;
    }
    let scale = (1u32 << o) as f32;
    let kp = CvKeypoint {
        pt: [(c as f32 + xc) * scale, (r as f32 + xr) * scale],
        size: SIGMA * 2f32.powf((layer as f32 + xi) / N_LAYERS as f32) * scale * 2.0,
        angle: 0.0,
        response: contr.abs(),
        pyr_octave: o,
        layer,
        packed_octave: o as i32 + ((layer as i32) << 8) + (round_f32((xi + 0.5) * 255.0) << 16),
    };
    Some((kp, layer, r, c))
}

/// `x = A⁻¹ b` by Cramer's rule in f32 (OpenCV's `Matx33f::solve(…, DECOMP_LU)`); zero when
/// `det A = 0`.
fn solve3(a: &[[f32; 3]; 3], b: &[f32; 3]) -> [f32; 3] {
    let det = a[0][0] * (a[1][1] * a[2][2] - a[2][1] * a[1][2]) - a[0][1] * (a[1][0] * a[2][2] - a[2][0] * a[1][2])
        + a[0][2] * (a[1][0] * a[2][1] - a[2][0] * a[1][1]);
    if det == 0.0 {
        return [0.0; 3];
    }
    let d = 1.0 / det;
    [
        d * (b[0] * (a[1][1] * a[2][2] - a[1][2] * a[2][1]) - a[0][1] * (b[1] * a[2][2] - a[1][2] * b[2])
            + a[0][2] * (b[1] * a[2][1] - a[1][1] * b[2])),
        d * (a[0][0] * (b[1] * a[2][2] - a[1][2] * b[2]) - b[0] * (a[1][0] * a[2][2] - a[1][2] * a[2][0])
            + a[0][2] * (a[1][0] * b[2] - b[1] * a[2][0])),
        d * (a[0][0] * (a[1][1] * b[2] - b[1] * a[2][1]) - a[0][1] * (a[1][0] * b[2] - b[1] * a[2][0])
            + b[0] * (a[1][0] * a[2][1] - a[1][1] * a[2][0])),
    ]
}

/// Lanes per block of the sample loops: the rows are padded to a multiple of it so that every block
/// is a fixed-size, fully vectorised loop (rows hold ≤ 2·radius + 1 samples, often fewer than 64).
const LANES: usize = 16;
const LANE_INDEX: [f32; LANES] = [0., 1., 2., 3., 4., 5., 6., 7., 8., 9., 10., 11., 12., 13., 14., 15.];

/// Buffers for the sample loops of the orientation histogram and the descriptor.
#[derive(Default)]
pub struct SampleScratch {
    rows: RowCopies,
    out: SampleRows,
}

/// Per-sample outputs of one row.
#[derive(Default)]
struct SampleRows {
    v: [Vec<f32>; 4],
    ok: Vec<bool>,
}

impl SampleRows {
    /// Output rows of `padded` samples.
    fn get(&mut self, padded: usize) -> ([&mut [f32]; 4], &mut [bool]) {
        for v in &mut self.v {
            v.resize(padded, 0.0);
        }
        self.ok.resize(padded, false);
        let [a, b, c, d] = &mut self.v;
        ([&mut a[..padded], &mut b[..padded], &mut c[..padded], &mut d[..padded]], &mut self.ok[..padded])
    }
}

/// Zero-padded copies of image rows, for the rare rows whose padded sample run would run past the
/// end of the plane.
#[derive(Default)]
struct RowCopies {
    mid: Vec<f32>,
    up: Vec<f32>,
    dn: Vec<f32>,
}

impl RowCopies {
    /// The inputs of one row of gradient samples at columns `x0..x0 + count` of row `y`, padded to a
    /// multiple of [`LANES`] (returned): `[row y from column x0 − 1 (padded + 2 values), row y − 1
    /// from x0, row y + 1 from x0]`. Values past `count` are whatever follows in the plane (the
    /// callers ignore those lanes). `1 ≤ x0`, `x0 + count < w`, `1 ≤ y < h − 1`.
    fn get<'a>(&'a mut self, img: &'a GrayImage, y: usize, x0: usize, count: usize) -> ([&'a [f32]; 3], usize) {
        let padded = count.next_multiple_of(LANES);
        let (w, data) = (img.width, &img.pixels[..]);
        let (m0, u0, d0) = (y * w + x0 - 1, (y - 1) * w + x0, (y + 1) * w + x0);
        if d0 + padded <= data.len() {
            return ([&data[m0..m0 + padded + 2], &data[u0..u0 + padded], &data[d0..d0 + padded]], padded);
        }
        let fill = |buf: &mut Vec<f32>, src: &[f32], len: usize| {
            buf.clear();
            buf.extend_from_slice(src);
            buf.resize(len, 0.0);
        };
        fill(&mut self.mid, &data[m0..m0 + count + 2], padded + 2);
        fill(&mut self.up, &data[u0..u0 + count], padded);
        fill(&mut self.dn, &data[d0..d0 + count], padded);
        ([&self.mid[..], &self.up[..], &self.dn[..]], padded)
    }
}

/// Step 5: the smoothed 36-bin histogram at integer `(x, y)`; returns its maximum.
fn orientation_hist(
    img: &GrayImage,
    x: usize,
    y: usize,
    radius: i64,
    sigma: f32,
    hist: &mut [f32; ORI_HIST_BINS],
    scratch: &mut SampleScratch,
) -> f32 {
    let n = ORI_HIST_BINS;
    let expf_scale = -1.0f32 / (2.0 * sigma * sigma);
    let mut temp = [0f32; ORI_HIST_BINS + 4];
    let (w, h) = (img.width as i64, img.height as i64);
    let (x, y) = (x as i64, y as i64);
    for i in -radius..=radius {
        let yy = y + i;
        if yy <= 0 || yy >= h - 1 {
            continue;
        }
        // Columns x + j inside 1..w − 1.
        let (j0, j1) = ((-radius).max(1 - x), radius.min(w - 2 - x));
        if j0 > j1 {
            continue;
        }
        let count = (j1 - j0 + 1) as usize;
        let (rows, padded) = scratch.rows.get(img, yy as usize, (x + j0) as usize, count);
        let ([wmag, ori, _, _], _) = scratch.out.get(padded);
        orientation_samples(rows, (i * i) as f32, j0 as f32, expf_scale, wmag, ori);
        for (&wm, &o) in wmag[..count].iter().zip(&ori[..count]) {
            let mut bin = round_f32((n as f32 / 360.0) * o);
            if bin >= n as i32 {
                bin -= n as i32;
            }
            if bin < 0 {
                bin += n as i32;
            }
            temp[bin as usize + 2] += wm;
        }
    }
    temp[1] = temp[n + 1];
    temp[0] = temp[n];
    temp[n + 2] = temp[2];
    temp[n + 3] = temp[3];
    let mut maxval = 0f32;
    for i in 0..n {
        let t = &temp[i..i + 5];
        hist[i] = (t[0] + t[4]) * (1.0 / 16.0) + (t[1] + t[3]) * (4.0 / 16.0) + t[2] * (6.0 / 16.0);
        maxval = if i == 0 { hist[0] } else { maxval.max(hist[i]) };
    }
    maxval
}

crate::core::simd::multiversion! {
    /// One row of orientation samples (a multiple of [`LANES`]): `rows = [row y (from column
    /// x0 − 1), row y − 1, row y + 1 (from x0)]`; sample `k` is column `x0 + k`, offset `j = j0 + k`
    /// from the centre, `i2 = i²`.
    /// `wmag[k]` = Gaussian weight × gradient magnitude, `ori[k]` = gradient angle in degrees.
    fn orientation_samples(rows: [&[f32]; 3], i2: f32, j0: f32, expf_scale: f32, wmag: &mut [f32], ori: &mut [f32]) {
        let [mid, up, dn] = rows;
        for b in (0..wmag.len()).step_by(LANES) {
            let jb = j0 + b as f32;
            let (wmag, ori) = (&mut wmag[b..b + LANES], &mut ori[b..b + LANES]);
            let (mid, up, dn) = (&mid[b..b + LANES + 2], &up[b..b + LANES], &dn[b..b + LANES]);
            for l in 0..LANES {
                let dx = mid[l + 2] - mid[l];
                let dy = up[l] - dn[l];
                let j = jb + LANE_INDEX[l];
                let wgt = crate::core::real::exp_f32((i2 + j * j) * expf_scale);
                ori[l] = fast_atan2_deg(dy, dx);
                wmag[l] = wgt * (dx * dx + dy * dy).sqrt();
            }
        }
    }
}

/// A refined extremum before orientation assignment (steps 3–4): the keypoint with `angle` unset
/// and where its orientation histogram is taken.
#[derive(Debug, Clone, Copy)]
pub struct Candidate {
    /// The keypoint, `angle = 0` (octave coordinates ×2^o, before the halving of step 6).
    pub kp: CvKeypoint,
    /// Integer position (layer, row, column) in its octave after refinement.
    at: (usize, usize, usize),
}

/// Steps 3–4: every refined extremum, sorted as step 6 sorts (x, y, size descending, response
/// descending, octave descending; the angle is not known yet).
pub fn detect_candidates(pyr: &Pyramid) -> Vec<Candidate> {
    // Work units: (octave, band of 32 rows), all layers.
    const ROWS: usize = 32;
    let mut units = Vec::new();
    for (o, dog) in pyr.dog.iter().enumerate() {
        let h = dog[0].height;
        if h <= 2 * IMG_BORDER || dog[0].width <= 2 * IMG_BORDER {
            continue;
        }
        let mut r = IMG_BORDER;
        while r < h - IMG_BORDER {
            units.push((o, r, (r + ROWS).min(h - IMG_BORDER)));
            r += ROWS;
        }
    }
    let slots: Vec<Mutex<Vec<Candidate>>> = units.iter().map(|_| Mutex::new(Vec::new())).collect();
    for_each_unit(units.len(), |u| {
        let (o, r0, r1) = units[u];
        let dog = &pyr.dog[o];
        let w = dog[0].width;
        let mut out = Vec::new();
        // Per DoG layer, the max / min of the 3×3 block around each pixel of the current row.
        let mut hi = vec![vec![0f32; w]; N_LAYERS + 2];
        let mut lo = vec![vec![0f32; w]; N_LAYERS + 2];
        let mut pass = vec![false; w];
        let mut col = vec![0f32; 2 * w];
        for r in r0..r1 {
            for (p, plane) in dog.iter().enumerate() {
                block_extremes(plane, r, &mut col, &mut hi[p], &mut lo[p]);
            }
            for layer in 1..=N_LAYERS {
                // Screen with the 3×3×3 max / min including the centre (branch-free, vectorised):
                // `v ≥` all 26 neighbours implies that `v` is the block's max (`≤` all: its min).
                // Only the few voxels that pass get the exact test, so the candidates are unchanged.
                let row = dog[layer].row(r);
                let his = [&hi[layer - 1][..], &hi[layer][..], &hi[layer + 1][..]];
                let los = [&lo[layer - 1][..], &lo[layer][..], &lo[layer + 1][..]];
                screen_row(row, his, los, IMG_BORDER, w - IMG_BORDER, &mut pass);
                let (cur, prev, next) = (&dog[layer], &dog[layer - 1], &dog[layer + 1]);
                for c in IMG_BORDER..w - IMG_BORDER {
                    if !pass[c] || !is_extremum(row[c], c, r, cur, prev, next) {
                        continue;
                    }
                    if let Some((kp, l1, r1_, c1)) = adjust_local_extremum(dog, o, layer, r, c) {
                        out.push(Candidate { kp, at: (l1, r1_, c1) });
                    }
                }
            }
        }
        *slots[u].lock().unwrap() = out;
    });
    let mut cands: Vec<Candidate> = slots.into_iter().flat_map(|s| s.into_inner().unwrap()).collect();
    // Candidates all have angle 0, so this is step 6's order without the angle key.
    cands.sort_by(|a, b| opencv_order(&a.kp, &b.kp));
    cands
}

/// Step 6's sort (OpenCV's `KeypointGreater`): x, y, size descending, angle, response descending,
/// octave descending.
fn opencv_order(a: &CvKeypoint, b: &CvKeypoint) -> std::cmp::Ordering {
    a.pt[0]
        .total_cmp(&b.pt[0])
        .then(a.pt[1].total_cmp(&b.pt[1]))
        .then(b.size.total_cmp(&a.size))
        .then(a.angle.total_cmp(&b.angle))
        .then(b.response.total_cmp(&a.response))
        .then(b.packed_octave.cmp(&a.packed_octave))
}

/// Step 5: the orientations (degrees, OpenCV's convention) candidate `c` produces, in histogram
/// bin order; empty when its smoothed histogram has no strict local peak.
pub fn orientations(pyr: &Pyramid, c: &Candidate, angles: &mut Vec<f32>, scratch: &mut SampleScratch) {
    angles.clear();
    let o = c.kp.pyr_octave;
    let (l1, r1, c1) = c.at;
    let scl_octv = c.kp.size * 0.5 / (1u32 << o) as f32;
    let mut hist = [0f32; ORI_HIST_BINS];
    let omax = orientation_hist(
        pyr.gaussian(o, l1),
        c1,
        r1,
        round_f32(ORI_RADIUS * scl_octv) as i64,
        ORI_SIG_FCTR * scl_octv,
        &mut hist,
        scratch,
    );
    let mag_thr = omax * ORI_PEAK_RATIO;
    let n = ORI_HIST_BINS;
    for j in 0..n {
        let l = if j > 0 { j - 1 } else { n - 1 };
        let r2 = if j < n - 1 { j + 1 } else { 0 };
        if hist[j] > hist[l] && hist[j] > hist[r2] && hist[j] >= mag_thr {
            let mut bin = j as f32 + 0.5 * (hist[l] - hist[r2]) / (hist[l] - 2.0 * hist[j] + hist[r2]);
            bin = if bin < 0.0 {
                n as f32 + bin
            } else if bin >= n as f32 {
                bin - n as f32
            } else {
                bin
            };
            let mut angle = 360.0 - (360.0 / n as f32) * bin;
            if (angle - 360.0).abs() < f32::EPSILON {
                angle = 0.0;
            }
            angles.push(angle);
        }
    }
}

/// Step 6's halving: doubled-image coordinates and size to input-image ones.
fn halve(mut k: CvKeypoint) -> CvKeypoint {
    k.pt = [k.pt[0] * 0.5, k.pt[1] * 0.5];
    k.size *= 0.5;
    k
}

/// Steps 3–6: the keypoints of the pyramid, in OpenCV's final order.
pub fn detect(pyr: &Pyramid) -> Vec<CvKeypoint> {
    let cands = detect_candidates(pyr);
    const CHUNK: usize = 256;
    let slots: Vec<Mutex<Vec<CvKeypoint>>> = (0..cands.len().div_ceil(CHUNK)).map(|_| Mutex::new(Vec::new())).collect();
    for_each_unit(slots.len(), |u| {
        let mut out = Vec::new();
        let mut angles = Vec::new();
        let mut scratch = SampleScratch::default();
        for c in &cands[u * CHUNK..((u + 1) * CHUNK).min(cands.len())] {
            orientations(pyr, c, &mut angles, &mut scratch);
            out.extend(angles.iter().map(|&angle| CvKeypoint { angle, ..c.kp }));
        }
        *slots[u].lock().unwrap() = out;
    });
    let mut kps: Vec<CvKeypoint> = slots.into_iter().flat_map(|s| s.into_inner().unwrap()).collect();
    // removeDuplicatedSorted.
    kps.sort_by(opencv_order);
    kps.dedup_by(|b, a| a.pt == b.pt && a.size == b.size && a.angle == b.angle);
    kps.into_iter().map(halve).collect()
}

/// Steps 3–6 followed by greedy radius NMS (radius `> 0`) and the `limit` strongest (0 = all),
/// with orientations computed only for the keypoints NMS would keep.
///
/// Equal to `radius_nms` + truncation on [`detect`]'s output: the copies of one extremum (one per
/// orientation peak) share position and response, so NMS keeps the first of them in
/// [`detect`]'s order — the smallest angle — and drops the others; an extremum without any peak
/// produces no keypoint and so suppresses nothing. Visiting candidates in response order and
/// asking for the orientations only of those about to be kept gives the same survivors.
/// (tests/features_sift_opencv.rs checks the equality on photographs.)
///
/// The orientations are computed in parallel for the survivors of a first NMS pass that assumes
/// every candidate has a peak (almost all do); the real pass then only looks them up, computing the
/// few it still needs — the result depends only on the candidates, not on the threads.
pub fn detect_nms(pyr: &Pyramid, radius: f32, limit: usize) -> crate::core::error::Result<Vec<CvKeypoint>> {
    let cands = detect_candidates(pyr);
    let pts: Vec<[f32; 2]> = cands.iter().map(|c| halve(c.kp).pt).collect();
    let resp: Vec<f32> = cands.iter().map(|c| c.kp.response).collect();
    // The smallest angle of each candidate's peaks (None: no peak), once known.
    let smallest_angle = |i: usize, angles: &mut Vec<f32>, scratch: &mut SampleScratch| {
        orientations(pyr, &cands[i], angles, scratch);
        angles.iter().copied().min_by(f32::total_cmp)
    };
    let mut angle_of: Vec<Option<Option<f32>>> = vec![None; cands.len()];
    let likely = crate::features::nms::radius_nms_filtered(&pts, &resp, radius, limit, |_| true)?;
    const CHUNK: usize = 64;
    let slots: Vec<Mutex<Vec<Option<f32>>>> =
        (0..likely.len().div_ceil(CHUNK)).map(|_| Mutex::new(Vec::new())).collect();
    for_each_unit(slots.len(), |u| {
        let (mut angles, mut scratch) = (Vec::new(), SampleScratch::default());
        let found = likely[u * CHUNK..((u + 1) * CHUNK).min(likely.len())]
            .iter()
            .map(|&i| smallest_angle(i, &mut angles, &mut scratch))
            .collect();
        *slots[u].lock().unwrap() = found;
    });
    for (&i, a) in likely.iter().zip(slots.into_iter().flat_map(|s| s.into_inner().unwrap())) {
        angle_of[i] = Some(a);
    }
    let (mut angles, mut scratch) = (Vec::new(), SampleScratch::default());
    let keep = crate::features::nms::radius_nms_filtered(&pts, &resp, radius, limit, |i| {
        let a = *angle_of[i].get_or_insert_with(|| smallest_angle(i, &mut angles, &mut scratch));
        a.is_some()
    })?;
    Ok(keep.into_iter().map(|i| halve(CvKeypoint { angle: angle_of[i].flatten().unwrap(), ..cands[i].kp })).collect())
}

/// `v > 0` and `v ≥` its 26 neighbours, or `v < 0` and `v ≤` them (in-layer neighbours first).
#[inline]
fn is_extremum(v: f32, c: usize, r: usize, cur: &GrayImage, prev: &GrayImage, next: &GrayImage) -> bool {
    let w = cur.width;
    let idx = r * w + c;
    let offs = [idx - w - 1, idx - w, idx - w + 1, idx - 1, idx + 1, idx + w - 1, idx + w, idx + w + 1];
    if v > 0.0 {
        offs.iter().all(|&i| v >= cur.pixels[i])
            && v >= prev.pixels[idx]
            && v >= next.pixels[idx]
            && offs.iter().all(|&i| v >= prev.pixels[i] && v >= next.pixels[i])
    } else if v < 0.0 {
        offs.iter().all(|&i| v <= cur.pixels[i])
            && v <= prev.pixels[idx]
            && v <= next.pixels[idx]
            && offs.iter().all(|&i| v <= prev.pixels[i] && v <= next.pixels[i])
    } else {
        false
    }
}

/// Step 7: the 128 descriptor values (integers 0..=255 as f32) of keypoint `kp` into `dst`.
pub fn describe(pyr: &Pyramid, kp: &CvKeypoint, dst: &mut [f32], scratch: &mut SampleScratch) {
    // Back to octave coordinates: OpenCV's octave = pyr_octave − 1, scale 2^(1 − pyr_octave).
    let octave = kp.pyr_octave as i32 - 1;
    let scale = if octave >= 0 { 1.0 / (1u32 << octave) as f32 } else { (1u32 << (-octave)) as f32 };
    let size = kp.size * scale;
    let ptf = [kp.pt[0] * scale, kp.pt[1] * scale];
    let img = pyr.gaussian(kp.pyr_octave, kp.layer);
    let mut angle = 360.0 - kp.angle;
    if (angle - 360.0).abs() < f32::EPSILON {
        angle = 0.0;
    }
    calc_descriptor(img, ptf, angle, size * 0.5, dst, scratch);
}

fn calc_descriptor(img: &GrayImage, ptf: [f32; 2], ori: f32, scl: f32, dst: &mut [f32], scratch: &mut SampleScratch) {
    let d = DESCR_WIDTH as i64;
    let n = DESCR_HIST_BINS;
    let pt = [round_f32(ptf[0]) as i64, round_f32(ptf[1]) as i64];
    let ang = ori * (std::f64::consts::PI / 180.0) as f32;
    let (mut cos_t, mut sin_t) = (ang.cos(), ang.sin());
    let bins_per_rad = n as f32 / 360.0;
    let exp_scale = -1.0f32 / (d as f32 * d as f32 * 0.5);
    let hist_width = DESCR_SCL_FCTR * scl;
    let mut radius = round_f32(hist_width * std::f32::consts::SQRT_2 * (d + 1) as f32 * 0.5) as i64;
    let (rows, cols) = (img.height as i64, img.width as i64);
    radius = radius.min(((cols * cols + rows * rows) as f64).sqrt() as i64);
    cos_t /= hist_width;
    sin_t /= hist_width;
    let du = DESCR_WIDTH;
    let mut hist = [0f32; (DESCR_WIDTH + 2) * (DESCR_WIDTH + 2) * (DESCR_HIST_BINS + 2)];
    let consts = DescriptorConsts { cos_t, sin_t, exp_scale, ori, bins_per_rad };
    for i in -radius..=radius {
        let r = pt[1] + i;
        if r <= 0 || r >= rows - 1 {
            continue;
        }
        // Columns pt.x + j inside 1..cols − 1, and offsets j that can fall inside the cells
        // (`rbin = j·sin + i·cos + d/2 − ½` and `cbin = j·cos − i·sin + d/2 − ½` in (−1, d)),
        // widened by a sample for rounding; the exact test per sample decides.
        let (mut j0, mut j1) = ((-radius).max(1 - pt[0]), radius.min(cols - 2 - pt[0]));
        let (lo, hi) = (-1.0 - (d / 2) as f32 + 0.5, d as f32 - (d / 2) as f32 + 0.5);
        for (slope, offset) in [(sin_t, i as f32 * cos_t), (cos_t, -(i as f32) * sin_t)] {
            if slope.abs() > 1e-6 {
                let (a, b) = ((lo - offset) / slope, (hi - offset) / slope);
                let (a, b) = (a.min(b), a.max(b));
                j0 = j0.max(a.floor() as i64 - 1);
                j1 = j1.min(b.ceil() as i64 + 1);
            }
        }
        if j0 > j1 {
            continue;
        }
        let count = (j1 - j0 + 1) as usize;
        let (rows, padded) = scratch.rows.get(img, r as usize, (pt[0] + j0) as usize, count);
        let (out, ok) = scratch.out.get(padded);
        descriptor_samples(rows, i as f32, j0 as f32, &consts, out, ok);
        let ([rbin, cbin, obin, mag], ok) = scratch.out.get(padded);
        descriptor_accumulate([&rbin[..count], &cbin[..count], &obin[..count], &mag[..count]], &ok[..count], &mut hist);
    }
    for i in 0..du {
        for j in 0..du {
            let idx = ((i + 1) * (du + 2) + (j + 1)) * (n + 2);
            hist[idx] += hist[idx + n];
            hist[idx + 1] += hist[idx + n + 1];
            for k in 0..n {
                dst[(i * du + j) * n + k] = hist[idx + k];
            }
        }
    }
    let len = du * du * n;
    let nrm2: f32 = dst[..len].iter().map(|v| v * v).sum();
    let thr = nrm2.sqrt() * DESCR_MAG_THR;
    let mut nrm2 = 0f32;
    for v in dst[..len].iter_mut() {
        *v = v.min(thr);
        nrm2 += *v * *v;
    }
    let nrm = INT_DESCR_FCTR / nrm2.sqrt().max(f32::EPSILON);
    for v in dst[..len].iter_mut() {
        *v = (round_f32(*v * nrm)).clamp(0, 255) as f32;
    }
}

/// The per-keypoint constants of [`descriptor_samples`].
struct DescriptorConsts {
    /// `cos θ / hist_width`, `sin θ / hist_width`.
    cos_t: f32,
    sin_t: f32,
    /// `−1 / (0.5·d²)`.
    exp_scale: f32,
    /// Keypoint angle, degrees.
    ori: f32,
    bins_per_rad: f32,
}

crate::core::simd::multiversion! {
    /// One row `i` of descriptor samples (a multiple of [`LANES`]): `rows = [row (from column
    /// c0 − 1), row − 1, row + 1 (from c0)]`; sample `k` is column `c0 + k`, offset `j = j0 + k`. Writes the (row, column,
    /// orientation) bin coordinates, the weighted magnitude and whether the sample falls inside the
    /// 4×4 cells (`out = [rbin, cbin, obin, mag]`).
    fn descriptor_samples(rows: [&[f32]; 3], i: f32, j0: f32, k: &DescriptorConsts, out: [&mut [f32]; 4], ok: &mut [bool]) {
        let [mid, up, dn] = rows;
        let [rbin, cbin, obin, mag] = out;
        let d = DESCR_WIDTH as f32;
        let half = (DESCR_WIDTH / 2) as f32;
        for b in (0..ok.len()).step_by(LANES) {
            let jb = j0 + b as f32;
            let (mid, up, dn) = (&mid[b..b + LANES + 2], &up[b..b + LANES], &dn[b..b + LANES]);
            let ok = &mut ok[b..b + LANES];
            let (rbin, cbin) = (&mut rbin[b..b + LANES], &mut cbin[b..b + LANES]);
            let (obin, mag) = (&mut obin[b..b + LANES], &mut mag[b..b + LANES]);
            for l in 0..LANES {
                let j = jb + LANE_INDEX[l];
                let c_rot = j * k.cos_t - i * k.sin_t;
                let r_rot = j * k.sin_t + i * k.cos_t;
                let rb = r_rot + half - 0.5;
                let cb = c_rot + half - 0.5;
                ok[l] = (rb > -1.0) & (rb < d) & (cb > -1.0) & (cb < d);
                let dx = mid[l + 2] - mid[l];
                let dy = up[l] - dn[l];
                let wgt = crate::core::real::exp_f32((c_rot * c_rot + r_rot * r_rot) * k.exp_scale);
                let o = fast_atan2_deg(dy, dx);
                rbin[l] = rb;
                cbin[l] = cb;
                obin[l] = (o - k.ori) * k.bins_per_rad;
                mag[l] = (dx * dx + dy * dy).sqrt() * wgt;
            }
        }
    }
}

crate::core::simd::multiversion! {
    /// Trilinear accumulation of one row of samples into the `(d+2)×(d+2)×(n+2)` histogram.
    fn descriptor_accumulate(samples: [&[f32]; 4], ok: &[bool], hist: &mut [f32]) {
        let [rbin, cbin, obin, mag] = samples;
        let (du, n) = (DESCR_WIDTH, DESCR_HIST_BINS);
        for x in 0..ok.len() {
            if !ok[x] {
                continue;
            }
            let (mut rb, mut cb, mut ob, mag) = (rbin[x], cbin[x], obin[x], mag[x]);
            let r0 = rb.floor();
            let c0 = cb.floor();
            let o0f = ob.floor();
            rb -= r0;
            cb -= c0;
            ob -= o0f;
            let (r0, c0) = (r0 as i64, c0 as i64);
            let mut o0 = o0f as i64;
            if o0 < 0 {
                o0 += n as i64;
            }
            if o0 >= n as i64 {
                o0 -= n as i64;
            }
            let v_r1 = mag * rb;
            let v_r0 = mag - v_r1;
            let v_rc11 = v_r1 * cb;
            let v_rc10 = v_r1 - v_rc11;
            let v_rc01 = v_r0 * cb;
            let v_rc00 = v_r0 - v_rc01;
            let v_rco111 = v_rc11 * ob;
            let v_rco110 = v_rc11 - v_rco111;
            let v_rco101 = v_rc10 * ob;
            let v_rco100 = v_rc10 - v_rco101;
            let v_rco011 = v_rc01 * ob;
            let v_rco010 = v_rc01 - v_rco011;
            let v_rco001 = v_rc00 * ob;
            let v_rco000 = v_rc00 - v_rco001;
            let idx = (((r0 + 1) as usize * (du + 2) + (c0 + 1) as usize) * (n + 2)) + o0 as usize;
            hist[idx] += v_rco000;
            hist[idx + 1] += v_rco001;
            hist[idx + (n + 2)] += v_rco010;
            hist[idx + (n + 3)] += v_rco011;
            hist[idx + (du + 2) * (n + 2)] += v_rco100;
            hist[idx + (du + 2) * (n + 2) + 1] += v_rco101;
            hist[idx + (du + 3) * (n + 2)] += v_rco110;
            hist[idx + (du + 3) * (n + 2) + 1] += v_rco111;
        }
    }
}

/// Descriptors of `kps` (row-major `(N, 128)`), in fixed units of 64 keypoints.
pub fn describe_all(pyr: &Pyramid, kps: &[CvKeypoint]) -> Vec<f32> {
    const UNIT: usize = 64;
    let mut out = vec![0f32; kps.len() * DESCRIPTOR_DIM];
    let p = crate::core::parallel::SharedMut(out.as_mut_ptr());
    for_each_unit(kps.len().div_ceil(UNIT), |u| {
        let end = ((u + 1) * UNIT).min(kps.len());
        let mut scratch = SampleScratch::default();
        for (i, kp) in kps.iter().enumerate().take(end).skip(u * UNIT) {
            // SAFETY: keypoint i writes its own 128 values only.
            let dst = unsafe { std::slice::from_raw_parts_mut(p.at(i * DESCRIPTOR_DIM), DESCRIPTOR_DIM) };
            describe(pyr, kp, dst, &mut scratch);
        }
    });
    out
}
