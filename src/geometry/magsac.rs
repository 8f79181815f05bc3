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
//! (5-point E, 7-point F, closed-form 4-point H [`solvers::homography_4pt`]), and scores every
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
//! points off the plane by more than the noise), decomposed ([`pose::decompose_homography`]) into
//! its two essential matrices, and — when the plane holds at least [`PLANAR_CONTENDER`] of E's
//! inliers — each is polished like E (refinement over all correspondences with
//! [`MagsacLoss::polishing`]). The lowest polishing loss among E and the two polished twins wins,
//! where a correspondence that the candidate explains only with a point behind either camera counts
//! as an outlier ([`Problem::cheiral_loss`], as PoseLib's MSAC score counts it), and a twin must be
//! physical: the plane's points in front of camera 0 on its plane ([`pose::plane_front_fraction`]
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

use super::linalg::{self, Mat3};
use super::sampler::Sampler;
use super::solvers::{self, Point};
use super::{fivept, pose, refine};
use crate::{Error, Result};

/// Which model to estimate.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ModelKind {
    /// Essential matrix (needs `K0`, `K1`); minimal sample 5.
    Essential,
    /// Fundamental matrix; minimal sample 7.
    Fundamental,
    /// Homography; minimal sample 4.
    Homography,
}

impl ModelKind {
    /// Minimal sample size `m`.
    pub fn sample_size(self) -> usize {
        match self {
            ModelKind::Essential => 5,
            ModelKind::Fundamental => 7,
            ModelKind::Homography => 4,
        }
    }
}

/// Settings of [`estimate`].
#[derive(Debug, Clone)]
pub struct MagsacConfig {
    /// Maximum residual of an inlier τ, pixels (`σ_max = τ / k`). Default 3.0.
    pub threshold: f64,
    /// Confidence for the adaptive termination, in (0, 1). Default 0.999.
    pub confidence: f64,
    pub min_iterations: usize,
    pub max_iterations: usize,
    /// IRLS steps of σ-consensus++. Default 3.
    pub irls_iterations: usize,
    /// A model needs at least `max(2m, min_inliers)` inliers to be reported. Default 0.
    pub min_inliers: usize,
    pub seed: u64,
    /// Per-correspondence confidences (higher first) switch the sampler to PROSAC.
    pub prosac_confidence: Option<Vec<f64>>,
}

impl Default for MagsacConfig {
    fn default() -> Self {
        MagsacConfig {
            threshold: 3.0,
            confidence: 0.999,
            min_iterations: 50,
            max_iterations: 10_000,
            irls_iterations: 3,
            min_inliers: 0,
            seed: 0,
            prosac_confidence: None,
        }
    }
}

/// Result of [`estimate`].
#[derive(Debug, Clone)]
pub struct Estimate {
    /// E (calibrated), F or H (pixels); unit Frobenius norm, largest entry positive.
    pub model: Mat3,
    /// `r ≤ τ`, per correspondence.
    pub inliers: Vec<bool>,
    pub num_inliers: usize,
    /// Residual per correspondence, pixels.
    pub residuals: Vec<f64>,
    /// `L = Σ ρ(rᵢ)`.
    pub loss: f64,
    /// `1 / L`.
    pub score: f64,
    pub iterations: usize,
    /// For E: `(R, t, number of inliers in front of both cameras)` by the cheirality test.
    pub pose: Option<(Mat3, [f64; 3], usize)>,
}

// ---- incomplete gamma functions ---------------------------------------------------------------

/// `ln Γ(a)` for `a > 0` (Lanczos, g = 7, 9 terms; relative error ~1e-15).
pub fn ln_gamma(a: f64) -> f64 {
    const G: [f64; 9] = [
        0.999_999_999_999_809_9,
        676.520_368_121_885_1,
        -1_259.139_216_722_402_8,
        771.323_428_777_653_1,
        -176.615_029_162_140_6,
        12.507_343_278_686_905,
        -0.138_571_095_265_720_12,
        9.984_369_578_019_572e-6,
        1.505_632_735_149_311_6e-7,
    ];
    if a < 0.5 {
        return (std::f64::consts::PI / (std::f64::consts::PI * a).sin()).ln() - ln_gamma(1.0 - a);
    }
    let a = a - 1.0;
    let mut s = G[0];
    for (i, g) in G.iter().enumerate().skip(1) {
        s += g / (a + i as f64);
    }
    let t = a + 7.5;
    0.5 * (2.0 * std::f64::consts::PI).ln() + (a + 0.5) * t.ln() - t + s.ln()
}

/// Regularised lower incomplete gamma `P(a, x) = γ(a, x) / Γ(a)`, `a > 0`, `x ≥ 0`.
pub fn gamma_p(a: f64, x: f64) -> f64 {
    if x <= 0.0 {
        return 0.0;
    }
    let lg = ln_gamma(a);
    if x < a + 1.0 {
        let (mut ap, mut sum, mut del) = (a, 1.0 / a, 1.0 / a);
        for _ in 0..500 {
            ap += 1.0;
            del *= x / ap;
            sum += del;
            if del.abs() < sum.abs() * 1e-17 {
                break;
            }
        }
        (sum.ln() - x + a * x.ln() - lg).exp()
    } else {
        1.0 - gamma_q_cf(a, x, lg)
    }
}

fn gamma_q_cf(a: f64, x: f64, lg: f64) -> f64 {
    // Modified Lentz continued fraction for Q(a, x).
    let tiny = 1e-300;
    let mut b = x + 1.0 - a;
    let mut c = 1.0 / tiny;
    let mut d = 1.0 / b;
    let mut h = d;
    for i in 1..500 {
        let an = -(i as f64) * (i as f64 - a);
        b += 2.0;
        d = an * d + b;
        if d.abs() < tiny {
            d = tiny;
        }
        c = b + an / c;
        if c.abs() < tiny {
            c = tiny;
        }
        d = 1.0 / d;
        let del = d * c;
        h *= del;
        if (del - 1.0).abs() < 1e-16 {
            break;
        }
    }
    (-x + a * x.ln() - lg).exp() * h
}

/// Regularised upper incomplete gamma `Q(a, x) = 1 − P(a, x)`.
pub fn gamma_q(a: f64, x: f64) -> f64 {
    if x <= 0.0 {
        return 1.0;
    }
    if x < a + 1.0 {
        1.0 - gamma_p(a, x)
    } else {
        gamma_q_cf(a, x, ln_gamma(a))
    }
}

/// Upper incomplete gamma `Γ(a, x)` (not regularised).
pub fn upper_gamma(a: f64, x: f64) -> f64 {
    gamma_q(a, x) * ln_gamma(a).exp()
}

/// Lower incomplete gamma `γ(a, x)` (not regularised).
pub fn lower_gamma(a: f64, x: f64) -> f64 {
    gamma_p(a, x) * ln_gamma(a).exp()
}

/// `k` with `P(ν/2, k²/2) = q`: the q-quantile of the χ distribution with ν degrees of freedom.
pub fn chi_quantile(nu: f64, q: f64) -> f64 {
    let (mut lo, mut hi) = (0.0f64, 100.0f64);
    for _ in 0..200 {
        let mid = 0.5 * (lo + hi);
        if gamma_p(nu / 2.0, mid * mid / 2.0) < q {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    0.5 * (lo + hi)
}

/// The MAGSAC++ loss and weight for a threshold τ (see the module documentation).
#[derive(Debug, Clone)]
pub struct MagsacLoss {
    pub nu: f64,
    pub k: f64,
    pub threshold: f64,
    pub sigma_max: f64,
    upper_k: f64,
    outlier_loss: f64,
    c: f64,
    /// `ρ / lut_scale` at `r² = τ² j / LUT_N`, `j = 0..=LUT_N`, for [`MagsacLoss::loss_fast`]
    /// (shared by all thresholds).
    lut: &'static [f64],
    /// `w / wlut_scale` at the same points, for [`MagsacLoss::weight_fast`].
    wlut: &'static [f64],
    lut_scale: f64,
    wlut_scale: f64,
}

/// σ_max of [`MagsacLoss::polishing`], in units of τ.
pub const POLISH_SIGMA: f64 = 0.7;
/// Residual cut-off of [`MagsacLoss::polishing`], in units of τ.
pub const POLISH_CUTOFF: f64 = 1.5;

const LUT_N: usize = 8192;

/// Residual tolerance of the homography fit behind the plane-induced essential hypotheses, in units
/// of τ (see the module documentation; the fit runs on the essential model's inliers).
pub const PLANAR_THRESHOLD: f64 = 3.0;
/// Iteration budget of that fit (on the inliers of E a plane, when there is one, holds most points).
pub const PLANAR_ITERATIONS: usize = 50;
/// The plane's twins compete only when its homography explains at least this fraction of the
/// essential model's inliers (below it the scene is not near-planar, and polishing the twins costs
/// time without changing the result: same pooled AUC on the 8 benchmark seeds).
pub const PLANAR_CONTENDER: f64 = 0.8;
/// A plane-induced pose is physical when at least this fraction of the plane's inliers lie in front
/// of camera 0 on its plane ([`pose::plane_front_fraction`]). Not 1: a wrong inlier of the
/// homography near the plane's horizon line must not veto the true pose. (On the benchmark's 200
/// near-planar scenes, measured before the competition's loss counted cheirality: 0.98 and 0.99
/// gave the same AUC, 1 one or two scenes more, 0.95 fewer.)
pub const PLANAR_VISIBLE: f64 = 0.99;

impl MagsacLoss {
    /// ν = 4 degrees of freedom, k = 0.99 quantile of χ₄, σ_max = τ / k.
    pub fn new(threshold: f64) -> Self {
        // ρ scales as τ ρ₁(r/τ) and w as w₁(r/τ)/τ: the tables are computed once, for τ = 1.
        static UNIT: std::sync::OnceLock<(f64, Vec<f64>, Vec<f64>)> = std::sync::OnceLock::new();
        let (k, lut, wlut) = UNIT.get_or_init(|| {
            let l = MagsacLoss::exact(1.0, None);
            (l.k, l.table(|l, r| l.loss(r)), l.table(|l, r| l.weight(r)))
        });
        let mut l = MagsacLoss::exact(threshold, Some(*k));
        (l.lut, l.wlut, l.lut_scale, l.wlut_scale) = (lut, wlut, threshold, 1.0 / threshold);
        l
    }

    /// The constants for threshold τ (σ_max = τ/k), without tables.
    fn exact(threshold: f64, k: Option<f64>) -> Self {
        let nu = 4.0;
        let k = k.unwrap_or_else(|| chi_quantile(nu, 0.99));
        let sigma_max = threshold / k;
        let upper_k = upper_gamma((nu - 1.0) / 2.0, k * k / 2.0);
        let outlier_loss = sigma_max * 2f64.powf((nu - 1.0) / 2.0) * lower_gamma((nu + 1.0) / 2.0, k * k / 2.0);
        let c = 1.0 / (2f64.powf(nu / 2.0) * ln_gamma(nu / 2.0).exp());
        MagsacLoss {
            nu,
            k,
            threshold,
            sigma_max,
            upper_k,
            outlier_loss,
            c,
            lut: &[],
            wlut: &[],
            lut_scale: 1.0,
            wlut_scale: 1.0,
        }
    }

    /// `f` at `r² = τ² j / LUT_N`, `j = 0..=LUT_N`.
    fn table(&self, f: impl Fn(&Self, f64) -> f64) -> Vec<f64> {
        (0..=LUT_N).map(|j| f(self, self.threshold * (j as f64 / LUT_N as f64).sqrt())).collect()
    }

    /// The loss of danini/magsac's σ-consensus++ polishing (`magsac.h`, `sigmaConsensusPlusPlus`,
    /// which scores with `σ_max = τ / k` but re-weights with a wider σ_max): the same formulas with
    /// `σ_max = POLISH_SIGMA · τ` and residuals cut at `POLISH_CUTOFF · τ` (`Γ((ν−1)/2, k²/2)` keeps
    /// k = 3.64), `ρ(r > cutoff) = ρ(cutoff)`.
    pub fn polishing(threshold: f64) -> Self {
        static UNIT: std::sync::OnceLock<(MagsacLoss, Vec<f64>, Vec<f64>)> = std::sync::OnceLock::new();
        let (unit, lut, wlut) = UNIT.get_or_init(|| {
            let mut l = MagsacLoss::exact(POLISH_CUTOFF, None);
            l.sigma_max = POLISH_SIGMA;
            l.outlier_loss = f64::INFINITY;
            l.outlier_loss = l.loss(POLISH_CUTOFF);
            let (a, b) = (l.table(|l, r| l.loss(r)), l.table(|l, r| l.weight(r)));
            (l, a, b)
        });
        let mut l = unit.clone();
        l.threshold = POLISH_CUTOFF * threshold;
        l.sigma_max = POLISH_SIGMA * threshold;
        l.outlier_loss *= threshold;
        (l.lut, l.wlut, l.lut_scale, l.wlut_scale) = (lut, wlut, threshold, 1.0 / threshold);
        l
    }

    /// `w(r)` by linear interpolation in `r²` of a table of 8193 exact values; zero beyond τ.
    pub fn weight_fast(&self, r: f64) -> f64 {
        if !(r <= self.threshold) {
            return 0.0;
        }
        let u = (r / self.threshold).powi(2) * LUT_N as f64;
        let j = (u as usize).min(LUT_N - 1);
        let f = u - j as f64;
        self.wlut_scale * (self.wlut[j] + f * (self.wlut[j + 1] - self.wlut[j]))
    }

    /// `ρ(r)` by linear interpolation in `r²` of a table of 8193 exact values (absolute deviation
    /// from [`MagsacLoss::loss`] below 1e-6 · ρ(τ)); used for scoring inside the RANSAC loop.
    pub fn loss_fast(&self, r: f64) -> f64 {
        if !(r <= self.threshold) {
            return self.outlier_loss;
        }
        let u = (r / self.threshold).powi(2) * LUT_N as f64;
        let j = (u as usize).min(LUT_N - 1);
        let f = u - j as f64;
        self.lut_scale * (self.lut[j] + f * (self.lut[j + 1] - self.lut[j]))
    }

    /// [`MagsacLoss::loss_fast`] of the squared residual `r2 = r²` (no square root; NaN counts
    /// as an outlier).
    #[inline]
    pub fn loss_fast_sq(&self, r2: f64) -> f64 {
        let t2 = self.threshold * self.threshold;
        if !(r2 <= t2) {
            return self.outlier_loss;
        }
        let u = r2 / t2 * LUT_N as f64;
        let j = (u as usize).min(LUT_N - 1);
        let f = u - j as f64;
        self.lut_scale * (self.lut[j] + f * (self.lut[j + 1] - self.lut[j]))
    }

    /// [`MagsacLoss::loss_fast_sq`] of `r² = num2 / den` (`den > 0`; otherwise an outlier), without
    /// the division for the outliers: `r² > τ²` is tested as `num2 > τ² den` (most residuals of a bad
    /// model, the common case in RANSAC scoring).
    #[inline]
    pub fn loss_fast_ratio(&self, num2: f64, den: f64) -> f64 {
        let t2 = self.threshold * self.threshold;
        if !(den > 0.0 && num2 <= t2 * den) {
            return self.outlier_loss;
        }
        self.loss_fast_sq(num2 / den)
    }

    /// `Σᵢ ρ(rᵢ)` by [`MagsacLoss::loss_fast`].
    pub fn total_fast(&self, res: &[f64]) -> f64 {
        res.iter().map(|&r| self.loss_fast(r)).sum()
    }

    /// `ρ(r)`, `r ≥ 0` in pixels.
    pub fn loss(&self, r: f64) -> f64 {
        if !(r <= self.threshold) {
            return self.outlier_loss;
        }
        let s2 = self.sigma_max * self.sigma_max;
        let x = r * r / (2.0 * s2);
        let v = s2 / 2.0 * lower_gamma((self.nu + 1.0) / 2.0, x)
            + r * r / 4.0 * (upper_gamma((self.nu - 1.0) / 2.0, x) - self.upper_k);
        v * 2f64.powf((self.nu + 1.0) / 2.0) / self.sigma_max
    }

    /// `w(r)`, zero beyond τ.
    pub fn weight(&self, r: f64) -> f64 {
        if !(r <= self.threshold) {
            return 0.0;
        }
        let x = r * r / (2.0 * self.sigma_max * self.sigma_max);
        (self.c * 2f64.powf((self.nu - 1.0) / 2.0) / self.sigma_max
            * (upper_gamma((self.nu - 1.0) / 2.0, x) - self.upper_k))
            .max(0.0)
    }
}

// ---- residuals -------------------------------------------------------------------------------

/// Sampson distance (pixels, not squared) of `x̃1ᵀ F x̃0 = 0`:
/// `|x̃1ᵀFx̃0| / sqrt((Fx̃0)₁² + (Fx̃0)₂² + (Fᵀx̃1)₁² + (Fᵀx̃1)₂²)`.
pub fn sampson(f: &Mat3, a: &Point, b: &Point) -> f64 {
    let fa = linalg::mul_vec(f, &[a[0], a[1], 1.0]);
    let ftb = linalg::mul_vec(&linalg::transpose(f), &[b[0], b[1], 1.0]);
    let num = b[0] * fa[0] + b[1] * fa[1] + fa[2];
    let den = fa[0] * fa[0] + fa[1] * fa[1] + ftb[0] * ftb[0] + ftb[1] * ftb[1];
    if den > 0.0 {
        num.abs() / den.sqrt()
    } else {
        f64::INFINITY
    }
}

/// Transfer distance `‖x1 − π(H x̃0)‖` (pixels); ∞ when `H x̃0` is at infinity.
pub fn transfer(h: &Mat3, a: &Point, b: &Point) -> f64 {
    let v = linalg::mul_vec(h, &[a[0], a[1], 1.0]);
    if v[2].abs() < 1e-300 {
        return f64::INFINITY;
    }
    let w = 1.0 / v[2];
    let (dx, dy) = (v[0] * w - b[0], v[1] * w - b[1]);
    // Not `hypot` (a slow libm call, half of the homography estimator's time); pixel residuals
    // cannot overflow the squares.
    (dx * dx + dy * dy).sqrt()
}

/// Buffers reused across the iterations.
#[derive(Default)]
struct Scratch {
    mask: Vec<bool>,
    idx: Vec<usize>,
    models: Vec<Mat3>,
}

struct Problem<'a> {
    kind: ModelKind,
    px0: &'a [Point],
    px1: &'a [Point],
    /// Calibrated coordinates for E, else the pixels.
    c0: Vec<Point>,
    c1: Vec<Point>,
    /// The pixel coordinates again, one array per coordinate (`[x0, y0, x1, y1]`), for the
    /// blockwise scoring loop of [`Problem::bounded_loss`] (E and F; empty for H).
    soa: [Vec<f64>; 4],
    loss: MagsacLoss,
    k0: Mat3,
    k0i: Mat3,
    k1i: Mat3,
}

impl Problem<'_> {
    fn pixel_model(&self, m: &Mat3) -> Mat3 {
        match self.kind {
            ModelKind::Essential => linalg::mul(&linalg::mul(&linalg::transpose(&self.k1i), m), &self.k0i),
            _ => *m,
        }
    }
    fn residuals(&self, m: &Mat3, out: &mut Vec<f64>) {
        out.clear();
        let pm = self.pixel_model(m);
        for i in 0..self.px0.len() {
            let r = match self.kind {
                ModelKind::Homography => transfer(&pm, &self.px0[i], &self.px1[i]),
                _ => sampson(&pm, &self.px0[i], &self.px1[i]),
            };
            out.push(if r.is_nan() { f64::INFINITY } else { r });
        }
    }
    /// `Σ ρ(rᵢ)` of `m`, or `None` as soon as the partial sum reaches `bound`.
    fn bounded_loss(&self, m: &Mat3, bound: f64) -> Option<f64> {
        let pm = self.pixel_model(m);
        let mut l = 0.0;
        if self.kind != ModelKind::Homography {
            // The squared Sampson distance (without the square root) in blocks of `BLOCK` points: the
            // residuals of a block are computed branch-free (vectorisable), then summed in order with
            // one bound check per block. The losses are ≥ 0, so checking per block exits exactly
            // when checking per point would (a few points later) and the sum is the same.
            const BLOCK: usize = 8;
            let f = &pm;
            let [x0, y0, x1, y1] = &self.soa;
            let n = x0.len();
            let (mut num2, mut den) = ([0.0f64; BLOCK], [0.0f64; BLOCK]);
            let mut start = 0;
            while start < n {
                let len = BLOCK.min(n - start);
                let (ax, ay, bx, by) = (
                    &x0[start..start + len],
                    &y0[start..start + len],
                    &x1[start..start + len],
                    &y1[start..start + len],
                );
                for j in 0..len {
                    let fa0 = f[0][0] * ax[j] + f[0][1] * ay[j] + f[0][2];
                    let fa1 = f[1][0] * ax[j] + f[1][1] * ay[j] + f[1][2];
                    let fa2 = f[2][0] * ax[j] + f[2][1] * ay[j] + f[2][2];
                    let fb0 = f[0][0] * bx[j] + f[1][0] * by[j] + f[2][0];
                    let fb1 = f[0][1] * bx[j] + f[1][1] * by[j] + f[2][1];
                    let num = bx[j] * fa0 + by[j] * fa1 + fa2;
                    num2[j] = num * num;
                    den[j] = fa0 * fa0 + fa1 * fa1 + fb0 * fb0 + fb1 * fb1;
                }
                for j in 0..len {
                    l += self.loss.loss_fast_ratio(num2[j], den[j]);
                }
                if l >= bound {
                    return None;
                }
                start += len;
            }
            return Some(l);
        }
        for i in 0..self.px0.len() {
            let r = match self.kind {
                ModelKind::Homography => transfer(&pm, &self.px0[i], &self.px1[i]),
                _ => sampson(&pm, &self.px0[i], &self.px1[i]),
            };
            l += self.loss.loss_fast(if r.is_nan() { f64::INFINITY } else { r });
            if l >= bound {
                return None;
            }
        }
        Some(l)
    }

    /// Models of the minimal sample `idx` into `out` (cleared first).
    fn minimal(&self, idx: &[usize], out: &mut Vec<Mat3>) {
        out.clear();
        if self.kind == ModelKind::Essential {
            // Allocation-free: fixed-size solver, SVD-free pose candidates. Cheirality on the sample:
            // a solution whose (R, t) candidates all leave a point behind a camera is not a physical
            // pose (this also removes the twin solutions of near-planar scenes).
            let a: [Point; 5] = std::array::from_fn(|k| self.c0[idx[k]]);
            let b: [Point; 5] = std::array::from_fn(|k| self.c1[idx[k]]);
            let mut sols = [[[0.0; 3]; 3]; 10];
            let n = fivept::essential_5pt_minimal(&a, &b, false, &mut sols);
            out.extend(sols[..n].iter().filter(|e| pose::cheiral_pose_all(e, &a, &b).is_some()));
            return;
        }
        if self.kind == ModelKind::Homography {
            // Closed form, allocation-free.
            let a: [Point; 4] = std::array::from_fn(|k| self.c0[idx[k]]);
            let b: [Point; 4] = std::array::from_fn(|k| self.c1[idx[k]]);
            out.extend(solvers::homography_4pt(&a, &b));
            return;
        }
        let a: Vec<Point> = idx.iter().map(|&i| self.c0[i]).collect();
        let b: Vec<Point> = idx.iter().map(|&i| self.c1[i]).collect();
        out.extend(solvers::fundamental_7pt(&a, &b).unwrap_or_default());
    }

    /// Local optimisation of an essential matrix `e` (loss `l`, residuals `res`): the (R, t) chosen
    /// by cheirality over all its inliers (`r ≤ τ`), refined by [`refine::refine_essential`] over the
    /// correspondences with `r ≤ radius` (a subset, for speed, inside the loop) for at most `iters`
    /// steps; kept when its MAGSAC++ loss over all correspondences is lower.
    fn lo_essential(
        &self,
        e: &Mat3,
        l: f64,
        res: &[f64],
        radius: f64,
        iters: usize,
        scratch: &mut Scratch,
    ) -> (Mat3, f64) {
        let Some(ne) = self.refine_with(e, res, radius, iters, scratch, &self.loss) else { return (*e, l) };
        match self.bounded_loss(&ne, l) {
            Some(nl) => (ne, nl),
            None => (*e, l),
        }
    }

    /// The final polish of an essential matrix: [`refine::refine_essential`] over all
    /// correspondences with [`MagsacLoss::polishing`]; returns the polished model and its MAGSAC++
    /// loss (which may be higher than `l`).
    fn polish_essential(&self, e: &Mat3, l: f64, res: &[f64], iters: usize, scratch: &mut Scratch) -> (Mat3, f64) {
        let pl = MagsacLoss::polishing(self.loss.threshold);
        let Some(ne) = self.refine_with(e, res, f64::INFINITY, iters, scratch, &pl) else { return (*e, l) };
        (ne, self.bounded_loss(&ne, f64::INFINITY).unwrap_or(f64::INFINITY))
    }

    fn refine_with(
        &self,
        e: &Mat3,
        res: &[f64],
        radius: f64,
        iters: usize,
        scratch: &mut Scratch,
        loss: &MagsacLoss,
    ) -> Option<Mat3> {
        scratch.mask.clear();
        scratch.mask.extend(res.iter().map(|&r| r <= self.loss.threshold));
        if scratch.mask.iter().filter(|m| **m).count() < 6 {
            return None;
        }
        let (r, t, _) = pose::recover_pose(e, &self.c0, &self.c1, Some(&scratch.mask)).ok()?;
        scratch.idx.clear();
        scratch.idx.extend((0..res.len()).filter(|&i| res[i] <= radius));
        let (r, t, _) =
            refine::refine_essential(self.px0, self.px1, &scratch.idx, &self.k0i, &self.k1i, loss, &r, &t, iters);
        linalg::normalize_projective(&pose::essential_from_rt(&r, &t))
    }

    /// The plane-induced essential hypotheses of an essential model with residuals `res` (see the
    /// module documentation): the homography of its inliers (`r ≤ τ`, pixels) by MAGSAC++ with
    /// threshold [`PLANAR_THRESHOLD`]` · τ` and [`PLANAR_ITERATIONS`] iterations (σ-consensus++ only on
    /// the final model, 10 steps), decomposed in calibrated coordinates (`K1⁻¹ H K0`) into its two
    /// essential matrices `[t]ₓ R` (unit Frobenius norm, largest entry positive), each with its
    /// visibility ([`pose::plane_front_fraction`] of the homography's inliers ≥ [`PLANAR_VISIBLE`]),
    /// and the fraction of the inliers within the homography's tolerance. No twins with fewer than 8
    /// inliers or without a homography.
    fn planar_essentials(&self, res: &[f64], seed: u64) -> (Vec<(Mat3, bool)>, f64) {
        let idx: Vec<usize> = (0..res.len()).filter(|&i| res[i] <= self.loss.threshold).collect();
        if idx.len() < 8 {
            return (Vec::new(), 0.0);
        }
        let a: Vec<Point> = idx.iter().map(|&i| self.px0[i]).collect();
        let b: Vec<Point> = idx.iter().map(|&i| self.px1[i]).collect();
        let cfg = MagsacConfig {
            threshold: PLANAR_THRESHOLD * self.loss.threshold,
            min_iterations: PLANAR_ITERATIONS,
            max_iterations: PLANAR_ITERATIONS,
            irls_iterations: 0,
            seed,
            ..Default::default()
        };
        let Ok(Some(h)) = estimate(ModelKind::Homography, &a, &b, None, &cfg) else { return (Vec::new(), 0.0) };
        let frac = h.num_inliers as f64 / idx.len() as f64;
        let hc = linalg::mul(&linalg::mul(&self.k1i, &h.model), &self.k0);
        let Some(sols) = pose::decompose_homography(&hc) else { return (Vec::new(), frac) };
        let plane: Vec<Point> = idx.iter().zip(&h.inliers).filter(|(_, &inl)| inl).map(|(&i, _)| self.c0[i]).collect();
        let visible = |n: &[f64; 3]| pose::plane_front_fraction(n, &plane) >= PLANAR_VISIBLE;
        // Solutions 2 and 3 negate (t, n) of 0 and 1: the same essential matrices up to sign.
        (
            sols[..2]
                .iter()
                .filter_map(|(r, t, n)| {
                    linalg::normalize_projective(&pose::essential_from_rt(r, t)).map(|e| (e, visible(n)))
                })
                .collect(),
            frac,
        )
    }

    /// The near-planar competition (see the module documentation) for the polished essential model
    /// `e` (MAGSAC++ loss `l`, residuals `res`): each plane-induced pose of [`Problem::planar_essentials`]
    /// is polished like `e` ([`Problem::polish_essential`]); the lowest polishing loss among the
    /// contenders wins (`e` itself when the plane holds fewer than [`PLANAR_CONTENDER`] of its
    /// inliers). When some of the plane's poses are physical and some are not, only the physical ones
    /// contend, and `e` only when it is nearer a physical one than a non-physical one: the twin of a
    /// plane seen from behind is no pose, however well it fits. Returns the model and its MAGSAC++ loss.
    fn planar_select(&self, e: Mat3, l: f64, res: &[f64], seed: u64, scratch: &mut Scratch) -> (Mat3, f64) {
        let (twins, plane_fraction) = self.planar_essentials(res, seed);
        if plane_fraction < PLANAR_CONTENDER {
            return (e, l);
        }
        let pl = MagsacLoss::polishing(self.loss.threshold);
        let mut pres = Vec::with_capacity(res.len());
        let mixed = twins.iter().any(|t| t.1) && twins.iter().any(|t| !t.1);
        let e_contends = !mixed || {
            // ‖a ∓ b‖: essential matrices are defined up to sign.
            let dist = |a: &Mat3, b: &Mat3| {
                let (mut dm, mut dp) = (0.0, 0.0);
                for (x, y) in a.iter().flatten().zip(b.iter().flatten()) {
                    dm += (x - y) * (x - y);
                    dp += (x + y) * (x + y);
                }
                f64::min(dm, dp)
            };
            let en = linalg::normalize_projective(&e).unwrap_or(e);
            twins.iter().min_by(|a, b| dist(&en, &a.0).total_cmp(&dist(&en, &b.0))).is_some_and(|t| t.1)
        };
        let mut best = (if e_contends { self.cheiral_loss(&e, res, &pl) } else { f64::INFINITY }, e, l);
        for (twin, physical) in &twins {
            if mixed && !physical {
                continue;
            }
            self.residuals(twin, &mut pres);
            // The twin's own loss stands when the refinement cannot run (too few inliers).
            let twin_l = self.bounded_loss(twin, f64::INFINITY).unwrap_or(f64::INFINITY);
            let (polished, polished_l) = self.polish_essential(twin, twin_l, &pres, 50, scratch);
            self.residuals(&polished, &mut pres);
            let c = self.cheiral_loss(&polished, &pres, &pl);
            if c < best.0 {
                best = (c, polished, polished_l);
            }
        }
        (best.1, best.2)
    }

    /// `Σ ρ(rᵢ)` of the essential model `m` under `loss`, with every correspondence within the loss's
    /// cut-off that triangulates behind either camera (for the pose of `m` that puts the most of
    /// them in front, [`pose::recover_pose`]) counted as an outlier, as PoseLib's MSAC score does: a
    /// model that explains a correspondence only with negative depth does not explain it. `res`: the
    /// residuals of `m` ([`Problem::residuals`]).
    fn cheiral_loss(&self, m: &Mat3, res: &[f64], loss: &MagsacLoss) -> f64 {
        let mask: Vec<bool> = res.iter().map(|&r| r <= loss.threshold).collect();
        let Ok((r, t, _)) = pose::recover_pose(m, &self.c0, &self.c1, Some(&mask)) else { return f64::INFINITY };
        let behind = |i: usize| {
            let depths = pose::triangulate_depths(&r, &t, &self.c0[i], &self.c1[i]);
            !depths.is_some_and(|(d0, d1)| d0 > 0.0 && d1 > 0.0)
        };
        // Only correspondences inside the cut-off are triangulated: the others are outliers already.
        (0..res.len()).map(|i| loss.loss_fast(if mask[i] && behind(i) { f64::INFINITY } else { res[i] })).sum()
    }

    /// Weighted least squares from the MAGSAC++ weights `w` of the current model `cur`. For E and F
    /// the algebraic residual is divided by the Sampson denominator of `cur` (pixels), so the fit
    /// minimises `Σ wᵢ · sampsonᵢ²` to first order (for E the calibrated algebraic residual equals
    /// the pixel one of `F = K1⁻ᵀ E K0⁻¹`).
    fn weighted(&self, cur: &Mat3, w: &[f64]) -> Option<Mat3> {
        let mut w = w.to_vec();
        if self.kind != ModelKind::Homography {
            let f = self.pixel_model(cur);
            let ft = linalg::transpose(&f);
            for i in 0..w.len() {
                if w[i] > 0.0 {
                    let (a, b) = (&self.px0[i], &self.px1[i]);
                    let fa = linalg::mul_vec(&f, &[a[0], a[1], 1.0]);
                    let fb = linalg::mul_vec(&ft, &[b[0], b[1], 1.0]);
                    let den = fa[0] * fa[0] + fa[1] * fa[1] + fb[0] * fb[0] + fb[1] * fb[1];
                    w[i] = if den > 0.0 && den.is_finite() { w[i] / den } else { 0.0 };
                }
            }
            let mx = w.iter().fold(0.0f64, |m, v| m.max(*v));
            if mx > 0.0 {
                w.iter_mut().for_each(|v| *v /= mx);
            }
        }
        let idx: Vec<usize> = (0..w.len()).filter(|&i| w[i] > 0.0).collect();
        let a: Vec<Point> = idx.iter().map(|&i| self.c0[i]).collect();
        let b: Vec<Point> = idx.iter().map(|&i| self.c1[i]).collect();
        let ww: Vec<f64> = idx.iter().map(|&i| w[i]).collect();
        let r = match self.kind {
            ModelKind::Fundamental if idx.len() >= 8 => solvers::fundamental_8pt(&a, &b, Some(&ww)),
            ModelKind::Homography if idx.len() >= 4 => solvers::homography_dlt_normal(&a, &b, Some(&ww)),
            _ => return None,
        };
        r.ok().and_then(|v| v.into_iter().next())
    }
}

/// σ-consensus++: up to `iters` IRLS steps from `model` (loss `l`, residuals `res`); a step is kept
/// only while it lowers the MAGSAC++ loss.
fn polish(prob: &Problem<'_>, model: Mat3, l: f64, mut res: Vec<f64>, iters: usize) -> (Mat3, f64) {
    let loss = &prob.loss;
    let (mut cur, mut cur_l) = (model, l);
    for _ in 0..iters {
        let w: Vec<f64> = res.iter().map(|&r| loss.weight_fast(r)).collect();
        let Some(p) = prob.weighted(&cur, &w) else { break };
        let mut pres = Vec::with_capacity(res.len());
        prob.residuals(&p, &mut pres);
        let pl = loss.total_fast(&pres);
        if pl < cur_l {
            cur = p;
            cur_l = pl;
            res = pres;
        } else {
            break;
        }
    }
    (cur, cur_l)
}

/// Calibration matrix `[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]`.
pub fn intrinsics(fx: f64, fy: f64, cx: f64, cy: f64) -> Mat3 {
    [[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]]
}

/// Robustly estimates `kind` from pixel correspondences `x0[i] ↔ x1[i]` (`[x, y]`, pixels) with
/// MAGSAC++. `k` = `(K0, K1)` is required for [`ModelKind::Essential`] and ignored otherwise.
/// Returns `Ok(None)` when no model with enough support exists (see the module documentation).
pub fn estimate(
    kind: ModelKind,
    x0: &[Point],
    x1: &[Point],
    k: Option<(&Mat3, &Mat3)>,
    cfg: &MagsacConfig,
) -> Result<Option<Estimate>> {
    let what = "MAGSAC++ input";
    let m = kind.sample_size();
    if x0.len() != x1.len() {
        return Err(Error::mismatch(what, format!("{} points in image 0 but {} in image 1", x0.len(), x1.len())));
    }
    if x0.len() < m {
        return Err(Error::invalid(
            what,
            format!("{} correspondences given, at least {m} needed for {kind:?}", x0.len()),
        ));
    }
    if let Some(i) = (0..x0.len()).find(|&i| !(x0[i].iter().chain(&x1[i]).all(|v| v.is_finite()))) {
        return Err(Error::invalid(what, format!("correspondence {i} has a non-finite coordinate")));
    }
    if !(cfg.threshold > 0.0 && cfg.threshold.is_finite()) {
        return Err(Error::invalid("threshold", format!("{} px, expected a finite value > 0", cfg.threshold)));
    }
    if !(cfg.confidence > 0.0 && cfg.confidence < 1.0) {
        return Err(Error::invalid("confidence", format!("{}, expected a value in (0, 1)", cfg.confidence)));
    }
    if cfg.max_iterations == 0 {
        return Err(Error::invalid("max_iterations", "0, expected ≥ 1"));
    }
    if let Some(c) = &cfg.prosac_confidence {
        if c.len() != x0.len() {
            return Err(Error::mismatch(
                "PROSAC confidences",
                format!("{} values for {} correspondences", c.len(), x0.len()),
            ));
        }
    }
    let (k0, k1) = match (kind, k) {
        (ModelKind::Essential, None) => {
            return Err(Error::invalid("essential estimation", "intrinsics K0 and K1 are required"));
        }
        (_, Some((a, b))) => (*a, *b),
        (_, None) => (linalg::IDENTITY, linalg::IDENTITY),
    };
    let (Some(k0i), Some(k1i)) = (linalg::inverse(&k0), linalg::inverse(&k1)) else {
        return Err(Error::invalid("intrinsics", "K0 or K1 is singular or non-finite"));
    };
    let norm = |ki: &Mat3, p: &Point| {
        let v = linalg::mul_vec(ki, &[p[0], p[1], 1.0]);
        [v[0] / v[2], v[1] / v[2]]
    };
    let (c0, c1) = if kind == ModelKind::Essential {
        (x0.iter().map(|p| norm(&k0i, p)).collect(), x1.iter().map(|p| norm(&k1i, p)).collect())
    } else {
        (x0.to_vec(), x1.to_vec())
    };
    // Only the Sampson scoring of E and F reads them (H scores by transfer error from px0/px1).
    let soa = if kind == ModelKind::Homography {
        Default::default()
    } else {
        [
            x0.iter().map(|p| p[0]).collect(),
            x0.iter().map(|p| p[1]).collect(),
            x1.iter().map(|p| p[0]).collect(),
            x1.iter().map(|p| p[1]).collect(),
        ]
    };
    let prob = Problem { kind, px0: x0, px1: x1, c0, c1, soa, loss: MagsacLoss::new(cfg.threshold), k0, k0i, k1i };
    let n = x0.len();
    let mut sampler = match &cfg.prosac_confidence {
        Some(c) => Sampler::prosac(c, m, cfg.seed),
        None => Sampler::uniform(n, cfg.seed),
    };
    let count = |res: &[f64]| res.iter().filter(|&&r| r <= cfg.threshold).count();

    let mut best: Option<(Mat3, f64)> = None;
    let mut best_raw = f64::INFINITY;
    let mut res = Vec::with_capacity(n);
    let mut sample = Vec::with_capacity(m);
    let mut scratch = Scratch::default();
    let mut models = std::mem::take(&mut scratch.models);
    let mut budget = cfg.max_iterations;
    let mut it = 0usize;
    // Local optimisation inside the loop works on the correspondences within 3τ of the model.
    let lo_radius = 3.0 * cfg.threshold;
    while it < budget.max(cfg.min_iterations.min(cfg.max_iterations)) {
        it += 1;
        sampler.sample(m, &mut sample);
        prob.minimal(&sample, &mut models);
        for model in models.iter() {
            // Score with early exit once the loss cannot beat the best so far.
            // For E, local optimisation runs when a minimal model beats the best *minimal* model so
            // far (PoseLib's trigger): a good sample's raw model rarely beats an already-refined one,
            // so comparing against the refined best would leave better basins unexplored. (For F and
            // H, measured neither way, the refined best stays the bar.)
            let bound = match (kind, &best) {
                (ModelKind::Essential, _) => best_raw,
                (_, Some(b)) => b.1,
                (_, None) => f64::INFINITY,
            };
            let Some(l) = prob.bounded_loss(model, bound) else { continue };
            best_raw = best_raw.min(l);
            prob.residuals(model, &mut res);
            let (cur, cur_l) = if kind == ModelKind::Essential {
                prob.lo_essential(model, l, &res, lo_radius, 4 * cfg.irls_iterations, &mut scratch)
            } else {
                polish(&prob, *model, l, res.clone(), cfg.irls_iterations)
            };
            if best.as_ref().is_some_and(|b| b.1 <= cur_l) {
                continue;
            }
            prob.residuals(&cur, &mut res);
            let inl = count(&res);
            best = Some((cur, cur_l));
            let ratio = inl as f64 / n as f64;
            let needed = if ratio >= 1.0 {
                0.0
            } else {
                let denom = (1.0 - ratio.powi(m as i32)).ln();
                if denom < 0.0 {
                    ((1.0 - cfg.confidence).ln() / denom).ceil()
                } else {
                    f64::INFINITY
                }
            };
            if needed.is_finite() && needed < budget as f64 {
                budget = needed as usize;
            }
        }
    }
    let Some((model, l)) = best else { return Ok(None) };
    prob.residuals(&model, &mut res);
    // Final σ-consensus++ with more steps, over all correspondences.
    let (model, l) = if kind == ModelKind::Essential {
        // The best model refined with the scoring loss, then with the wider polishing loss of
        // the reference implementation (kept unconditionally: it optimises a different objective).
        let (m1, l1) = prob.lo_essential(&model, l, &res.clone(), f64::INFINITY, 50, &mut scratch);
        prob.residuals(&m1, &mut res);
        let (m2, l2) = prob.polish_essential(&m1, l1, &res.clone(), 50, &mut scratch);
        prob.residuals(&m2, &mut res);
        prob.planar_select(m2, l2, &res, cfg.seed, &mut scratch)
    } else {
        polish(&prob, model, l, res.clone(), 10 * cfg.irls_iterations.max(1))
    };
    prob.residuals(&model, &mut res);
    let inliers: Vec<bool> = res.iter().map(|&r| r <= cfg.threshold).collect();
    let num_inliers = inliers.iter().filter(|v| **v).count();
    if num_inliers < (2 * m).max(cfg.min_inliers) {
        return Ok(None);
    }
    let pose = if kind == ModelKind::Essential {
        Some(pose::recover_pose(&model, &prob.c0, &prob.c1, Some(&inliers))?)
    } else {
        None
    };
    Ok(Some(Estimate { model, inliers, num_inliers, residuals: res, loss: l, score: 1.0 / l, iterations: it, pose }))
}
