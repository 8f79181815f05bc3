//! Two-view geometry: minimal solvers, MAGSAC++, pose recovery and the paper's metrics.
//!
//! Conventions used by every submodule:
//! - pixel coordinates are `[x, y]` with x to the right and y down (OpenCV/kornia);
//! - calibrated (normalised) coordinates are `K⁻¹ [x, y, 1]ᵀ` dehomogenised, with
//!   `K = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]`;
//! - the essential matrix maps calibrated points, `x̃1ᵀ E x̃0 = 0`; the fundamental matrix pixels,
//!   `x̃1ᵀ F x̃0 = 0`, `F = K1⁻ᵀ E K0⁻¹`; the homography `x̃1 ∼ H x̃0`;
//! - poses: `X1 = R X0 + t`, `E = [t]ₓ R`;
//! - points are [`linalg::Point`] `[x, y]`, 3×3 matrices row-major [`linalg::Mat3`]; angles are
//!   radians unless a name ends in `_deg`;
//! - everything is f64 and deterministic (no threads; seeded [`crate::core::rng::SplitMix64`]).
//!
//! Submodules, each depending only on those listed before it:
//! - [`linalg`]: the point and 3×3 matrix types and helpers; faer SVD, null spaces, solves and a
//!   Jacobi eigensolver for the least-squares fits;
//! - `poly` (internal): real roots of univariate polynomials (derivative bracketing, Sturm);
//! - [`fivept`]: the allocation-free 5-point essential solver, with its action-matrix fallback;
//! - [`solvers`]: the checked minimal and non-minimal solvers — 5-point essential, 7/8-point
//!   fundamental, DLT and closed-form 4-point homography, weighted fits, Hartley normalisation;
//! - [`pose`]: `E = [t]ₓ R`, E → (R, t) with cheirality, triangulation, homography decomposition;
//! - `epipolar` (internal): the calibration matrix, `K⁻¹ x̃`, `F = K1⁻ᵀ E K0⁻¹` and the epipolar
//!   terms behind the Sampson and symmetric distances, shared by the estimators and the metrics;
//! - [`sampler`]: uniform and PROSAC minimal samples;
//! - [`magsac`]: the MAGSAC++ loss, the refinement of E on the essential manifold
//!   ([`magsac::refine`]) and the estimator [`magsac::estimate`] for E, F and H;
//! - [`metrics`]: epipolar distances, precision and matching score, pose error, pose AUC, mAA.

// Index loops mirror the formulas; `!(a > b)` comparisons are deliberate (they reject NaN).
#![allow(
    clippy::needless_range_loop,
    clippy::neg_cmp_op_on_partial_ord,
    clippy::too_many_arguments,
    clippy::type_complexity
)]
#![warn(missing_docs)]

pub(crate) mod epipolar;
pub mod fivept;
pub mod linalg;
pub mod magsac;
pub mod metrics;
pub(crate) mod poly;
pub mod pose;
pub mod sampler;
pub mod solvers;
