//! Property tests of the matcher: Sinkhorn marginals, permutation equivariance, finiteness on
//! extreme inputs, and match-extraction invariants.

mod common;

use ndarray::Array2;
use openglue::core::SplitMix64;
use openglue::features::{Features, SideInfoMethod};
use openglue::nn::matches::extract_matches;
use openglue::nn::sinkhorn::log_optimal_transport;
use openglue::nn::weights::random::random_state_dict;
use openglue::nn::{AttentionKind, MatcherConfig, OpenGlue};
use proptest::prelude::*;

fn small_config(
    attention: AttentionKind,
    heads: usize,
    side: SideInfoMethod,
    residual: bool,
    offset: bool,
) -> MatcherConfig {
    MatcherConfig {
        descriptor_dim: 16,
        num_stages: 2,
        num_heads: heads,
        attention,
        use_offset: offset,
        residual,
        side_info: side,
        encoder_hidden: vec![8, 16],
        log_response: false,
        sinkhorn_iters: 20,
        sinkhorn_reg: 1.0,
        match_threshold: 0.2,
    }
}

use common::random_features as features;

fn permute(f: &Features, perm: &[usize]) -> Features {
    let d = f.descriptor_dim;
    Features {
        keypoints: perm.iter().map(|&i| f.keypoints[i]).collect(),
        lafs: perm.iter().map(|&i| f.lafs[i]).collect(),
        responses: perm.iter().map(|&i| f.responses[i]).collect(),
        descriptors: perm.iter().flat_map(|&i| f.descriptors[i * d..(i + 1) * d].iter().copied()).collect(),
        descriptor_dim: d,
        image_size: f.image_size,
    }
}

fn attention_strategy() -> impl Strategy<Value = AttentionKind> {
    prop_oneof![
        Just(AttentionKind::Softmax),
        Just(AttentionKind::Linear),
        Just(AttentionKind::FavorRelu),
        Just(AttentionKind::FavorSoftmax)
    ]
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 48, ..ProptestConfig::default() })]

    /// exp(log_assignment) has row sums 1 (M rows) and N (dustbin row) and column sums 1 and M.
    /// Columns hold exactly after every iteration (v is updated last); rows converge, so they are
    /// checked after many iterations.
    #[test]
    fn sinkhorn_meets_its_marginals(m in 1usize..40, n in 1usize..40, seed in any::<u64>(), dustbin in -2.0f64..3.0) {
        let mut rng = SplitMix64(seed);
        let scores = Array2::from_shape_fn((m, n), |_| rng.normal() * 2.0);
        let la = log_optimal_transport(scores.view(), dustbin, 20, 1.0);
        let p = la.mapv(f64::exp);
        for j in 0..=n {
            let want = if j == n { m as f64 } else { 1.0 };
            let got: f64 = p.column(j).sum();
            prop_assert!((got - want).abs() < 1e-9 * want.max(1.0), "column {j}: {got} vs {want}");
        }
        let la = log_optimal_transport(scores.view(), dustbin, 2000, 1.0);
        let p = la.mapv(f64::exp);
        for i in 0..=m {
            let want = if i == m { n as f64 } else { 1.0 };
            let got: f64 = p.row(i).sum();
            prop_assert!((got - want).abs() < 1e-6 * want.max(1.0), "row {i}: {got} vs {want}");
        }
    }

    /// Permuting either image's keypoints permutes the rows/columns of the log assignment and the
    /// matches accordingly.
    #[test]
    fn matcher_is_permutation_equivariant(
        attention in attention_strategy(),
        heads in prop_oneof![Just(1usize), Just(2), Just(4)],
        side in prop::sample::select(SideInfoMethod::ALL.to_vec()),
        residual in any::<bool>(),
        offset in any::<bool>(),
        m in 1usize..24, n in 1usize..24, seed in any::<u64>(),
    ) {
        let cfg = small_config(attention, heads, side, residual, offset);
        let model = OpenGlue::<f64>::from_state_dict(&random_state_dict(&cfg, seed), cfg.clone()).unwrap();
        let f0 = features(m, 16, seed ^ 1, 1.0);
        let f1 = features(n, 16, seed ^ 2, 1.0);
        let mut rng = SplitMix64(seed ^ 3);
        let mut p0: Vec<usize> = (0..m).collect();
        let mut p1: Vec<usize> = (0..n).collect();
        for i in (1..m).rev() { p0.swap(i, (rng.next_u64() % (i as u64 + 1)) as usize); }
        for i in (1..n).rev() { p1.swap(i, (rng.next_u64() % (i as u64 + 1)) as usize); }
        let base = model.log_assignment(&f0, &f1).unwrap();
        let perm = model.log_assignment(&permute(&f0, &p0), &permute(&f1, &p1)).unwrap();
        for (a, &i) in p0.iter().chain(std::iter::once(&m)).enumerate() {
            for (b, &j) in p1.iter().chain(std::iter::once(&n)).enumerate() {
                let (x, y) = (perm[(a, b)], base[(i, j)]);
                prop_assert!((x - y).abs() < 1e-9, "entry ({a},{b}) vs ({i},{j}): {x} vs {y}");
            }
        }
    }

    /// Large descriptors, responses and scales still give a finite log assignment in f32 and f64.
    #[test]
    fn outputs_are_finite_for_extreme_inputs(
        attention in attention_strategy(),
        magnitude in prop_oneof![Just(1e-6f64), Just(1.0), Just(30.0), Just(300.0)],
        m in 1usize..20, n in 1usize..20, seed in any::<u64>(),
    ) {
        let cfg = small_config(attention, 2, SideInfoMethod::ScaleRotation, true, false);
        let sd = random_state_dict(&cfg, seed);
        let f0 = features(m, 16, seed ^ 5, magnitude);
        let f1 = features(n, 16, seed ^ 6, magnitude);
        let la32 = OpenGlue::<f32>::from_state_dict(&sd, cfg.clone()).unwrap().log_assignment(&f0, &f1).unwrap();
        prop_assert!(la32.iter().all(|v| v.is_finite()), "f32 output not finite");
        let la64 = OpenGlue::<f64>::from_state_dict(&sd, cfg).unwrap().log_assignment(&f0, &f1).unwrap();
        prop_assert!(la64.iter().all(|v| v.is_finite()), "f64 output not finite");
    }
}

proptest! {
    /// Matches are mutual argmaxes, one-to-one, above the threshold, and consistent both ways; a
    /// brute-force search finds the same set.
    #[test]
    fn matches_are_mutual_and_above_threshold(m in 0usize..30, n in 0usize..30, seed in any::<u64>(), thr in 0.0f64..0.9) {
        let mut rng = SplitMix64(seed);
        let mut la = Array2::from_shape_fn((m + 1, n + 1), |_| rng.range(-8.0, -0.5));
        for i in 0..m.min(n) {
            if rng.uniform() < 0.6 {
                la[(i, (i * 7 + 3) % n)] = rng.range(-1.5, 0.0);
            }
        }
        let got = extract_matches(la.view(), thr);
        let row_arg = |i: usize| (0..n).fold(0, |b, j| if la[(i, j)] > la[(i, b)] { j } else { b });
        let col_arg = |j: usize| (0..m).fold(0, |b, i| if la[(i, j)] > la[(b, j)] { i } else { b });
        for i in 0..m {
            let j = row_arg(i);
            let mutual = n > 0 && col_arg(j) == i;
            let want = if mutual && la[(i, j)].exp() > thr { j as i64 } else { -1 };
            prop_assert_eq!(got.matches0[i], want);
            if want >= 0 {
                prop_assert_eq!(got.matches1[j], i as i64);
                prop_assert!((got.matching_scores0[i] - la[(i, j)].exp()).abs() < 1e-15);
            }
        }
        prop_assert_eq!(
            got.matches0.iter().filter(|&&j| j >= 0).count(),
            got.matches1.iter().filter(|&&i| i >= 0).count()
        );
    }
}

/// A model whose descriptor width differs from the features' is a clear error, not a panic.
#[test]
fn descriptor_width_mismatch_is_an_error() {
    let cfg = small_config(AttentionKind::Softmax, 2, SideInfoMethod::None, false, false);
    let model = OpenGlue::<f32>::from_state_dict(&random_state_dict(&cfg, 1), cfg).unwrap();
    let e = model.log_assignment(&features(5, 8, 1, 1.0), &features(5, 8, 2, 1.0)).unwrap_err();
    let msg = e.to_string();
    assert!(msg.contains("width 8") && msg.contains("D = 16"), "{msg}");
}
