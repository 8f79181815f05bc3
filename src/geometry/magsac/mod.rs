//! MAGSAC++ (Barath, Noskova, Ivashechkin, Matas, CVPR 2020): σ-consensus++ scoring and
//! iteratively re-weighted least-squares polishing inside a RANSAC loop.
//!
//! # Quality function
//! Residuals `r` are geometric distances in pixels (Sampson distance for E and F, the transfer
//! distance `‖x1 − π(H x̃0)‖` for H). The noise σ is marginalised over `[0, σ_max]`; the residual of an
//! inlier follows a χ distribution with `ν = 4` degrees of freedom (a correspondence is a point of
//! ℝ⁴, as in the paper and danini/magsac). With `k` the 0.99 quantile of χ_ν (`k² = χ²_ν⁻¹(0.99)`,
//! `k = 3.6437` for ν = 4) and the user's threshold `τ` (pixels), `σ_max = τ / k`, so that points with
//! `r > τ = k σ_max` are outliers. With `Γ(a, x)` / `γ(a, x)` the upper / lower incomplete gamma
//! functions (not regularised) and `C = 1 / (2^{ν/2} Γ(ν/2))`:
//!
//! - loss `ρ(r) = (2^{(ν+1)/2} / σ_max) · [ σ_max²/2 · γ((ν+1)/2, r²/(2σ_max²))
//!   + r²/4 · (Γ((ν−1)/2, r²/(2σ_max²)) − Γ((ν−1)/2, k²/2)) ]` for `r ≤ τ`, and the constant
//!   `ρ(τ) = σ_max 2^{(ν−1)/2} γ((ν+1)/2, k²/2)` for `r > τ` (ρ is continuous at τ);
//! - IRLS weight `w(r) = C 2^{(ν−1)/2} / σ_max · (Γ((ν−1)/2, r²/(2σ_max²)) − Γ((ν−1)/2, k²/2))` for
//!   `r ≤ τ`, else 0.
//!
//! The model's loss is `L = Σᵢ ρ(rᵢ)` (lower is better); its score is `1 / L`, as danini/magsac
//! reports it. The incomplete gammas are evaluated exactly (series / continued fraction); scoring in
//! the loop interpolates an exact 8193-entry table of ρ over `r² ∈ [0, τ²]` (error < 1e-6 · ρ(τ)), and
//! the IRLS weights one of w.
//!
//! # Loop
//! Each iteration draws a minimal sample (uniform or PROSAC, see [`super::sampler`]), solves it
//! (5-point E, 7-point F, closed-form 4-point H [`super::solvers::homography_4pt`]), and scores every
//! solution. When a solution beats the best so far (for E: the best unpolished solution so far,
//! PoseLib's local-optimisation trigger), it is polished by σ-consensus++: up to `irls_iterations` weighted least-squares fits
//! (Levenberg–Marquardt on the essential manifold for E minimising the weighted Sampson error,
//! Sampson-weighted 8-point for F, weighted DLT for H) with the weights `w(r)` of the current model; the polished
//! model replaces the best when its loss is lower. The final best model gets `10 · irls_iterations` more steps
//! (for E: refinement over all correspondences, first with the scoring loss, then with the wider
//! [`MagsacLoss::polishing`] loss). The iteration budget is updated adaptively,
//! `N = ⌈log(1 − confidence) / log(1 − (I/n)^m)⌉` with `I` the number of points with `r ≤ τ`,
//! bounded by `[min_iterations, max_iterations]`.
//!
//! # Near-planar scenes (E)
//! When the points lie close to a plane, the epipolar constraint leaves the pose ill-determined
//! along the family of essential matrices compatible with the plane's homography, and the loop
//! often ends near the plane's "twin" pose. So the polished E competes with the plane-induced
//! poses, as in COLMAP / ORB-SLAM-style model selection: a homography is fitted by MAGSAC++ to the
//! inliers of E with the wider tolerance [`PLANAR_THRESHOLD`]` · τ` (parallax moves near-planar
//! points off the plane by more than the noise), decomposed ([`super::pose::decompose_homography`]) into
//! its two essential matrices, and — when the plane holds at least [`PLANAR_CONTENDER`] of E's
//! inliers — each is polished like E (refinement over all correspondences with
//! [`MagsacLoss::polishing`]). The lowest polishing loss among E and the two polished twins wins,
//! where a correspondence that the candidate explains only with a point behind either camera counts
//! as an outlier (as PoseLib's MSAC score counts it), and a twin must be
//! physical: the plane's points in front of camera 0 on its plane ([`super::pose::plane_front_fraction`]
//! ≥ [`PLANAR_VISIBLE`]); when one twin is and the other is not, the other does not contend, nor
//! does E when it is nearer the non-physical twin. Why both: the epipolar residuals alone cannot
//! tell the twins apart — on the benchmark's near-planar scenes, in 21 of the 26 where the wrong
//! twin won and PoseLib found the true pose, the wrong pose had the lower MSAC score (squared
//! Sampson distance truncated at τ), and the true pose unrefined a higher one than it in 24: its
//! epipole often lies inside the image, where every correspondence is close to some epipolar line,
//! so outliers near the epipole pass as inliers; many of those triangulate behind a camera.
//! Benchmark near-planar AUC@5/10/20: 0.326/0.437/0.538 with the plain loss, 0.361/0.491/0.604 with
//! the visibility test, 0.431/0.583/0.712 with both (0.425/0.575/0.703 with the cheirality alone).
//! (Reporting the plane's own, unpolished pose when the plane holds nearly all inliers helped the
//! benchmark's near-planar scenes but cost accuracy on small-baseline 3D scenes, whose points all fit
//! the infinite homography within 3τ: not done.)
//!
//! The essential matrix is estimated in calibrated coordinates (`K0⁻¹ x̃0`, `K1⁻¹ x̃1`) and scored in
//! pixels through `F = K1⁻ᵀ E K0⁻¹`, so the threshold is always in pixels.
//!
//! # Degenerate input
//! Mismatched lengths, non-finite coordinates, fewer than `m` correspondences, an invalid
//! configuration or a singular K are errors. When no minimal sample yields a model, or the best
//! model has fewer than `max(2m, min_inliers)` inliers, the result is `Ok(None)` — "no model".
//! Everything is deterministic for a given seed.
//!
//! # Layout
//! The special functions of the loss (`gamma`), the loss and its tables ([`MagsacLoss`], `loss`),
//! the refinement on the essential manifold ([`refine`], public: it takes any [`MagsacLoss`]) and
//! the estimator (`estimator`: [`estimate`] and its loop); each depends only on those before it.
//! [`intrinsics`] and [`sampson`] are defined once for the whole two-view module (with the other
//! epipolar primitives that the metrics share) and re-exported here, next to the estimator that
//! takes and reports them.

mod estimator;
mod gamma;
mod loss;
pub mod refine;

pub use super::epipolar::{intrinsics, sampson};
pub use estimator::{
    estimate, transfer, Estimate, MagsacConfig, ModelKind, PLANAR_CONTENDER, PLANAR_ITERATIONS, PLANAR_THRESHOLD,
    PLANAR_VISIBLE,
};
pub use loss::{MagsacLoss, POLISH_CUTOFF, POLISH_SIGMA};
