//! SuperPoint keypoints and descriptors as OpenGlue extracts them (models/features/superpoint/):
//! MagicLeap's network (`SuperPointNet`, weights `superpoint_v1.pth`) and pytorch-superpoint's
//! batch-norm network (`SuperPointNetBn`, `.pth.tar` checkpoints), in pure Rust.
//!
//! ```no_run
//! use openglue::features::superpoint::{superpoint, SuperPoint, SuperPointConfig};
//! # fn run(image: &openglue::GrayImage) -> openglue::core::error::Result<()> {
//! let bytes = std::fs::read("superpoint_v1.pth").unwrap();
//! let model = SuperPoint::<f32>::from_checkpoint(&bytes, "superpoint_v1.pth")?;
//! // `image`: 8-bit grey levels (0..=255) as f32, e.g. from io::image::decode_gray_opencv.
//! let features = superpoint(image, &model, &SuperPointConfig::default())?;
//! println!("{} keypoints, {}-D descriptors", features.len(), features.descriptor_dim);
//! # Ok(()) }
//! ```
//!
//! # Stages and conventions
//! - [`model`]: weight loading (variant recognised from the tensor names) and the dense forward
//!   pass [`SuperPoint::forward`]: input `grey / 255` (f32), output the `(8·⌊H/8⌋, 8·⌊W/8⌋)`
//!   score map and the `(D, ⌊H/8⌋, ⌊W/8⌋)` L2-normalised coarse descriptors;
//! - [`detect`]: NMS (kornia's strict `nms2d`, window 9), threshold (`> 0.005`), border removal
//!   (4 px), top-k (2048) and the bilinear descriptor sampling, giving [`Features`] with keypoints
//!   `(x, y)` = (column, row) of score-map pixels (pixel centres at integers), unit LAFs centred on
//!   them, responses = scores and unit-norm descriptors;
//! - `conv` (crate-internal): the convolution kernels (direct 3×3 and 1×1 convolutions on
//!   zero-bordered planes, with the bias, batch norm, ReLU and 2×2 max pooling applied to each
//!   register tile before it is stored). The layers of `crate::cnn` load and check the weights
//!   (and fold each batch norm as PyTorch does) and sample the descriptors; the unit tests of
//!   `conv` compare its kernels with `cnn`'s convolution, batch norm, ReLU and pooling.
//!
//! # Agreement with PyTorch and determinism
//! The golden test (tests/features_superpoint.rs, fixtures from
//! scripts/make_superpoint_fixtures.py running OpenGlue's own modules) checks the score map, the
//! coarse descriptors, the keypoints, scores and descriptors of both variants on two photographs
//! (measured: scores within 2.5e-5 relative of PyTorch's, every keypoint of PyTorch's reproduced
//! at the same pixel, descriptor cosines above 0.99999). The convolutions sum their terms in a fixed order that does not depend on the number of
//! threads, so results are bit-identical for any thread count; they differ from PyTorch's
//! (oneDNN's) in the last bits, so a keypoint whose score ties a neighbour's within rounding can
//! differ. At the AVX-512 and AVX2+FMA levels of `crate::core::simd` the kernels give the same
//! bits; the portable kernel (other CPUs, WASM, and every f64 run) rounds multiply and add
//! separately.
//!
//! # Cost
//! About 58 G multiply-adds at 960×720 (conv1b alone, at full resolution, 25 G). The
//! full-resolution 64-channel maps are never stored (the first stage is computed in bands of two
//! rows, into about `64·4·(W + 2)` values of scratch per thread), so the working memory peaks at
//! two 64-channel half-resolution maps: about 34 values of the scalar type per input pixel (136
//! bytes in f32, 94 MB at 960×720).
//!
//! [`Features`]: crate::features::Features

pub(crate) mod conv;
pub mod detect;
pub mod model;

pub use detect::{detect_and_describe, sample_descriptors, select_keypoints, superpoint, Detections, SuperPointConfig};
pub use model::{DenseOutput, SuperPoint, SuperPointVariant, PYTORCH_SUPERPOINT_RENAMES};
