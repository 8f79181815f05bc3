//! Shared helpers of the integration tests.

use openglue::core::SplitMix64;
use openglue::features::laf::laf_from_center_scale_ori;
use openglue::features::Features;

/// `n` random keypoints in a 960×720 image with random LAFs (scale 2–30 px, any orientation),
/// responses in [0, magnitude) and Gaussian descriptors of standard deviation `magnitude`.
#[allow(dead_code)]
pub fn random_features(n: usize, d: usize, seed: u64, magnitude: f64) -> Features {
    let mut rng = SplitMix64(seed);
    let keypoints: Vec<[f32; 2]> =
        (0..n).map(|_| [rng.range(0.0, 959.0) as f32, rng.range(0.0, 719.0) as f32]).collect();
    let lafs = keypoints
        .iter()
        .map(|&c| {
            laf_from_center_scale_ori(
                c,
                rng.range(2.0, 30.0) as f32,
                rng.range(-std::f64::consts::PI, std::f64::consts::PI) as f32,
            )
        })
        .collect();
    Features {
        responses: (0..n).map(|_| (rng.range(0.0, 1.0) * magnitude) as f32).collect(),
        descriptors: (0..n * d).map(|_| (rng.normal() * magnitude) as f32).collect(),
        descriptor_dim: d,
        image_size: [960, 720],
        keypoints,
        lafs,
    }
}

/// A random rotation (Rodrigues) about a uniformly random axis by an angle in ±`max_angle` radians.
#[allow(dead_code)]
pub fn random_rotation(rng: &mut SplitMix64, max_angle: f64) -> openglue::geometry::linalg::Mat3 {
    let axis = [rng.normal(), rng.normal(), rng.normal()];
    let n = openglue::geometry::linalg::dot(&axis, &axis).sqrt();
    let a = rng.range(-max_angle, max_angle);
    let k = openglue::geometry::linalg::skew(&[axis[0] / n, axis[1] / n, axis[2] / n]);
    let k2 = openglue::geometry::linalg::mul(&k, &k);
    let mut r = openglue::geometry::linalg::IDENTITY;
    for i in 0..3 {
        for j in 0..3 {
            r[i][j] += a.sin() * k[i][j] + (1.0 - a.cos()) * k2[i][j];
        }
    }
    r
}

/// Bit patterns of every value of a features file (keypoints, LAFs, responses, descriptors), for
/// bit-identity checks (`==` on f32 would accept −0.0 for 0.0).
#[allow(dead_code)]
pub fn feature_bits(f: &Features) -> Vec<u32> {
    f.keypoints
        .iter()
        .flatten()
        .chain(f.lafs.iter().flatten().flatten())
        .chain(&f.responses)
        .chain(&f.descriptors)
        .map(|v| v.to_bits())
        .collect()
}
pub mod torch;
