//! Special functions of the MAGSAC++ loss: `ln Γ`, the regularised and plain incomplete gamma
//! functions and the χ quantile, in f64 (series below `x = a + 1`, continued fraction above).

/// `ln Γ(a)` for `a > 0` (Lanczos, g = 7, 9 terms; relative error ~1e-15).
pub(crate) fn ln_gamma(a: f64) -> f64 {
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
fn gamma_p(a: f64, x: f64) -> f64 {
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

/// `Q(a, x)` by the modified Lentz continued fraction, given `lg = ln Γ(a)` (converges fast for
/// `x ≥ a + 1`, where the series of [`gamma_p`] does not).
fn gamma_q_cf(a: f64, x: f64, lg: f64) -> f64 {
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
fn gamma_q(a: f64, x: f64) -> f64 {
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
pub(crate) fn upper_gamma(a: f64, x: f64) -> f64 {
    gamma_q(a, x) * ln_gamma(a).exp()
}

/// Lower incomplete gamma `γ(a, x)` (not regularised).
pub(crate) fn lower_gamma(a: f64, x: f64) -> f64 {
    gamma_p(a, x) * ln_gamma(a).exp()
}

/// `k` with `P(ν/2, k²/2) = q`: the q-quantile of the χ distribution with ν degrees of freedom.
pub(crate) fn chi_quantile(nu: f64, q: f64) -> f64 {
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn incomplete_gamma_values() {
        // Constants of danini/magsac for k = 3.64, ν = 4.
        let x = 3.64f64 * 3.64 / 2.0;
        assert!((upper_gamma(1.5, x) - 0.0036572608340910764).abs() < 1e-12);
        assert!((lower_gamma(2.5, x) - 1.3012265540498875).abs() < 1e-12);
        assert!((chi_quantile(4.0, 0.99).powi(2) - 13.276704135987622).abs() < 1e-9);
        assert!((gamma_p(1.0, 2.0) - (1.0 - (-2.0f64).exp())).abs() < 1e-14);
    }
}
