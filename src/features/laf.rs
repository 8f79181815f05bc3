//! Local affine frames and the geometric side information OpenGlue feeds its positional encoder.
//!
//! A LAF is a 2×3 matrix `[A | c]` (kornia's convention): `c = (x, y)` is the keypoint centre in
//! pixels and `A` maps the unit circle onto the keypoint's elliptical region, so for a circular
//! keypoint of radius `s` and orientation `θ` (radians, counter-clockwise in image coordinates with
//! y pointing down as kornia defines it), `A = s·[[cos θ, sin θ], [-sin θ, cos θ]]`.
//!
//! OpenGlue (models/laf_converter.py) derives from a LAF:
//! - scale `s = sqrt(|a00·a11 − a10·a01 + 1e-10|)` (kornia `get_laf_scale`, the 1e-10 included);
//! - `scale`: `log s`;
//! - `rotation`: row 0 of `A` divided by `s` and flipped, `(a01/s, a00/s)`, i.e. `(sin θ, cos θ)`;
//! - `scale_rotation`: `log s, a01/s, a00/s`;
//! - `affine`: `log s, a00/s, a01/s, a10/s, a11/s`.
//!
//! The side information of a keypoint is `[response, geometry…]`; with OpenGlue's optional
//! `log_transform_response` the response is replaced by `log(response + 0.1)`.

use crate::core::error::{Error, Result};
use crate::core::real::Real;

/// How LAF geometry enters the positional encoder (OpenGlue's `laf_to_sideinfo_method`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SideInfoMethod {
    /// No geometry: the side information is the response alone.
    None,
    /// `log s`.
    Scale,
    /// `(sin θ, cos θ)`.
    Rotation,
    /// `log s, sin θ, cos θ`.
    ScaleRotation,
    /// `log s` and the four entries of `A / s`, row-major.
    Affine,
}

impl SideInfoMethod {
    /// Every method, in the order of increasing encoder input width.
    pub const ALL: [SideInfoMethod; 5] = [
        SideInfoMethod::None,
        SideInfoMethod::Scale,
        SideInfoMethod::Rotation,
        SideInfoMethod::ScaleRotation,
        SideInfoMethod::Affine,
    ];

    /// Number of geometry values per keypoint (0, 1, 2, 3 or 5).
    pub fn geometry_dim(self) -> usize {
        match self {
            SideInfoMethod::None => 0,
            SideInfoMethod::Scale => 1,
            SideInfoMethod::Rotation => 2,
            SideInfoMethod::ScaleRotation => 3,
            SideInfoMethod::Affine => 5,
        }
    }

    /// Width of the positional encoder's input: 2 (normalised x, y) + 1 (response) + geometry.
    pub fn encoder_input_dim(self) -> usize {
        3 + self.geometry_dim()
    }

    /// The method whose encoder input width is `width` (3, 4, 5, 6 or 8).
    pub fn from_encoder_input_dim(width: usize) -> Option<SideInfoMethod> {
        SideInfoMethod::ALL.into_iter().find(|m| m.encoder_input_dim() == width)
    }

    /// OpenGlue's configuration name.
    pub fn name(self) -> &'static str {
        match self {
            SideInfoMethod::None => "none",
            SideInfoMethod::Scale => "scale",
            SideInfoMethod::Rotation => "rotation",
            SideInfoMethod::ScaleRotation => "scale_rotation",
            SideInfoMethod::Affine => "affine",
        }
    }

    /// The method named `name` ([`SideInfoMethod::name`], any case); an unknown name is an [`Error::Config`].
    pub fn from_name(name: &str) -> Result<SideInfoMethod> {
        SideInfoMethod::ALL.into_iter().find(|m| m.name() == name.to_ascii_lowercase()).ok_or_else(|| {
            Error::Config(format!(
                "unknown side-info method '{name}', expected one of none, scale, rotation, scale_rotation, affine"
            ))
        })
    }
}

/// A LAF as `[[a00, a01, x], [a10, a11, y]]`.
pub type Laf<T> = [[T; 3]; 2];

/// kornia's `get_laf_scale`: `sqrt(|det A + 1e-10|)`, in pixels.
#[inline]
pub fn laf_scale<T: Real>(laf: &Laf<T>) -> T {
    let det = laf[0][0] * laf[1][1] - laf[1][0] * laf[0][1] + T::of(1e-10);
    det.abs().sqrt()
}

/// kornia's orientation convention: `θ = atan2(a01, a00)` in radians.
#[inline]
pub fn laf_orientation<T: Real>(laf: &Laf<T>) -> T {
    laf[0][1].atan2(laf[0][0])
}

/// kornia's `laf_from_center_scale_ori` for one keypoint: centre (pixels), scale `s` (pixels),
/// orientation `θ` (radians).
pub fn laf_from_center_scale_ori<T: Real>(center: [T; 2], scale: T, theta: T) -> Laf<T> {
    let (s, c) = theta.sin_cos();
    [[scale * c, scale * s, center[0]], [-scale * s, scale * c, center[1]]]
}

/// Appends the side information of one keypoint, `[response, geometry…]`, to `out`.
pub fn push_side_info<T: Real>(
    method: SideInfoMethod,
    laf: &Laf<T>,
    response: T,
    log_response: bool,
    out: &mut Vec<T>,
) {
    out.push(if log_response { (response + T::of(0.1)).ln() } else { response });
    if method == SideInfoMethod::None {
        return;
    }
    let s = laf_scale(laf);
    match method {
        SideInfoMethod::None => {}
        SideInfoMethod::Scale => out.push(s.ln()),
        SideInfoMethod::Rotation => {
            out.push(laf[0][1] / s);
            out.push(laf[0][0] / s);
        }
        SideInfoMethod::ScaleRotation => {
            out.push(s.ln());
            out.push(laf[0][1] / s);
            out.push(laf[0][0] / s);
        }
        SideInfoMethod::Affine => {
            out.push(s.ln());
            out.push(laf[0][0] / s);
            out.push(laf[0][1] / s);
            out.push(laf[1][0] / s);
            out.push(laf[1][1] / s);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rotation_side_info_is_sin_cos() {
        let laf = laf_from_center_scale_ori([3.0f64, 4.0], 5.0, 0.3);
        let mut v = Vec::new();
        push_side_info(SideInfoMethod::ScaleRotation, &laf, 0.5, false, &mut v);
        assert!((v[0] - 0.5).abs() < 1e-15);
        assert!((v[1] - 5.0f64.ln()).abs() < 1e-9);
        assert!((v[2] - 0.3f64.sin()).abs() < 1e-9);
        assert!((v[3] - 0.3f64.cos()).abs() < 1e-9);
        assert!((laf_orientation(&laf) - 0.3).abs() < 1e-12);
    }

    #[test]
    fn encoder_widths_identify_methods() {
        for m in SideInfoMethod::ALL {
            assert_eq!(SideInfoMethod::from_encoder_input_dim(m.encoder_input_dim()), Some(m));
            assert_eq!(SideInfoMethod::from_name(m.name()).unwrap(), m);
        }
        assert_eq!(SideInfoMethod::from_encoder_input_dim(7), None);
    }
}
