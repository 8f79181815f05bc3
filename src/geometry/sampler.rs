//! Minimal-sample generators: uniform and PROSAC, both driven by a seeded SplitMix64.
//!
//! Uniform: `m` distinct indices of `0..n`, drawn by a partial Fisher–Yates shuffle.
//!
//! PROSAC (Chum & Matas, CVPR 2005): correspondences are ranked by a given per-match confidence
//! (descending; ties by index). The t-th sample is drawn from the `n_t` best ranked points, where
//! `n_t` grows from `m` to `N` following the growth function
//! `T_{n+1} = T_n (n + 1) / (n + 1 − m)`, `T'_{n+1} = T'_n + ⌈T_{n+1} − T_n⌉`, `T_m = T_N ∏_{i<m} (m − i)/(N − i)`
//! with `T_N = 200 000`: sample `t ∈ (T'_{n−1}, T'_n]` is `m − 1` random points of the first `n − 1`
//! plus the n-th point; once `n = N` (or after `T_N` samples) samples are uniform over all points.

use crate::core::rng::SplitMix64;

/// Uniform integer in `0..n` (`n ≥ 1`) by rejection, free of modulo bias.
fn below(rng: &mut SplitMix64, n: usize) -> usize {
    let n = n as u64;
    let zone = u64::MAX - (u64::MAX % n);
    loop {
        let v = rng.next_u64();
        if v < zone {
            return (v % n) as usize;
        }
    }
}

/// `m` distinct indices from `pool[..n]` written to `out` (partial Fisher–Yates on a scratch copy).
fn draw(rng: &mut SplitMix64, pool: &mut [usize], n: usize, m: usize, out: &mut Vec<usize>) {
    for i in 0..m {
        let j = i + below(rng, n - i);
        pool.swap(i, j);
        out.push(pool[i]);
    }
}

/// A seeded generator of minimal samples, uniform or PROSAC (see the module documentation).
#[derive(Debug, Clone)]
pub struct Sampler {
    rng: SplitMix64,
    /// Scratch for the partial shuffle.
    pool: Vec<usize>,
    /// `None` for the uniform sampler.
    prosac: Option<Prosac>,
}

/// PROSAC's schedule.
#[derive(Debug, Clone)]
struct Prosac {
    /// Correspondences by decreasing confidence.
    order: Vec<usize>,
    /// Samples drawn so far.
    t: u64,
    /// Size of the current pool of best-ranked points.
    n: usize,
    /// `T_n`.
    tn: f64,
    /// `T'_n`.
    tn_prime: u64,
}

const PROSAC_TN: f64 = 200_000.0;

impl Sampler {
    /// Uniform sampler over `0..n`.
    pub fn uniform(n: usize, seed: u64) -> Self {
        Sampler { rng: SplitMix64(seed), pool: (0..n).collect(), prosac: None }
    }

    /// PROSAC for samples of size `m` over the correspondences ranked by `confidence` (length `n`;
    /// NaN ranks last).
    pub fn prosac(confidence: &[f64], m: usize, seed: u64) -> Self {
        let n_all = confidence.len();
        let mut order: Vec<usize> = (0..n_all).collect();
        let key = |i: usize| if confidence[i].is_nan() { f64::NEG_INFINITY } else { confidence[i] };
        order.sort_by(|&a, &b| key(b).total_cmp(&key(a)).then(a.cmp(&b)));
        let mut tn = PROSAC_TN;
        for i in 0..m {
            tn *= (m - i) as f64 / (n_all.max(m) - i) as f64;
        }
        Sampler {
            rng: SplitMix64(seed),
            pool: vec![0; n_all],
            prosac: Some(Prosac { order, t: 0, n: m, tn, tn_prime: 1 }),
        }
    }

    /// Writes `m` distinct indices (`m ≤ n`; for PROSAC, the `m` it was made for) into `out`
    /// (cleared first).
    pub fn sample(&mut self, m: usize, out: &mut Vec<usize>) {
        out.clear();
        let Sampler { rng, pool, prosac } = self;
        let Some(Prosac { order, t, n, tn, tn_prime }) = prosac else {
            let n = pool.len();
            draw(rng, pool, n, m, out);
            return;
        };
        let n_all = order.len();
        *t += 1;
        while *t > *tn_prime && *n < n_all {
            let next = *tn * (*n + 1) as f64 / (*n + 1 - m) as f64;
            *tn_prime += (next - *tn).ceil().max(0.0) as u64;
            *tn = next;
            *n += 1;
        }
        if *t as f64 > PROSAC_TN || *t > *tn_prime {
            pool.copy_from_slice(order);
            draw(rng, pool, n_all, m, out);
        } else {
            pool[..*n].copy_from_slice(&order[..*n]);
            draw(rng, pool, *n - 1, m - 1, out);
            out.push(order[*n - 1]);
        }
    }
}
