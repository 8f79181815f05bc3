//! MAGSAC++ on synthetic scenes: accuracy, determinism, degenerate input.

mod common;

use openglue::core::SplitMix64;
use openglue::geometry::linalg::{self, Mat3};
use openglue::geometry::magsac::{self, MagsacConfig, ModelKind};
use openglue::geometry::solvers::Point;

use common::random_rotation as rotation;

struct Scene {
    r: Mat3,
    t: [f64; 3],
    k: Mat3,
    x0: Vec<Point>,
    x1: Vec<Point>,
    inlier: Vec<bool>,
}

fn scene(seed: u64, n: usize, outlier_ratio: f64, noise: f64) -> Scene {
    let mut rng = SplitMix64(seed);
    let r = rotation(&mut rng, 0.3);
    let t = [rng.range(0.6, 1.0), rng.range(-0.3, 0.3), rng.range(-0.2, 0.2)];
    let k = magsac::intrinsics(800.0, 800.0, 320.0, 240.0);
    let (mut x0, mut x1, mut inl) = (vec![], vec![], vec![]);
    while x0.len() < n {
        let p = [rng.range(-2.0, 2.0), rng.range(-1.5, 1.5), rng.range(4.0, 10.0)];
        let q = linalg::mul_vec(&r, &p);
        let q = [q[0] + t[0], q[1] + t[1], q[2] + t[2]];
        if q[2] < 1.0 {
            continue;
        }
        let a =
            [800.0 * p[0] / p[2] + 320.0 + noise * rng.normal(), 800.0 * p[1] / p[2] + 240.0 + noise * rng.normal()];
        let mut b =
            [800.0 * q[0] / q[2] + 320.0 + noise * rng.normal(), 800.0 * q[1] / q[2] + 240.0 + noise * rng.normal()];
        let out = rng.uniform() < outlier_ratio;
        if out {
            b = [rng.range(0.0, 640.0), rng.range(0.0, 480.0)];
        }
        x0.push(a);
        x1.push(b);
        inl.push(!out);
    }
    Scene { r, t, k, x0, x1, inlier: inl }
}

fn angle_deg(r: &Mat3, s: &Mat3) -> f64 {
    let d = linalg::mul(&linalg::transpose(r), s);
    (((d[0][0] + d[1][1] + d[2][2]) - 1.0) / 2.0).clamp(-1.0, 1.0).acos().to_degrees()
}

/// The values of the incomplete gamma functions behind the loss are unit tests of
/// `geometry::magsac` (the functions are internal).
#[test]
fn loss_is_continuous_and_increasing() {
    // loss is continuous at τ and increasing
    let l = magsac::MagsacLoss::new(2.0);
    assert!((l.loss(2.0) - l.loss(2.0 + 1e-9)).abs() < 1e-6);
    assert!(l.loss(0.5) < l.loss(1.0) && l.loss(1.0) < l.loss(1.9));
    assert!(l.weight(0.1) > l.weight(1.0) && l.weight(2.5) == 0.0);
}

#[test]
fn essential_with_outliers() {
    for (seed, ratio) in [(1u64, 0.1), (2, 0.4), (3, 0.6)] {
        let s = scene(seed, 300, ratio, 0.5);
        let cfg = MagsacConfig { seed: 7, threshold: 2.0, ..Default::default() };
        let est = magsac::estimate(ModelKind::Essential, &s.x0, &s.x1, Some((&s.k, &s.k)), &cfg).unwrap().unwrap();
        let (r, t, _) = est.pose.unwrap();
        let tn = linalg::dot(&s.t, &s.t).sqrt();
        let tc = (linalg::dot(&t, &s.t) / tn).clamp(-1.0, 1.0).acos().to_degrees();
        assert!(angle_deg(&r, &s.r) < 1.0, "rotation error {}", angle_deg(&r, &s.r));
        assert!(tc < 5.0, "translation error {tc}");
        let correct = est.inliers.iter().zip(&s.inlier).filter(|(a, b)| **a && **b).count();
        assert!(correct as f64 > 0.9 * s.inlier.iter().filter(|v| **v).count() as f64);
        // deterministic
        let again = magsac::estimate(ModelKind::Essential, &s.x0, &s.x1, Some((&s.k, &s.k)), &cfg).unwrap().unwrap();
        assert_eq!(again.model, est.model);
        assert_eq!(again.inliers, est.inliers);
        // PROSAC with the true labels as confidences
        let conf: Vec<f64> =
            s.inlier.iter().enumerate().map(|(i, v)| if *v { 1.0 } else { 0.0 } + i as f64 * 1e-6).collect();
        let pcfg = MagsacConfig { prosac_confidence: Some(conf), ..cfg.clone() };
        let p = magsac::estimate(ModelKind::Essential, &s.x0, &s.x1, Some((&s.k, &s.k)), &pcfg).unwrap().unwrap();
        assert!(angle_deg(&p.pose.unwrap().0, &s.r) < 1.0);
    }
}

#[test]
fn fundamental_and_homography() {
    let s = scene(11, 300, 0.3, 0.5);
    let cfg = MagsacConfig { seed: 3, threshold: 2.0, ..Default::default() };
    let est = magsac::estimate(ModelKind::Fundamental, &s.x0, &s.x1, None, &cfg).unwrap().unwrap();
    let inl_true = s.inlier.iter().filter(|v| **v).count();
    let correct = est.inliers.iter().zip(&s.inlier).filter(|(a, b)| **a && **b).count();
    assert!(correct as f64 > 0.9 * inl_true as f64, "{correct} of {inl_true}");
    // Homography: a plane seen by two cameras.
    let mut rng = SplitMix64(5);
    let h: Mat3 = [[1.1, 0.05, 20.0], [-0.03, 0.95, -10.0], [1e-4, -5e-5, 1.0]];
    let mut x0 = vec![];
    let mut x1 = vec![];
    let mut lab = vec![];
    for i in 0..200 {
        let a = [rng.range(0.0, 640.0), rng.range(0.0, 480.0)];
        let v = linalg::mul_vec(&h, &[a[0], a[1], 1.0]);
        let mut b = [v[0] / v[2] + 0.5 * rng.normal(), v[1] / v[2] + 0.5 * rng.normal()];
        if i % 3 == 0 {
            b = [rng.range(0.0, 640.0), rng.range(0.0, 480.0)];
        }
        x0.push(a);
        x1.push(b);
        lab.push(i % 3 != 0);
    }
    let est = magsac::estimate(ModelKind::Homography, &x0, &x1, None, &cfg).unwrap().unwrap();
    let correct = est.inliers.iter().zip(&lab).filter(|(a, b)| **a && **b).count();
    assert!(correct > 120, "{correct}");
    for i in 0..200 {
        if lab[i] {
            let v = linalg::mul_vec(&h, &[x0[i][0], x0[i][1], 1.0]);
            assert!(magsac::transfer(&est.model, &x0[i], &[v[0] / v[2], v[1] / v[2]]) < 1.0);
        }
    }
}

#[test]
fn degenerate_inputs() {
    let k = magsac::intrinsics(800.0, 800.0, 320.0, 240.0);
    let cfg = MagsacConfig::default();
    let s = scene(4, 50, 0.0, 0.0);
    // missing K
    assert!(magsac::estimate(ModelKind::Essential, &s.x0, &s.x1, None, &cfg).is_err());
    // too few
    assert!(magsac::estimate(ModelKind::Essential, &s.x0[..4], &s.x1[..4], Some((&k, &k)), &cfg).is_err());
    assert!(magsac::estimate(ModelKind::Fundamental, &s.x0[..6], &s.x1[..6], None, &cfg).is_err());
    // NaN / inf
    let mut bad = s.x0.clone();
    bad[7][1] = f64::NAN;
    assert!(magsac::estimate(ModelKind::Fundamental, &bad, &s.x1, None, &cfg).is_err());
    bad[7][1] = f64::INFINITY;
    assert!(magsac::estimate(ModelKind::Homography, &bad, &s.x1, None, &cfg).is_err());
    // mismatched lengths, bad config
    assert!(magsac::estimate(ModelKind::Homography, &s.x0, &s.x1[..10], None, &cfg).is_err());
    let c2 = MagsacConfig { threshold: -1.0, ..Default::default() };
    assert!(magsac::estimate(ModelKind::Homography, &s.x0, &s.x1, None, &c2).is_err());
    let c3 = MagsacConfig { confidence: 1.0, ..Default::default() };
    assert!(magsac::estimate(ModelKind::Homography, &s.x0, &s.x1, None, &c3).is_err());
    // duplicates: all points identical → no model
    let dup: Vec<Point> = vec![[100.0, 100.0]; 30];
    for kind in [ModelKind::Essential, ModelKind::Fundamental, ModelKind::Homography] {
        assert!(magsac::estimate(kind, &dup, &dup, Some((&k, &k)), &cfg).unwrap().is_none(), "{kind:?}");
    }
    // collinear points: no homography
    let line: Vec<Point> = (0..30).map(|i| [10.0 * i as f64, 5.0 * i as f64 + 3.0]).collect();
    let line1: Vec<Point> = (0..30).map(|i| [7.0 * i as f64 + 1.0, 2.0 * i as f64]).collect();
    assert!(magsac::estimate(ModelKind::Homography, &line, &line1, None, &cfg).unwrap().is_none());
    // all outliers: independent random points → no model
    let mut rng = SplitMix64(9);
    let ra: Vec<Point> = (0..100).map(|_| [rng.range(0.0, 640.0), rng.range(0.0, 480.0)]).collect();
    let rb: Vec<Point> = (0..100).map(|_| [rng.range(0.0, 640.0), rng.range(0.0, 480.0)]).collect();
    let c1 = MagsacConfig { threshold: 1.0, ..Default::default() };
    assert!(magsac::estimate(ModelKind::Homography, &ra, &rb, None, &c1).unwrap().is_none());
}

#[test]
fn loss_table_matches_exact_loss() {
    for tau in [0.5, 2.0, 7.0] {
        let l = magsac::MagsacLoss::new(tau);
        for i in 0..=1000 {
            let r = tau * 1.2 * i as f64 / 1000.0;
            let (a, b) = (l.loss(r), l.loss_fast(r));
            assert!((a - b).abs() <= 1e-6 * l.loss(tau), "τ {tau} r {r}: {a} vs {b}");
        }
    }
}

#[test]
fn samplers_are_valid_and_reproducible() {
    use openglue::geometry::sampler::Sampler;
    let conf: Vec<f64> = (0..50).map(|i| ((i * 37) % 50) as f64).collect();
    let mut p = Sampler::prosac(&conf, 5, 1);
    let mut q = Sampler::prosac(&conf, 5, 1);
    let mut u = Sampler::uniform(50, 1);
    let (mut a, mut b, mut c) = (vec![], vec![], vec![]);
    // The first PROSAC sample is the 5 most confident correspondences.
    p.sample(5, &mut a);
    q.sample(5, &mut b);
    let mut top: Vec<usize> = a.clone();
    top.sort();
    let mut want: Vec<usize> = (0..50).filter(|&i| conf[i] >= 45.0).collect();
    want.sort();
    assert_eq!(top, want);
    let mut max_rank = 0;
    for it in 0..3000 {
        p.sample(5, &mut a);
        q.sample(5, &mut b);
        u.sample(5, &mut c);
        assert_eq!(a, b);
        for s in [&a, &c] {
            let mut t = s.clone();
            t.sort();
            t.dedup();
            assert_eq!(t.len(), 5, "iteration {it}: {s:?}");
            assert!(t.iter().all(|&i| i < 50));
        }
        max_rank = max_rank.max(a.iter().map(|&i| 49 - conf[i] as usize).max().unwrap());
    }
    // PROSAC's pool grows as T_n ≈ T_N C(n, m) / C(N, m) (T_N = 200 000): about 22 points after
    // 3000 samples, all of them after T_N samples.
    assert!((15..40).contains(&max_rank), "{max_rank}");
    for _ in 0..200_000 {
        p.sample(5, &mut a);
        max_rank = max_rank.max(a.iter().map(|&i| 49 - conf[i] as usize).max().unwrap());
    }
    assert_eq!(max_rank, 49);
}

/// The manifold refinement never increases its cost, from perturbed starting poses, with any
/// subset of the correspondences.
#[test]
fn refinement_never_increases_cost() {
    use openglue::geometry::magsac::refine;
    use openglue::geometry::pose;
    for seed in 0..40u64 {
        let s = scene(100 + seed, 120, 0.3, 1.0);
        let ki = linalg::inverse(&s.k).unwrap();
        let mut rng = SplitMix64(seed);
        let dr = pose::rotation_exp(&[0.02 * rng.normal(), 0.02 * rng.normal(), 0.02 * rng.normal()]);
        let r0 = linalg::mul(&s.r, &dr);
        let t0 = [s.t[0] + 0.05 * rng.normal(), s.t[1] + 0.05 * rng.normal(), s.t[2] + 0.05 * rng.normal()];
        let idx: Vec<usize> = (0..s.x0.len()).filter(|i| seed % 2 == 0 || i % 3 != 0).collect();
        for loss in [magsac::MagsacLoss::new(2.0), magsac::MagsacLoss::polishing(2.0)] {
            let (r, t, st) = refine::refine_essential(&s.x0, &s.x1, &idx, &ki, &ki, &loss, &r0, &t0, 30);
            assert!(st.final_cost <= st.initial_cost, "seed {seed}: {} > {}", st.final_cost, st.initial_cost);
            assert!((linalg::dot(&t, &t) - 1.0).abs() < 1e-12);
            assert!((linalg::det(&r) - 1.0).abs() < 1e-9);
            if st.iterations > 0 {
                assert!(st.final_cost < st.initial_cost);
            }
        }
    }
}

/// A fixed seed gives bit-identical estimates across runs and inside thread pools of 1 and 2
/// threads (the estimator is sequential; this guards against hidden global state).
#[test]
fn fixed_seed_is_reproducible_across_runs_and_threads() {
    let s = scene(77, 200, 0.4, 0.8);
    let cfg = MagsacConfig { threshold: 2.0, seed: 11, min_iterations: 200, ..Default::default() };
    let run = || {
        let e = magsac::estimate(ModelKind::Essential, &s.x0, &s.x1, Some((&s.k, &s.k)), &cfg).unwrap().unwrap();
        (e.model, e.pose.unwrap(), e.iterations, e.inliers)
    };
    let first = run();
    assert_eq!(first, run());
    for threads in [1, 2] {
        let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
        let outs: Vec<_> = pool.install(|| {
            use rayon::prelude::*;
            (0..4).into_par_iter().map(|_| run()).collect()
        });
        assert!(outs.iter().all(|o| *o == first), "{threads} threads");
    }
}

/// Degenerate essential input never panics: zero motion, coincident points, points on a line,
/// huge and tiny coordinates give an error or "no model" (or a model, for zero motion), and every
/// minimal sample of them is handled by the allocation-free solver.
#[test]
fn essential_degenerate_input_never_panics() {
    let k = magsac::intrinsics(800.0, 800.0, 320.0, 240.0);
    let cfg = MagsacConfig { threshold: 2.0, max_iterations: 300, ..Default::default() };
    let mut rng = SplitMix64(3);
    let a: Vec<Point> = (0..60).map(|_| [rng.range(0.0, 640.0), rng.range(0.0, 480.0)]).collect();
    let line: Vec<Point> = (0..60).map(|i| [3.0 * i as f64, 2.0 * i as f64 + 1.0]).collect();
    let huge: Vec<Point> = a.iter().map(|p| [p[0] * 1e150, p[1] * 1e150]).collect();
    let tiny: Vec<Point> = a.iter().map(|p| [p[0] * 1e-150, p[1] * 1e-150]).collect();
    for (x0, x1) in [(&a, &a), (&line, &line), (&line, &a), (&huge, &a), (&tiny, &tiny)] {
        let _ = magsac::estimate(ModelKind::Essential, x0, x1, Some((&k, &k)), &cfg);
    }
    let z = [[0.0; 2]; 5];
    let mut out = [[[0.0; 3]; 3]; 10];
    assert_eq!(openglue::geometry::fivept::essential_5pt_minimal(&z, &z, true, &mut out), 0);
    let nan = [[f64::NAN, 0.0]; 5];
    assert_eq!(openglue::geometry::fivept::essential_5pt_minimal(&nan, &z, true, &mut out), 0);
}

/// A near-planar scene like the geometry benchmark's: points on a fronto-parallel plane at depth
/// 4–8 with ±1% depth jitter, rotation ≤ 15°, baseline 2–30% of the depth, f ∈ [300, 1500],
/// 300 correspondences with noise 0.3–1.5 px and 10–70% uniform outliers in image 1. `None` when the
/// drawn pose leaves too few plane points visible in image 1.
fn near_planar_scene(seed: u64) -> Option<Scene> {
    let mut rng = SplitMix64(seed);
    let f = rng.range(300.0, 1500.0);
    let k = magsac::intrinsics(f, f, 320.0, 240.0);
    let r = rotation(&mut rng, 15f64.to_radians());
    let depth = rng.range(4.0, 8.0);
    let dir = [rng.normal(), rng.normal(), rng.normal()];
    let s = depth * rng.range(0.02, 0.3) / linalg::dot(&dir, &dir).sqrt();
    let t = dir.map(|v| v * s);
    let (noise, outliers) = (rng.range(0.3, 1.5), rng.range(0.1, 0.7));
    let (mut x0, mut x1, mut inlier) = (vec![], vec![], vec![]);
    let mut attempts = 0;
    while x0.len() < 300 {
        attempts += 1;
        if attempts > 100_000 {
            return None;
        }
        let (u, v) = (rng.range(0.0, 640.0), rng.range(0.0, 480.0));
        let z = depth * (1.0 + rng.range(-0.01, 0.01));
        let p = [(u - 320.0) / f * z, (v - 240.0) / f * z, z];
        let q = linalg::mul_vec(&r, &p);
        let q = [q[0] + t[0], q[1] + t[1], q[2] + t[2]];
        let b = [f * q[0] / q[2] + 320.0, f * q[1] / q[2] + 240.0];
        if q[2] <= 0.1 || !(0.0..640.0).contains(&b[0]) || !(0.0..480.0).contains(&b[1]) {
            continue;
        }
        let out = rng.uniform() < outliers;
        x0.push([u + noise * rng.normal(), v + noise * rng.normal()]);
        x1.push(if out {
            [rng.range(0.0, 640.0), rng.range(0.0, 480.0)]
        } else {
            [b[0] + noise * rng.normal(), b[1] + noise * rng.normal()]
        });
        inlier.push(!out);
    }
    Some(Scene { r, t, k, x0, x1, inlier })
}

/// Near-planar scenes, where the epipolar fit is ill-conditioned and the RANSAC loop alone often
/// ends near the plane's twin pose: with the plane-induced hypotheses (polished twins competing under
/// the polishing loss with correspondences behind a camera counted as outliers, non-physical twins
/// excluded by the plane's visibility) at least 100 of the 158 generated scenes (2 of 160 seeds draw
/// a pose that leaves the plane out of view) get a pose error below 5°: 105 at the time of writing,
/// 90 without the cheirality in the loss, 70 without either, 69 with the unpolished twins and a 2%
/// margin that came before (which, on the first 40 scenes, got 17 where the estimator without plane
/// hypotheses got 14).
#[test]
fn essential_near_planar_scenes() {
    let (mut good, mut count) = (0, 0);
    for seed in 0..160u64 {
        let Some(s) = near_planar_scene(seed * 7919 + 3) else { continue };
        count += 1;
        let cfg = MagsacConfig { seed, threshold: 2.0, min_iterations: 500, ..Default::default() };
        let est = magsac::estimate(ModelKind::Essential, &s.x0, &s.x1, Some((&s.k, &s.k)), &cfg).unwrap();
        let err = est
            .and_then(|e| e.pose)
            .map_or(f64::INFINITY, |(r, t, _)| openglue::geometry::metrics::pose_error_deg(&s.r, &s.t, &r, &t));
        println!("seed {seed}: pose error {err:.2}°");
        good += usize::from(err < 5.0);
    }
    println!("{good} of {count} below 5°");
    assert_eq!(count, 158);
    assert!(good >= 100, "{good} of {count} scenes below 5°");
}
