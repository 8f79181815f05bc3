//! Step 5 of OpenCV's SIFT (see the [parent module](super)): the orientation histogram of a
//! refined extremum and the orientations of its peaks.

use super::{fast_atan2_deg, round_f32, Candidate, Pyramid, SampleScratch, LANES, LANE_INDEX};
use crate::core::image::GrayImage;

const ORI_HIST_BINS: usize = 36;
const ORI_SIG_FCTR: f32 = 1.5;
const ORI_RADIUS: f32 = 4.5;
const ORI_PEAK_RATIO: f32 = 0.8;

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
