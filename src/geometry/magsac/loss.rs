//! The MAGSAC++ loss `ρ` and IRLS weight `w` (the formulas are in the [`magsac`](super)
//! documentation), exact and by interpolation in tables of 8193 exact values over `r² ∈ [0, τ²]`.

use super::gamma::{chi_quantile, ln_gamma, lower_gamma, upper_gamma};

/// The MAGSAC++ loss `ρ(r)` and IRLS weight `w(r)` of residuals `r ≥ 0` (pixels) for a threshold τ,
/// exact and by table (formulas in the [module documentation](super)).
#[derive(Debug, Clone)]
pub struct MagsacLoss {
    /// Degrees of freedom of the residual's χ distribution, ν = 4.
    nu: f64,
    /// The 0.99 quantile of χ_ν.
    k: f64,
    /// The residual beyond which a correspondence is an outlier (τ, or the polishing cut-off).
    pub(crate) threshold: f64,
    sigma_max: f64,
    /// `Γ((ν−1)/2, k²/2)`.
    upper_k: f64,
    /// `ρ` beyond the threshold.
    outlier_loss: f64,
    /// `1 / (2^{ν/2} Γ(ν/2))`.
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

impl MagsacLoss {
    /// The scoring loss of threshold τ (pixels): ν = 4 degrees of freedom, k = 0.99 quantile of χ₄,
    /// σ_max = τ / k.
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
