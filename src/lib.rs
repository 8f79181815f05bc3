//! # openglue
//!
//! A pure-Rust, CPU-only reference implementation of OpenGlue (Viniavskyi et al., 2022), the
//! SuperGlue-style graph-neural-network matcher of local features.
//!
//! The crate is organised like the pipeline:
//! - [`features`]: local-feature data (keypoints, local affine frames, the features file format) and
//!   the LAF → side-information conversions used by the positional encoder;
//! - [`nn`]: the matcher — its layers, the three attention kinds, the attentional GNN, optimal
//!   transport, match extraction and weight loading (safetensors, PyTorch `.pth`/Lightning `.ckpt`).
//!
//! Every numeric routine is generic over [`Real`] (`f32`, as PyTorch computes, and `f64`, for
//! auditing the f32 rounding error). The core has no threads, no file system and no CLI when built
//! with `--no-default-features`, and builds for `wasm32-unknown-unknown`.
//!
//! Conventions used throughout:
//! - pixel coordinates are `(x, y)` = (column, row), as OpenCV, kornia and OpenGlue use them;
//! - per-point feature matrices inside the network are channel-major `(C, N)` (PyTorch's `(B, C, N)`
//!   with `B = 1`), so a 1×1 convolution is one matrix product `W (C_out×C_in) · X (C_in×N)`;
//! - angles are in radians unless a name says `_deg`.

pub mod core;
pub mod features;
pub mod geometry;
pub mod io;
pub mod nn;
pub mod pipeline;

pub use self::core::{Error, GrayImage, Real, Result};
pub use geometry::magsac::ModelKind;
pub use pipeline::{ExtractSettings, Extractor, Flavour, GeometrySettings, ImageFeatures, Matcher, PairResult};
