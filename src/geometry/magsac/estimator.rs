//! The MAGSAC++ estimator: input checks, the RANSAC loop with σ-consensus++ polishing, the local
//! optimisation of E and the near-planar competition (all described in the parent module).

use super::loss::MagsacLoss;
use super::refine;
use crate::geometry::epipolar::{self, EpipolarTerms};
use crate::geometry::linalg::{self, Mat3, Point};
use crate::geometry::sampler::Sampler;
use crate::geometry::{fivept, pose, solvers};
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
    /// Iterations run whatever the adaptive budget says (capped by `max_iterations`). Default 50.
    pub min_iterations: usize,
    /// Upper bound on the iterations, ≥ 1. Default 10 000.
    pub max_iterations: usize,
    /// IRLS steps of σ-consensus++. Default 3.
    pub irls_iterations: usize,
    /// A model needs at least `max(2m, min_inliers)` inliers to be reported. Default 0.
    pub min_inliers: usize,
    /// Seed of the sampler's SplitMix64 (the result is a function of the input and the seed). Default 0.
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
    /// Number of `true` in `inliers`.
    pub num_inliers: usize,
    /// Residual per correspondence, pixels.
    pub residuals: Vec<f64>,
    /// `L = Σ ρ(rᵢ)`.
    pub loss: f64,
    /// `1 / L`.
    pub score: f64,
    /// RANSAC iterations run (minimal samples drawn).
    pub iterations: usize,
    /// For E: `(R, t, number of inliers in front of both cameras)` by the cheirality test.
    pub pose: Option<(Mat3, [f64; 3], usize)>,
}

/// Residual tolerance of the homography fit behind the plane-induced essential hypotheses, in units
/// of τ (see the [module documentation](super); the fit runs on the essential model's inliers).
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

/// One estimation: the correspondences in pixels and in the model's coordinates, the scoring loss
/// and the calibrations.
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
    /// The model in pixels: `F = K1⁻ᵀ E K0⁻¹` for E, else the model itself.
    fn pixel_model(&self, m: &Mat3) -> Mat3 {
        match self.kind {
            ModelKind::Essential => epipolar::fundamental_from_essential_inv(m, &self.k0i, &self.k1i),
            _ => *m,
        }
    }
    /// Residual of `m` per correspondence (pixels; NaN counts as ∞) into `out` (cleared first).
    fn residuals(&self, m: &Mat3, out: &mut Vec<f64>) {
        out.clear();
        let pm = self.pixel_model(m);
        for i in 0..self.px0.len() {
            let r = match self.kind {
                ModelKind::Homography => transfer(&pm, &self.px0[i], &self.px1[i]),
                _ => epipolar::sampson(&pm, &self.px0[i], &self.px1[i]),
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
                    let terms = EpipolarTerms::new(f, &[ax[j], ay[j]], &[bx[j], by[j]]);
                    num2[j] = terms.e * terms.e;
                    den[j] = terms.sampson_den();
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
            let r = transfer(&pm, &self.px0[i], &self.px1[i]);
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
    /// [module documentation](super)): the homography of its inliers (`r ≤ τ`, pixels) by MAGSAC++ with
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

    /// The near-planar competition (see the [module documentation](super)) for the polished essential model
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
            for i in 0..w.len() {
                if w[i] > 0.0 {
                    let den = EpipolarTerms::new(&f, &self.px0[i], &self.px1[i]).sampson_den();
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

/// Robustly estimates `kind` from pixel correspondences `x0[i] ↔ x1[i]` (`[x, y]`, pixels) with
/// MAGSAC++. `k` = `(K0, K1)` is required for [`ModelKind::Essential`] and ignored otherwise.
/// Returns `Ok(None)` when no model with enough support exists (see the [module documentation](super)).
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
    let (c0, c1) = if kind == ModelKind::Essential {
        (
            x0.iter().map(|p| epipolar::calibrate(&k0i, p)).collect(),
            x1.iter().map(|p| epipolar::calibrate(&k1i, p)).collect(),
        )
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
