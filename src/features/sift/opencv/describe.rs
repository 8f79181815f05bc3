//! Step 7 of OpenCV's SIFT (see the [parent module](super)): the 4×4×8 descriptor of a keypoint.

use super::{fast_atan2_deg, round_f32, CvKeypoint, Pyramid, SampleScratch, LANES, LANE_INDEX};
use crate::core::image::GrayImage;
use crate::core::parallel::for_each_unit;

const DESCR_WIDTH: usize = 4;
const DESCR_HIST_BINS: usize = 8;
const DESCR_SCL_FCTR: f32 = 3.0;
const DESCR_MAG_THR: f32 = 0.2;
const INT_DESCR_FCTR: f32 = 512.0;
/// Descriptor length, 4·4·8.
pub const DESCRIPTOR_DIM: usize = DESCR_WIDTH * DESCR_WIDTH * DESCR_HIST_BINS;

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
