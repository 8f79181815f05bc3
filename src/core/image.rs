//! The crate's grey image type.
//!
//! Pixel `(x, y)` is column `x`, row `y`, stored at `pixels[y·width + x]` (row-major `(H, W)`), with
//! pixel centres at integer coordinates, as OpenCV and kornia use them. The value range is the
//! caller's convention: the OpenCV SIFT flavour takes 8-bit grey levels 0..=255 as f32, the kornia
//! flavour values in [0, 1]; [`crate::pipeline::Extractor`] makes each from decoded 8-bit grey.

use crate::core::error::{Error, Result};

/// A grey image: row-major `(height, width)` values, pixel `(x, y)` at `pixels[y·width + x]`.
#[derive(Debug, Clone, PartialEq)]
pub struct GrayImage {
    pub width: usize,
    pub height: usize,
    pub pixels: Vec<f32>,
}

impl GrayImage {
    /// The value at column `x`, row `y` (panics outside the image).
    #[inline]
    pub fn at(&self, x: usize, y: usize) -> f32 {
        self.pixels[y * self.width + x]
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
