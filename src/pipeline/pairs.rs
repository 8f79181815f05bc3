//! Pairs files: the image pairs of a batch, optionally with ground truth.
//!
//! One pair per line, paths relative to an image directory, tokens separated by white space; blank
//! lines and lines starting with `#` are ignored. Either
//! - `path_A path_B`, or
//! - the MegaDepth / SuperGlue format `path_A path_B rot_A rot_B K_A[9] K_B[9] T_AB[16]` (38
//!   tokens; further tokens, such as OpenGlue's trailing overlap score, are ignored). `K` are the
//!   row-major 3×3 intrinsics of the original images; `T_AB` the row-major 4×4 relative pose,
//!   `X_B = R X_A + t` with `R = T[:3, :3]`, `t = T[:3, 3]` (OpenGlue `parse_pairs_line`); `rot`
//!   are EXIF-style counter-clockwise quarter turns (0–3) applied to the image before extraction,
//!   as SuperGlue's `match_pairs.py` does (OpenGlue's loader ignores them; its pairs have 0).
//!   Keypoints are reported in the original (unrotated) image, so K and T_AB are used unchanged.
//!
//! Any other token count, a non-number, a rotation outside 0–3, a K that is not a pinhole matrix
//! `[[fx, s, cx], [0, fy, cy], [0, 0, 1]]` with positive focal lengths, or a `T_AB` that is not a
//! rigid motion with a non-zero translation is an error naming the line.
//! A bad token is quoted short and escaped. A leading UTF-8 byte-order mark is dropped.

use crate::core::error::{Error, Result};
use crate::core::text::{excerpt, strip_bom};
use crate::geometry::linalg::{self, Mat3};
use crate::pipeline::matching::{check_intrinsics, MAX_INTRINSICS_PX};

/// How far `RᵀR` may be from the identity, entry by entry. Pairs files print poses with six or
/// more significant digits, which keeps real rotations within 1e-5; 1e-3 leaves room for that and
/// still refuses a scaled or sheared matrix, whose pose errors would mean nothing.
const ROTATION_TOLERANCE: f64 = 1e-3;

/// `T_AB = [R | t; 0 0 0 1]` must be a rigid motion with a translation: the metrics measure the
/// angle between the estimated and the true `t`, which a zero `t` leaves undefined.
fn check_rigid(r: &Mat3, t: &[f64; 3], bottom: &[f64]) -> std::result::Result<(), String> {
    if bottom != [0.0, 0.0, 0.0, 1.0] {
        return Err(format!("the last row is {bottom:?}, expected [0, 0, 0, 1] (a rigid motion)"));
    }
    for i in 0..3 {
        for j in 0..3 {
            let dot: f64 = (0..3).map(|k| r[k][i] * r[k][j]).sum();
            let expected = if i == j { 1.0 } else { 0.0 };
            if (dot - expected).abs() > ROTATION_TOLERANCE {
                return Err(format!(
                    "R = T[:3, :3] = {r:?} is not a rotation: (RᵀR)[{i}][{j}] = {dot}, expected {expected} within {ROTATION_TOLERANCE}"
                ));
            }
        }
    }
    if linalg::det(r) < 0.0 {
        return Err(format!("R = T[:3, :3] = {r:?} is a reflection (determinant < 0), not a rotation"));
    }
    if t.iter().all(|&v| v == 0.0) {
        return Err("the translation t = T[:3, 3] is zero; the translation error is undefined for it".into());
    }
    Ok(())
}

/// Ground truth of a MegaDepth-format line.
#[derive(Clone, Debug, PartialEq)]
pub struct GroundTruth {
    /// Counter-clockwise quarter turns (0–3) applied to image A before extraction.
    pub rot0: u8,
    /// Likewise for image B.
    pub rot1: u8,
    /// Intrinsics of original image A.
    pub k0: Mat3,
    /// Intrinsics of original image B.
    pub k1: Mat3,
    /// Relative rotation, `X_B = R X_A + t`.
    pub r: Mat3,
    /// Relative translation (the scene's scale).
    pub t: [f64; 3],
}

/// One line of a pairs file.
#[derive(Clone, Debug, PartialEq)]
pub struct Pair {
    /// 1-based line number.
    pub line: usize,
    /// Path of image A, relative to the image directory.
    pub image0: String,
    /// Path of image B.
    pub image1: String,
    /// Intrinsics, pose and rotations of a MegaDepth-format line.
    pub gt: Option<GroundTruth>,
}

impl Pair {
    /// The rotations `(rot_A, rot_B)` to apply before extraction (`(0, 0)` without ground truth).
    pub fn rotations(&self) -> (u8, u8) {
        self.gt.as_ref().map_or((0, 0), |g| (g.rot0, g.rot1))
    }
}

/// Parses a pairs file (see the module docs); `src` names it in errors, which give the line.
pub fn parse_pairs(text: &str, src: &str) -> Result<Vec<Pair>> {
    let mut pairs = Vec::new();
    for (i, raw) in strip_bom(text).lines().enumerate() {
        let line = raw.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let bad = |why: String| Error::format(src, format!("line {}: {why}", i + 1));
        let tok: Vec<&str> = line.split_whitespace().collect();
        let gt = match tok.len() {
            2 => None,
            n if n >= 38 => {
                let num =
                    |k: usize| -> Result<f64> {
                        tok[k].parse::<f64>().ok().filter(|v| v.is_finite()).ok_or_else(|| {
                            bad(format!("token {} is {}, expected a finite number", k + 1, excerpt(tok[k])))
                        })
                    };
                let rot = |k: usize| -> Result<u8> {
                    match tok[k].parse::<i64>() {
                        Ok(v) if (0..=3).contains(&v) => Ok(v as u8),
                        _ => Err(bad(format!(
                            "token {} (rotation of image {}) is {}, expected 0, 1, 2 or 3 quarter turns",
                            k + 1,
                            k - 2,
                            excerpt(tok[k])
                        ))),
                    }
                };
                let (rot0, rot1) = (rot(2)?, rot(3)?);
                let mut v = [0.0; 34];
                for (j, x) in v.iter_mut().enumerate() {
                    *x = num(4 + j)?;
                }
                let k0 = linalg::from_row_major(&v[0..9]);
                let k1 = linalg::from_row_major(&v[9..18]);
                for (name, k) in [("K_A", &k0), ("K_B", &k1)] {
                    if k[1][0] != 0.0 || k[2] != [0.0, 0.0, 1.0] {
                        return Err(bad(format!(
                            "{name} {k:?} is singular or not a pinhole intrinsics matrix [[fx, s, cx], [0, fy, cy], [0, 0, 1]]"
                        )));
                    }
                    check_intrinsics(k[0][0], k[1][1], k[0][2], k[1][2])
                        .map_err(|why| bad(format!("{name}: {why}")))?;
                    if k[0][1].abs() > MAX_INTRINSICS_PX || linalg::inverse(k).is_none() {
                        return Err(bad(format!("{name} {k:?} is singular or has a skew beyond ±1e8")));
                    }
                }
                let m = &v[18..34];
                let r = [[m[0], m[1], m[2]], [m[4], m[5], m[6]], [m[8], m[9], m[10]]];
                let t = [m[3], m[7], m[11]];
                check_rigid(&r, &t, &m[12..16]).map_err(|why| bad(format!("T_AB: {why}")))?;
                Some(GroundTruth { rot0, rot1, k0, k1, r, t })
            }
            n => {
                return Err(bad(format!(
                    "{n} tokens, expected 2 (path_A path_B) or at least 38 (path_A path_B rot_A rot_B K_A[9] K_B[9] \
                     T_AB[16], MegaDepth format)"
                )))
            }
        };
        pairs.push(Pair { line: i + 1, image0: tok[0].into(), image1: tok[1].into(), gt });
    }
    Ok(pairs)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn gt_line(rot0: &str, k_a00: &str) -> String {
        let k = "100 0 50 0 100 40 0 0 1";
        let t = "1 0 0 0.5 0 1 0 0 0 0 1 0 0 0 0 1";
        format!("a.png b.png {rot0} 0 {k_a00} 0 50 0 100 40 0 0 1 {k} {t}")
    }

    #[test]
    fn a_leading_bom_is_not_part_of_the_first_path() {
        let p = parse_pairs("\u{feff}a.png b.png\n", "p.txt").unwrap();
        assert_eq!((p[0].image0.as_str(), p[0].image1.as_str(), p[0].line), ("a.png", "b.png", 1));
    }

    #[test]
    fn a_megadepth_line_parses() {
        let p = parse_pairs(&gt_line("1", "100"), "p.txt").unwrap();
        let gt = p[0].gt.as_ref().unwrap();
        assert_eq!((gt.rot0, gt.rot1, gt.t), (1, 0, [0.5, 0.0, 0.0]));
        assert_eq!(gt.k0, [[100.0, 0.0, 50.0], [0.0, 100.0, 40.0], [0.0, 0.0, 1.0]]);
    }

    #[test]
    fn a_huge_or_invisible_bad_token_is_quoted_short_and_escaped() {
        let huge = "9".repeat(5_000_000) + "x";
        let e = parse_pairs(&gt_line("0", &huge), "p.txt").unwrap_err().to_string();
        assert!(e.starts_with("p.txt: line 1: token 5 is \"999"), "{e}");
        assert!(e.len() < 300, "{} bytes of error", e.len());
        let e = parse_pairs(&gt_line("\u{200b}1", "100"), "p.txt").unwrap_err().to_string();
        assert!(e.contains(r#"token 3 (rotation of image 0) is "\u{200b}1""#), "{e}");
    }
}
