//! # openglue
//!
//! A pure-Rust, CPU-only reference implementation of OpenGlue (Viniavskyi et al., 2022), the
//! SuperGlue-style graph-neural-network matcher of local features, with the feature extraction and
//! the robust two-view geometry around it.
//!
//! Matching two photos as `openglue match` does (the same keypoints, matches, confidences, inliers
//! and model, to the bit):
//!
//! ```
//! use openglue::{ExtractSettings, Extractor, GeometrySettings, Matcher};
//!
//! let extractor = Extractor::new(ExtractSettings::default())?; // sift-opencv, 2048 keypoints
//! let left = std::fs::read("fixtures/match/motorcycle_left.jpg")?;
//! let right = std::fs::read("fixtures/match/motorcycle_right.jpg")?;
//! let features0 = extractor.extract_encoded(&left, "left")?;
//! let features1 = extractor.extract_encoded(&right, "right")?;
//! let matcher = Matcher::default_model(None)?; // the embedded model
//! let result = matcher.match_and_verify(("left", "right"), &features0, &features1, &GeometrySettings::default())?;
//! println!("{} matches, {} fundamental-matrix inliers", result.num_matches, result.num_inliers);
//! # assert!(result.num_inliers > 100);
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```
//!
//! # Layers
//!
//! Each module uses only the modules above it in this list:
//! - [`core`]: the error type, the [`Real`] scalar trait, tensors and state dicts, the
//!   [`GrayImage`], the seeded RNG;
//! - [`io`]: safetensors, the PyTorch checkpoint reader (zip + a pickle reader that executes
//!   nothing), image decoding;
//! - [`cnn`]: the convolutional inference layers of the learned extractors (convolution, batch
//!   norm, pooling, normalisations, bilinear sampling on `(N, C, H, W)` maps);
//! - [`features`] (keypoints, local affine frames, NMS, the SIFT flavours, DoG-AffNet-HardNet and
//!   SuperPoint, which use `cnn`, the features file),
//!   [`geometry`] (minimal solvers, MAGSAC++, pose, metrics), and [`nn`] (the matcher: layers,
//!   attention, GNN, optimal transport, weights), which uses `features`;
//! - [`pipeline`]: [`Extractor`], the learned flavours' weights, [`Matcher`], pairs files and the
//!   batch metrics;
//! - the `openglue` binary: argument parsing, files, the feature cache and the picture.
//!
//! Every numeric routine of the matcher is generic over [`Real`] (`f32`, as PyTorch computes, and
//! `f64`, for auditing the f32 rounding error). Without default features the library has no
//! threads, no file system, no image decoding and no CLI, and builds for `wasm32-unknown-unknown`.
//!
//! # Conventions
//! - pixel coordinates are `(x, y)` = (column, row), pixel centres at integers, as OpenCV, kornia
//!   and OpenGlue use them;
//! - per-point feature matrices inside the network are channel-major `(C, N)` (PyTorch's `(B, C, N)`
//!   with `B = 1`), so a 1×1 convolution is one matrix product `W (C_out×C_in) · X (C_in×N)`;
//! - angles are in radians unless a name says `_deg`.
//!
//! # Cargo features
//! - `parallel` (default): data parallelism with rayon over fixed-size work units, so results do
//!   not depend on the thread count;
//! - `images` (default): image decoding through the `image` crate;
//! - `default-model` (default): the trained model embedded (8 MB), [`Matcher::default_model`];
//! - `serde` (default): `Serialize`/`Deserialize` for [`PairResult`];
//! - `cli` (default): the `openglue` binary (clap).

#![warn(missing_docs)]

pub mod cnn;
pub mod core;
pub mod features;
pub mod geometry;
pub mod io;
pub mod nn;
pub mod pipeline;

pub use self::core::{Error, GrayImage, Real, Result};
pub use geometry::magsac::ModelKind;
pub use pipeline::{ExtractSettings, Extractor, Flavour, GeometrySettings, ImageFeatures, Matcher, PairResult};

// The README's Rust examples run as doctests, so the README cannot drift from the API.
#[cfg(doctest)]
#[doc = include_str!("../README.md")]
struct ReadmeDoctests;
