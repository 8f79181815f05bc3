//! The crate's grey image type.
//!
//! Pixel `(x, y)` is column `x`, row `y`, stored at `pixels[y·width + x]` (row-major `(H, W)`), with
//! pixel centres at integer coordinates, as OpenCV and kornia use them. The value range is the
//! caller's convention: the OpenCV SIFT flavour takes 8-bit grey levels 0..=255 as f32, the kornia
//! flavour values in [0, 1]; [`crate::pipeline::Extractor`] makes each from decoded 8-bit grey.
//!
//! [`resize_bilinear`] resizes grey levels with OpenCV's `INTER_LINEAR` sample positions
//! (destination pixel `d` samples the source at `(d + 0.5)·(W_src/W_dst) − 0.5`, clamped at the
//! borders, two taps per axis, no antialiasing) in f32 and rounds to grey levels (half to even).
//! cv2.resize on 8-bit images uses 11-bit fixed-point weights, so values can differ from it by one
//! grey level.

use crate::core::error::{Error, Result};

/// Default pixel limit: 25 megapixels. `sift-opencv` holds OpenCV's whole pyramid (11 f32 planes
/// of the doubled image per octave, ×4/3 over octaves), about 235 bytes per input pixel, so this
/// default bounds its memory to about 6 GB.
pub const DEFAULT_MAX_PIXELS: u64 = 25_000_000;

/// A grey image: row-major `(height, width)` values, pixel `(x, y)` at `pixels[y·width + x]`.
#[derive(Debug, Clone, PartialEq)]
pub struct GrayImage {
    /// Number of columns `W`.
    pub width: usize,
    /// Number of rows `H`.
    pub height: usize,
    /// The `W·H` values, row by row.
    pub pixels: Vec<f32>,
}

impl GrayImage {
    /// The value at column `x`, row `y` (panics outside the image).
    #[inline]
    pub fn at(&self, x: usize, y: usize) -> f32 {
        self.pixels[y * self.width + x]
    }

    /// `np.rot90(image, k)`: `k` counter-clockwise quarter turns (`k` is taken modulo 4).
    pub fn rot90(&self, k: u8) -> GrayImage {
        let mut cur = self.clone();
        for _ in 0..k % 4 {
            let (w, h) = (cur.width, cur.height);
            // The turned image is h wide and w high; B[y'][x'] = A[x'][w − 1 − y'].
            let mut px = Vec::with_capacity(w * h);
            for yp in 0..w {
                for xp in 0..h {
                    px.push(cur.pixels[xp * w + (w - 1 - yp)]);
                }
            }
            cur = GrayImage { width: h, height: w, pixels: px };
        }
        cur
    }

    /// Row `y` as a slice of `width` values (panics outside the image).
    #[inline]
    pub fn row(&self, y: usize) -> &[f32] {
        &self.pixels[y * self.width..(y + 1) * self.width]
    }

    /// Checks `pixels.len() == width·height`, `width, height ≥ 1` and finite values.
    pub fn validate(&self, what: &str) -> Result<()> {
        if self.width == 0 || self.height == 0 {
            return Err(Error::invalid(
                what,
                format!("image is {}×{}, expected at least 1×1", self.width, self.height),
            ));
        }
        if self.width.checked_mul(self.height) != Some(self.pixels.len()) {
            return Err(Error::invalid(
                what,
                format!(
                    "{} pixels for a {}×{} image, expected width·height",
                    self.pixels.len(),
                    self.width,
                    self.height
                ),
            ));
        }
        if let Some(i) = self.pixels.iter().position(|v| !v.is_finite()) {
            return Err(Error::invalid(what, format!("pixel #{i} is {}, expected a finite value", self.pixels[i])));
        }
        Ok(())
    }
}

/// Resizes grey levels to `width × height` (see the module docs); the result holds grey levels 0..=255; sizes ≥ 1.
pub fn resize_bilinear(src: &GrayImage, width: usize, height: usize) -> Result<GrayImage> {
    src.validate("image to resize")?;
    if width == 0 || height == 0 {
        return Err(Error::invalid("resize target", format!("{width}×{height}, expected at least 1×1")));
    }
    let taps = |d: usize, dlen: usize, slen: usize| -> (usize, usize, f32) {
        let f = (d as f64 + 0.5) * (slen as f64 / dlen as f64) - 0.5;
        let s = f.floor();
        let a = (f - s) as f32;
        let s = s as i64;
        if s < 0 {
            (0, 0, 0.0)
        } else if s as usize >= slen - 1 {
            (slen - 1, slen - 1, 0.0)
        } else {
            (s as usize, s as usize + 1, a)
        }
    };
    let xt: Vec<_> = (0..width).map(|d| taps(d, width, src.width)).collect();
    let mut out = Vec::with_capacity(width * height);
    for dy in 0..height {
        let (y0, y1, b) = taps(dy, height, src.height);
        let (r0, r1) = (&src.pixels[y0 * src.width..], &src.pixels[y1 * src.width..]);
        for &(x0, x1, a) in &xt {
            let top = r0[x0] * (1.0 - a) + r0[x1] * a;
            let bot = r1[x0] * (1.0 - a) + r1[x1] * a;
            out.push((top * (1.0 - b) + bot * b).round_ties_even().clamp(0.0, 255.0));
        }
    }
    Ok(GrayImage { width, height, pixels: out })
}
