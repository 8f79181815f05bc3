//! kornia 0.9.2's LAF operations as the AffNet and OriNet stages use them, in f32 and in kornia's
//! order of operations (so that results agree with it to rounding).
//!
//! A LAF is `[A | c]` ([`Laf`]); `A`'s rows are `(a00, a01)`, `(a10, a11)`. Angles given in
//! degrees are kornia's: the orientation of a LAF is `atan2(a01, a00)`, and a rotation by `θ`
//! multiplies `A` on the right by `R(θ) = [[cos θ, sin θ], [−sin θ, cos θ]]`.

use crate::features::laf::{laf_scale, Laf};

/// `π / 180` and `180 / π` rounded to f32, the factors of kornia's `deg2rad` and `rad2deg`.
const DEG2RAD: f32 = (std::f64::consts::PI / 180.0) as f32;
const RAD2DEG: f32 = (180.0 / std::f64::consts::PI) as f32;

/// `rad2deg`: `x · f32(180/π)`.
#[inline]
pub(crate) fn rad2deg(x: f32) -> f32 {
    x * RAD2DEG
}

/// kornia's `laf_from_center_scale_ori` for one keypoint: `[s·R(θ) | c]`, `θ` in degrees
/// (`R` from `angle_to_rotation_matrix`: `cos`, `sin` of `θ·f32(π/180)`).
pub(crate) fn from_center_scale_ori(center: [f32; 2], scale: f32, deg: f32) -> Laf<f32> {
    let (s, c) = (deg * DEG2RAD).sin_cos();
    [[scale * c, scale * s, center[0]], [scale * -s, scale * c, center[1]]]
}

/// `get_laf_orientation`: `atan2(a01, a00)` in degrees, `[−180, 180]`.
#[inline]
pub(crate) fn orientation_deg(l: &Laf<f32>) -> f32 {
    rad2deg(l[0][1].atan2(l[0][0]))
}

/// `rotate_laf(l, deg)`: `A ← A·R(deg)`, centre kept.
pub(crate) fn rotate(l: &Laf<f32>, deg: f32) -> Laf<f32> {
    let (s, c) = (deg * DEG2RAD).sin_cos();
    let r = [[c, s], [-s, c]];
    let mut out = *l;
    for i in 0..2 {
        for j in 0..2 {
            out[i][j] = l[i][0] * r[0][j] + l[i][1] * r[1][j];
        }
    }
    out
}

/// `set_laf_orientation(l, deg)`: `rotate_laf(l, deg − get_laf_orientation(l))`.
pub(crate) fn set_orientation(l: &Laf<f32>, deg: f32) -> Laf<f32> {
    rotate(l, deg - orientation_deg(l))
}

/// `scale_laf(l, k)`: `[k·A | c]`.
#[inline]
pub(crate) fn scale(l: &Laf<f32>, k: f32) -> Laf<f32> {
    [[k * l[0][0], k * l[0][1], l[0][2]], [k * l[1][0], k * l[1][1], l[1][2]]]
}

/// `laf_is_valid`: every entry finite and `det A` finite and non-zero.
pub(crate) fn is_valid(l: &Laf<f32>) -> bool {
    let det = l[0][0] * l[1][1] - l[1][0] * l[0][1];
    l.iter().flatten().all(|v| v.is_finite()) && det.is_finite() && det != 0.0
}

/// `make_upright`: the lower-triangular `U` with positive diagonal and `U·Uᵀ = A·Aᵀ` (orientation
/// 0, no reflection), centre kept, with kornia's stabilisers: for the rows `r0`, `r1` of `A`,
/// `s = get_laf_scale`, `b = ‖r0‖ + 1e-9`,
/// `U = s·[[b/s, 0], [(a11·a01 + a10·a00)/(b·s), s/b]]`. The all-zero LAF is returned as it is.
pub(crate) fn make_upright(l: &Laf<f32>) -> Laf<f32> {
    if l[0][..2].iter().chain(&l[1][..2]).all(|&v| v == 0.0) && l[0][2] == 0.0 && l[1][2] == 0.0 {
        return *l;
    }
    let det = laf_scale(l);
    let b2a2 = (l[0][1] * l[0][1] + l[0][0] * l[0][0]).sqrt() + 1e-9f32;
    let u00 = b2a2 / det;
    let u10 = (l[1][1] * l[0][1] + l[1][0] * l[0][0]) / (b2a2 * det);
    let u11 = det / b2a2;
    [[u00 * det, 0.0 * det, l[0][2]], [u10 * det, u11 * det, l[1][2]]]
}

/// `_compose_with_frame(shape, frame)` of kornia's shape estimators: a shape `S` estimated on the
/// patch sampled through `frame` `[F | c]` is the image region `(F / scale(F))·S`, centre `c_shape`.
pub(crate) fn compose_with_frame(shape: &[[f32; 2]; 2], center: [f32; 2], frame: &Laf<f32>) -> Laf<f32> {
    let s = laf_scale(frame);
    let f = [[frame[0][0] / s, frame[0][1] / s], [frame[1][0] / s, frame[1][1] / s]];
    let mut out = [[0.0f32; 3]; 2];
    for i in 0..2 {
        for j in 0..2 {
            out[i][j] = f[i][0] * shape[0][j] + f[i][1] * shape[1][j];
        }
        out[i][2] = center[i];
    }
    out
}

/// `_finalize_laf(candidate, input, preserve_orientation=True, bad, make_candidate_upright=True)`
/// for a valid `input`: the candidate made upright, rescaled to the input's scale
/// (`× scale(input) / scale(candidate)`) and turned to the input's orientation; the input itself
/// when the candidate is not a valid LAF.
pub(crate) fn finalize_preserving(candidate: &Laf<f32>, input: &Laf<f32>) -> Laf<f32> {
    if !is_valid(candidate) || !is_valid(input) {
        return *input;
    }
    let scale_orig = laf_scale(input);
    let ori_orig = orientation_deg(input);
    let ellipse_scale = laf_scale(candidate);
    let upright = make_upright(candidate);
    let scaled = scale(&upright, scale_orig / ellipse_scale);
    set_orientation(&scaled, ori_orig)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: &Laf<f32>, b: &Laf<f32>, tol: f32) -> bool {
        a.iter().flatten().zip(b.iter().flatten()).all(|(x, y)| (x - y).abs() <= tol * (1.0 + y.abs()))
    }

    #[test]
    fn upright_keeps_the_region_and_scale() {
        let l = [[3.0f32, 1.5, 10.0], [-0.5, 2.0, 20.0]];
        let u = make_upright(&l);
        assert_eq!(u[0][1], 0.0);
        assert!(u[0][0] > 0.0 && u[1][1] > 0.0);
        // U·Uᵀ = A·Aᵀ.
        let aat = |a: &Laf<f32>| {
            [
                a[0][0] * a[0][0] + a[0][1] * a[0][1],
                a[0][0] * a[1][0] + a[0][1] * a[1][1],
                a[1][0] * a[1][0] + a[1][1] * a[1][1],
            ]
        };
        let (p, q) = (aat(&l), aat(&u));
        for i in 0..3 {
            assert!((p[i] - q[i]).abs() < 1e-4 * p[i].abs().max(1.0), "{p:?} vs {q:?}");
        }
        assert_eq!((u[0][2], u[1][2]), (10.0, 20.0));
    }

    #[test]
    fn orientation_round_trip() {
        let l = from_center_scale_ori([1.0, 2.0], 5.0, 37.0);
        assert!((orientation_deg(&l) - 37.0).abs() < 1e-4);
        let r = set_orientation(&l, -120.0);
        assert!((orientation_deg(&r) + 120.0).abs() < 1e-3);
        assert!((laf_scale(&r) - 5.0).abs() < 1e-4);
        // A rotation of a circular LAF changes only its orientation.
        assert!(close(&r, &from_center_scale_ori([1.0, 2.0], 5.0, -120.0), 1e-5));
    }

    #[test]
    fn finalize_keeps_scale_and_orientation() {
        let input = from_center_scale_ori([4.0, 5.0], 12.0, 70.0);
        let cand = [[2.0f32, 0.0, 4.0], [0.7, 0.6, 5.0]];
        let out = finalize_preserving(&cand, &input);
        assert!((laf_scale(&out) - 12.0).abs() < 1e-3);
        assert!((orientation_deg(&out) - 70.0).abs() < 1e-3);
        // Same region shape as the candidate, up to scale: A·Aᵀ ∝.
        let degenerate = [[0.0f32, 0.0, 4.0], [0.7, 0.0, 5.0]];
        assert_eq!(finalize_preserving(&degenerate, &input), input);
    }
}
