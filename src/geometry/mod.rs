//! Two-view geometry: minimal solvers, MAGSAC++, pose recovery and the paper's metrics.
//!
//! Conventions used by every submodule:
//! - pixel coordinates are `[x, y]` with x to the right and y down (OpenCV/kornia);
//! - calibrated (normalised) coordinates are `K⁻¹ [x, y, 1]ᵀ` dehomogenised, with
//!   `K = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]`;
//! - the essential matrix maps calibrated points, `x̃1ᵀ E x̃0 = 0`; the fundamental matrix pixels,
//!   `x̃1ᵀ F x̃0 = 0`, `F = K1⁻ᵀ E K0⁻¹`; the homography `x̃1 ∼ H x̃0`;
//! - poses: `X1 = R X0 + t`, `E = [t]ₓ R`;
//! - 3×3 matrices are row-major [`linalg::Mat3`]; angles are radians unless a name ends in `_deg`;
//! - everything is f64 and deterministic (no threads; seeded [`crate::core::rng::SplitMix64`]).
//!
//! Submodules: [`linalg`] (3×3 helpers, faer SVD/eigen), [`solvers`] (5-point essential, 7/8-point
//! fundamental, DLT homography, weighted non-minimal fits, Hartley normalisation), [`pose`]
//! (E → R, t with cheirality, homography decomposition), [`sampler`] (uniform, PROSAC), [`magsac`] (MAGSAC++ estimators), [`metrics`] (epipolar distances, precision, pose error, AUC, mAA).

// Index loops mirror the formulas; `!(a > b)` comparisons are deliberate (they reject NaN).
#![allow(
    clippy::needless_range_loop,
    clippy::neg_cmp_op_on_partial_ord,
    clippy::too_many_arguments,
    clippy::type_complexity
)]

pub mod fivept;
pub mod linalg;
pub mod magsac;
pub mod metrics;
pub mod poly;
pub mod pose;
pub mod refine;
pub mod sampler;
pub mod solvers;
