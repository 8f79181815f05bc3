//! Minimal and non-minimal solvers on exact synthetic data (proptest).

mod common;

use openglue::core::SplitMix64;
use openglue::geometry::linalg::{self, Mat3};
use openglue::geometry::pose;
use openglue::geometry::solvers::{self, Point};
use proptest::prelude::*;

use common::random_rotation as rotation;

/// A random two-view scene: (R, t) and `n` calibrated correspondences in front of both cameras.
fn scene(seed: u64, n: usize) -> (Mat3, [f64; 3], Vec<Point>, Vec<Point>) {
    let mut rng = SplitMix64(seed);
    let r = rotation(&mut rng, 0.5);
    let t = [rng.range(-1.0, 1.0), rng.range(-0.5, 0.5), rng.range(-0.3, 0.3)];
    let (mut a, mut b) = (vec![], vec![]);
    while a.len() < n {
        let x0 = [rng.range(-1.5, 1.5), rng.range(-1.5, 1.5), rng.range(3.0, 8.0)];
        let x1 = linalg::mul_vec(&r, &x0);
        let x1 = [x1[0] + t[0], x1[1] + t[1], x1[2] + t[2]];
        if x1[2] < 0.5 {
            continue;
        }
        a.push([x0[0] / x0[2], x0[1] / x0[2]]);
        b.push([x1[0] / x1[2], x1[1] / x1[2]]);
    }
    (r, t, a, b)
}

fn to_pixels(p: &[Point], k: &Mat3) -> Vec<Point> {
    p.iter().map(|q| [k[0][0] * q[0] + k[0][2], k[1][1] * q[1] + k[1][2]]).collect()
}

fn dist_projective(a: &Mat3, b: &Mat3) -> f64 {
    let a = linalg::normalize_projective(a).unwrap();
    let b = linalg::normalize_projective(b).unwrap();
    let d: f64 = a.iter().flatten().zip(b.iter().flatten()).map(|(x, y)| (x - y).powi(2)).sum();
    let s: f64 = a.iter().flatten().zip(b.iter().flatten()).map(|(x, y)| (x + y).powi(2)).sum();
    d.min(s).sqrt()
}

/// A random homography near the identity (±0.3 per entry, a mild projective part, ±50 px shift).
fn random_homography(rng: &mut SplitMix64) -> Mat3 {
    let mut h = [[0.0; 3]; 3];
    for (i, row) in h.iter_mut().enumerate() {
        for (j, v) in row.iter_mut().enumerate() {
            *v = if i == j { 1.0 } else { 0.0 } + rng.range(-0.3, 0.3);
        }
    }
    h[2][0] *= 1e-3;
    h[2][1] *= 1e-3;
    h[0][2] = rng.range(-50.0, 50.0);
    h[1][2] = rng.range(-50.0, 50.0);
    h
}

/// A camera pair and a plane: rotation up to 0.5 rad, unit normal `(a, b, 1)/‖·‖` with
/// `|a|, |b| ≤ tilt`, distance `d ∈ [2, 8]`, translation uniform in `±t_half` per axis.
fn random_plane_pose(rng: &mut SplitMix64, tilt: f64, t_half: [f64; 3]) -> (Mat3, [f64; 3], f64, [f64; 3]) {
    let r = rotation(rng, 0.5);
    let n = [rng.range(-tilt, tilt), rng.range(-tilt, tilt), 1.0];
    let nn = linalg::dot(&n, &n).sqrt();
    let n = n.map(|v| v / nn);
    let d = rng.range(2.0, 8.0);
    let t = t_half.map(|h| rng.range(-h, h));
    (r, n, d, t)
}

/// Distance of the solution nearest to `truth` ([`dist_projective`]; infinite for none, NaN-safe:
/// a NaN distance never counts as near).
fn nearest(sols: &[Mat3], truth: &Mat3) -> f64 {
    sols.iter().map(|e| dist_projective(e, truth)).filter(|d| !d.is_nan()).fold(f64::INFINITY, f64::min)
}

fn algebraic(f: &Mat3, a: &Point, b: &Point) -> f64 {
    let v = linalg::mul_vec(f, &[a[0], a[1], 1.0]);
    (b[0] * v[0] + b[1] * v[1] + v[2]) / linalg::norm(f)
}

fn kmat(f: f64, cx: f64, cy: f64) -> Mat3 {
    [[f, 0.0, cx], [0.0, f * 1.05, cy], [0.0, 0.0, 1.0]]
}

fn f_from(e: &Mat3, k0: &Mat3, k1: &Mat3) -> Mat3 {
    let k0i = linalg::inverse(k0).unwrap();
    let k1i = linalg::inverse(k1).unwrap();
    linalg::mul(&linalg::mul(&linalg::transpose(&k1i), e), &k0i)
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 256, ..ProptestConfig::default() })]

    #[test]
    fn seven_point_recovers_f(seed in any::<u64>()) {
        let (r, t, a, b) = scene(seed, 7);
        let (k0, k1) = (kmat(700.0, 320.0, 240.0), kmat(900.0, 500.0, 380.0));
        let f_true = f_from(&pose::essential_from_rt(&r, &t), &k0, &k1);
        let (pa, pb) = (to_pixels(&a, &k0), to_pixels(&b, &k1));
        let sols = solvers::fundamental_7pt(&pa, &pb).unwrap();
        prop_assert!(!sols.is_empty() && sols.len() <= 3);
        let best = nearest(&sols, &f_true);
        prop_assert!(best < 1e-7, "best {best}");
        for f in &sols {
            prop_assert!(linalg::det(f).abs() < 1e-9);
        }
    }

    #[test]
    fn eight_point_recovers_f_and_is_scale_invariant(seed in any::<u64>(), s in 0.1f64..10.0, n in 8usize..40) {
        let (r, t, a, b) = scene(seed, n);
        let (k0, k1) = (kmat(700.0, 320.0, 240.0), kmat(900.0, 500.0, 380.0));
        let f_true = f_from(&pose::essential_from_rt(&r, &t), &k0, &k1);
        let (pa, pb) = (to_pixels(&a, &k0), to_pixels(&b, &k1));
        let f = solvers::fundamental_8pt(&pa, &pb, None).unwrap();
        prop_assert_eq!(f.len(), 1);
        prop_assert!(dist_projective(&f[0], &f_true) < 1e-9);
        for i in 0..n {
            prop_assert!(algebraic(&f[0], &pa[i], &pb[i]).abs() < 1e-9);
        }
        // Rescaling pixels x' = s x transforms F as S⁻ᵀ F S⁻¹ (S = diag(s, s, 1)).
        let sa: Vec<Point> = pa.iter().map(|p| [s * p[0], s * p[1]]).collect();
        let sb: Vec<Point> = pb.iter().map(|p| [s * p[0], s * p[1]]).collect();
        let fs = solvers::fundamental_8pt(&sa, &sb, None).unwrap();
        let si = [[1.0 / s, 0.0, 0.0], [0.0, 1.0 / s, 0.0], [0.0, 0.0, 1.0]];
        let expect = linalg::mul(&linalg::mul(&si, &f[0]), &si);
        prop_assert!(dist_projective(&fs[0], &expect) < 1e-9);
        // Weighted: zero weights exclude points (here: outliers get weight 0).
        let mut wb = pb.clone();
        let mut w = vec![1.0; n];
        wb[0] = [wb[0][0] + 50.0, wb[0][1] - 30.0];
        w[0] = 0.0;
        if n > 8 {
            let fw = solvers::fundamental_8pt(&pa, &wb, Some(&w)).unwrap();
            prop_assert!(dist_projective(&fw[0], &f_true) < 1e-9);
        }
    }

    #[test]
    fn homography_recovers_h_and_is_scale_invariant(seed in any::<u64>(), s in 0.1f64..10.0, n in 4usize..30) {
        let mut rng = SplitMix64(seed);
        let h = random_homography(&mut rng);
        let a: Vec<Point> = (0..n).map(|_| [rng.range(0.0, 640.0), rng.range(0.0, 480.0)]).collect();
        let b: Vec<Point> = a.iter().map(|p| { let v = linalg::mul_vec(&h, &[p[0], p[1], 1.0]); [v[0] / v[2], v[1] / v[2]] }).collect();
        let est = solvers::homography_dlt(&a, &b, None).unwrap();
        prop_assert_eq!(est.len(), 1);
        prop_assert!(dist_projective(&est[0], &h) < 1e-9);
        for i in 0..n {
            let v = linalg::mul_vec(&est[0], &[a[i][0], a[i][1], 1.0]);
            prop_assert!((v[0] / v[2] - b[i][0]).hypot(v[1] / v[2] - b[i][1]) < 1e-9 * 640.0);
        }
        let sa: Vec<Point> = a.iter().map(|p| [s * p[0], s * p[1]]).collect();
        let sb: Vec<Point> = b.iter().map(|p| [s * p[0], s * p[1]]).collect();
        let hs = solvers::homography_dlt(&sa, &sb, None).unwrap();
        let sm = [[s, 0.0, 0.0], [0.0, s, 0.0], [0.0, 0.0, 1.0]];
        let smi = [[1.0 / s, 0.0, 0.0], [0.0, 1.0 / s, 0.0], [0.0, 0.0, 1.0]];
        prop_assert!(dist_projective(&hs[0], &linalg::mul(&linalg::mul(&sm, &est[0]), &smi)) < 1e-9);
    }

    /// The normal-equation DLT (used by MAGSAC++'s weighted polishing) solves the same weighted
    /// least-squares problem as the SVD DLT: on noisy, weighted, well-spread points the two agree
    /// to 1e-8 (projective distance), and on exact data it reproduces the true H to 1e-9.
    #[test]
    fn homography_normal_equations_match_svd_dlt(seed in any::<u64>(), n in 8usize..200, noise in 0.0f64..2.0) {
        let mut rng = SplitMix64(seed);
        let h = random_homography(&mut rng);
        let map = |p: &Point| { let v = linalg::mul_vec(&h, &[p[0], p[1], 1.0]); [v[0] / v[2], v[1] / v[2]] };
        let a: Vec<Point> = (0..n).map(|_| [rng.range(0.0, 640.0), rng.range(0.0, 480.0)]).collect();
        let exact: Vec<Point> = a.iter().map(map).collect();
        let est = solvers::homography_dlt_normal(&a, &exact, None).unwrap();
        prop_assert_eq!(est.len(), 1);
        prop_assert!(dist_projective(&est[0], &h) < 1e-9, "exact: {}", dist_projective(&est[0], &h));
        let noisy: Vec<Point> = exact.iter().map(|p| [p[0] + noise * rng.range(-1.0, 1.0), p[1] + noise * rng.range(-1.0, 1.0)]).collect();
        let w: Vec<f64> = (0..n).map(|i| if i % 7 == 3 { 0.0 } else { rng.range(0.05, 1.0) }).collect();
        let svd = solvers::homography_dlt(&a, &noisy, Some(&w)).unwrap();
        let normal = solvers::homography_dlt_normal(&a, &noisy, Some(&w)).unwrap();
        prop_assert!(dist_projective(&svd[0], &normal[0]) < 1e-8, "noisy: {}", dist_projective(&svd[0], &normal[0]));
    }

    /// The closed-form 4-point homography reproduces the true H from exact data: the matrix to
    /// 1e-9 (projective distance), the transfer residual of 20 other points below 1e-9 (relative to
    /// the image size), and agrees with the SVD-based DLT.
    #[test]
    fn homography_4pt_reproduces_true_h(seed in any::<u64>()) {
        let mut rng = SplitMix64(seed);
        let h = random_homography(&mut rng);
        let map = |p: &Point| { let v = linalg::mul_vec(&h, &[p[0], p[1], 1.0]); [v[0] / v[2], v[1] / v[2]] };
        let a: [Point; 4] = std::array::from_fn(|_| [rng.range(0.0, 640.0), rng.range(0.0, 480.0)]);
        let b: [Point; 4] = std::array::from_fn(|i| map(&a[i]));
        // Skip nearly collinear samples (the DLT's conditioning is then the limit, not the solver's).
        let area = |p: &Point, q: &Point, r: &Point| ((q[0] - p[0]) * (r[1] - p[1]) - (q[1] - p[1]) * (r[0] - p[0])).abs();
        let min_area = [(0, 1, 2), (0, 1, 3), (0, 2, 3), (1, 2, 3)].iter().map(|&(i, j, k)| area(&a[i], &a[j], &a[k])).fold(f64::INFINITY, f64::min);
        prop_assume!(min_area > 2000.0);
        let est = solvers::homography_4pt(&a, &b).expect("a model");
        prop_assert!(dist_projective(&est, &h) < 1e-9, "distance {}", dist_projective(&est, &h));
        for _ in 0..20 {
            let p = [rng.range(0.0, 640.0), rng.range(0.0, 480.0)];
            let (q, v) = (map(&p), linalg::mul_vec(&est, &[p[0], p[1], 1.0]));
            prop_assert!((v[0] / v[2] - q[0]).hypot(v[1] / v[2] - q[1]) < 1e-9 * 640.0);
        }
        let dlt = solvers::homography_dlt(&a, &b, None).unwrap();
        prop_assert!(dist_projective(&est, &dlt[0]) < 1e-9);
    }

    /// The homography decomposition recovers the true `(R, t / d, n)` of a plane-induced
    /// `H = R + t nᵀ / d` given at any scale and sign (one of its four solutions, < 1e-9), and
    /// every solution reproduces the normalised H.
    #[test]
    fn homography_decomposition_recovers_plane_pose(seed in any::<u64>(), s in 0.1f64..10.0, neg in any::<bool>()) {
        let (r, n, d, t) = random_plane_pose(&mut SplitMix64(seed), 0.5, [1.0, 0.5, 0.3]);
        let td = t.map(|v| v / d);
        prop_assume!(linalg::dot(&td, &td).sqrt() > 0.02);
        let h: Mat3 = std::array::from_fn(|i| std::array::from_fn(|j| r[i][j] + td[i] * n[j]));
        // Both camera centres on the same side of the plane (det H > 0), as the decomposition assumes.
        prop_assume!(linalg::det(&h) > 0.0);
        let hs = linalg::scale(&h, if neg { -s } else { s });
        let sols = pose::decompose_homography(&hs).expect("a decomposition");
        let diff = |a: &[f64], b: &[f64]| a.iter().zip(b).map(|(x, y)| (x - y).powi(2)).sum::<f64>().sqrt();
        let err = sols.iter().map(|(rr, tt, nc)| {
            diff(rr.as_flattened(), r.as_flattened()).max(diff(tt, &td)).max(diff(nc, &n))
        }).fold(f64::INFINITY, f64::min);
        prop_assert!(err < 1e-9, "best solution off by {err}");
        for (rr, tt, nc) in &sols {
            let hr: Mat3 = std::array::from_fn(|i| std::array::from_fn(|j| rr[i][j] + tt[i] * nc[j]));
            prop_assert!(diff(hr.as_flattened(), h.as_flattened()) < 1e-9);
            prop_assert!((linalg::det(rr) - 1.0).abs() < 1e-9 && (linalg::dot(nc, nc) - 1.0).abs() < 1e-9);
        }
    }

    /// The plane-visibility test against cheirality by triangulation: on exact points of a tilted
    /// plane in front of both cameras, the true decomposition sees the whole plane
    /// ([`pose::plane_front_fraction`] = 1), and for every decomposition, a fraction of 1 holds
    /// exactly when one of its essential matrix's poses triangulates every point in front of both
    /// cameras ([`pose::cheiral_pose_all`]) — the twin of a plane whose horizon crosses the points is
    /// no pose.
    #[test]
    fn plane_visibility_is_cheirality(seed in any::<u64>()) {
        let mut rng = SplitMix64(seed);
        let (r, n, d, t) = random_plane_pose(&mut rng, 0.8, [1.0, 1.0, 1.0]);
        let (mut x0, mut x1) = (vec![], vec![]);
        for _ in 0..10_000 {
            if x0.len() == 40 {
                break;
            }
            let x = [rng.range(-0.6, 0.6), rng.range(-0.45, 0.45)];
            let nx = n[0] * x[0] + n[1] * x[1] + n[2];
            if nx < 0.05 {
                continue;
            }
            let z = d / nx;
            let p = [x[0] * z, x[1] * z, z];
            let q = linalg::mul_vec(&r, &p);
            let q = [q[0] + t[0], q[1] + t[1], q[2] + t[2]];
            if q[2] < 0.05 * z {
                continue;
            }
            x0.push(x);
            x1.push([q[0] / q[2], q[1] / q[2]]);
        }
        prop_assume!(x0.len() == 40);
        let h: Mat3 = std::array::from_fn(|i| std::array::from_fn(|j| r[i][j] + t[i] / d * n[j]));
        prop_assume!(linalg::det(&h) > 0.0 && linalg::dot(&t, &t).sqrt() / d > 0.02);
        let sols = pose::decompose_homography(&h).expect("a decomposition");
        let diff = |a: &[f64], b: &[f64]| a.iter().zip(b).map(|(x, y)| (x - y).powi(2)).sum::<f64>().sqrt();
        let truth = sols.iter().find(|(rr, _, nc)| diff(rr.as_flattened(), r.as_flattened()) < 1e-8 && diff(nc, &n) < 1e-8);
        prop_assert!(truth.is_some(), "the true decomposition is among the four");
        prop_assert_eq!(pose::plane_front_fraction(&truth.unwrap().2, &x0), 1.0);
        for (rr, tt, nc) in &sols {
            // Points within 1e-6 of the horizon triangulate at depths ~1e6: their sign is rounding.
            prop_assume!(x0.iter().all(|x| (nc[0] * x[0] + nc[1] * x[1] + nc[2]).abs() > 1e-6));
            // Farther from the horizon than that, a point can still be too far for the baseline:
            // rays that `triangulate_depths` calls parallel (sin² of their angle below 1e-12) have
            // no depth sign, so no pose passes cheirality on them (seed 16173702273926445287: a
            // point 9e-6 from a twin plane's horizon, depth 1e5 against a baseline of 0.17).
            prop_assume!(x0.iter().zip(&x1).all(|(a, b)| pose::triangulate_depths(rr, tt, a, b).is_some()));
            let visible = pose::plane_front_fraction(nc, &x0) == 1.0;
            let cheiral = pose::cheiral_pose_all(&pose::essential_from_rt(rr, tt), &x0, &x1).is_some();
            prop_assert_eq!(visible, cheiral, "n = {:?}, fraction {}", nc, pose::plane_front_fraction(nc, &x0));
        }
    }

    #[test]
    fn essential_linear_and_pose(seed in any::<u64>(), n in 8usize..50) {
        let (r, t, a, b) = scene(seed, n);
        let e_true = pose::essential_from_rt(&r, &t);
        let e = solvers::essential_linear(&a, &b, None).unwrap();
        prop_assert!(dist_projective(&e[0], &e_true) < 1e-9);
        let (rr, tt, nf) = pose::recover_pose(&e[0], &a, &b, None).unwrap();
        prop_assert_eq!(nf, n);
        let tn = linalg::dot(&t, &t).sqrt();
        for i in 0..3 {
            prop_assert!((tt[i] - t[i] / tn).abs() < 1e-9);
            for j in 0..3 { prop_assert!((rr[i][j] - r[i][j]).abs() < 1e-9); }
        }
    }
}

// The 5-point tests use a fixed proptest seed: a few random samples in 10⁵ are ill-conditioned
// enough to miss the true E (see `five_point_recovery_rate` in `geometry::solvers`), which must not
// make CI flaky.
proptest! {
    #![proptest_config(ProptestConfig {
        cases: 512,
        rng_seed: proptest::test_runner::RngSeed::Fixed(5),
        ..ProptestConfig::default()
    })]

    #[test]
    fn five_point_recovers_e(seed in any::<u64>()) {
        let (r, t, a, b) = scene(seed, 5);
        let e_true = pose::essential_from_rt(&r, &t);
        let sols = solvers::essential_5pt(&a, &b).unwrap();
        prop_assert!(!sols.is_empty() && sols.len() <= 10);
        for e in &sols {
            for i in 0..5 {
                prop_assert!(algebraic(e, &a[i], &b[i]).abs() < 1e-9);
            }
        }
        let best = nearest(&sols, &e_true);
        prop_assert!(best < 1e-7, "best {best}");
    }
}

/// The SVD-free (Horn) decomposition gives the same four (R, t) as the SVD one, up to order.
#[test]
fn horn_decomposition_matches_svd() {
    for seed in 0..200u64 {
        let (r, t, _, _) = scene(seed, 5);
        let e = linalg::normalize_projective(&pose::essential_from_rt(&r, &t)).unwrap();
        let fast = pose::decompose_essential_fast(&e).unwrap();
        let svd = pose::decompose_essential(&e).unwrap();
        for (rf, tf) in &fast {
            let found = svd.iter().any(|(rs, ts)| {
                let dr: f64 =
                    rf.iter().flatten().zip(rs.iter().flatten()).map(|(a, b)| (a - b).abs()).fold(0.0, f64::max);
                let dt: f64 = (0..3).map(|i| (tf[i] - ts[i]).abs()).fold(0.0, f64::max);
                dr < 1e-9 && dt < 1e-9
            });
            assert!(found, "seed {seed}");
        }
    }
}

/// A rotation without translation (no observable plane), a singular and a non-finite matrix have
/// no homography decomposition.
#[test]
fn homography_decomposition_degenerate_inputs() {
    let r = pose::rotation_exp(&[0.1, -0.2, 0.05]);
    assert!(pose::decompose_homography(&linalg::scale(&r, 3.0)).is_none());
    assert!(pose::decompose_homography(&[[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 0.0]]).is_none());
    let mut h = linalg::IDENTITY;
    h[0][1] = f64::NAN;
    assert!(pose::decompose_homography(&h).is_none());
    // A small but observable translation still decomposes.
    let mut h = r;
    h[0][2] += 0.05;
    assert!(pose::decompose_homography(&h).is_some());
    // Plane visibility: no points see nothing; points on the horizon (nᵀx̃ = 0) count on neither side;
    // the larger side is the visible one, whichever the sign of n.
    let n = [1.0, 0.0, 0.0];
    assert_eq!(pose::plane_front_fraction(&n, &[]), 0.0);
    assert_eq!(pose::plane_front_fraction(&n, &[[0.0, 0.3], [0.0, -0.2]]), 0.0);
    let pts = [[0.1, 0.0], [0.2, 0.1], [0.3, -0.1], [-0.1, 0.0]];
    assert_eq!(pose::plane_front_fraction(&n, &pts), 0.75);
    assert_eq!(pose::plane_front_fraction(&[-1.0, 0.0, 0.0], &pts), 0.75);
}

#[test]
fn degenerate_inputs_give_errors_or_no_model() {
    let p: Vec<Point> = vec![[1.0, 2.0]; 8];
    assert!(solvers::fundamental_8pt(&p, &p, None).unwrap().is_empty());
    assert!(solvers::homography_dlt(&p[..4], &p[..4], None).unwrap().is_empty());
    assert!(solvers::essential_5pt(&p[..5], &p[..5]).unwrap().is_empty());
    // collinear 4 points
    let c: Vec<Point> = (0..4).map(|i| [i as f64, 2.0 * i as f64 + 1.0]).collect();
    let d: Vec<Point> = vec![[0.0, 0.0], [1.0, 0.0], [0.0, 1.0], [1.0, 1.0]];
    assert!(solvers::homography_dlt(&c, &d, None).unwrap().is_empty());
    assert!(solvers::homography_dlt_normal(&p[..4], &p[..4], None).unwrap().is_empty());
    assert!(solvers::homography_dlt_normal(&c, &d, None).unwrap().is_empty());
    let arr = |v: &[Point]| -> [Point; 4] { std::array::from_fn(|i| v[i]) };
    assert!(solvers::homography_4pt(&arr(&c), &arr(&d)).is_none());
    assert!(solvers::homography_4pt(&arr(&d), &arr(&c)).is_none());
    assert!(solvers::homography_4pt(&arr(&p[..4]), &arr(&p[..4])).is_none());
    // Three of four collinear, in one image only.
    let e: Vec<Point> = vec![[0.0, 0.0], [1.0, 1.0], [2.0, 2.0], [0.0, 1.0]];
    assert!(solvers::homography_4pt(&arr(&e), &arr(&d)).is_none());
    let mut nan = arr(&d);
    nan[2][1] = f64::NAN;
    assert!(solvers::homography_4pt(&nan, &arr(&d)).is_none());
    assert!(solvers::homography_4pt(&arr(&d), &arr(&d)).is_some());
    assert!(solvers::fundamental_8pt(&p[..7], &p[..7], None).is_err());
    let mut q = p.clone();
    q[3] = [f64::NAN, 0.0];
    assert!(solvers::fundamental_8pt(&q, &p, None).is_err());
    assert!(solvers::essential_5pt(&q[..4], &p[..4]).is_err());
    assert!(solvers::fundamental_7pt(&q, &p).is_err());
}

/// The RANSAC variant of the 5-point solver (Sturm roots, no near-double candidates, no
/// action-matrix fallback, Gauss–Newton polish only for roots that do not already solve the
/// system) misses the true E (no solution within 1e-7) on at most 0.15% of 20 000 seeded exact
/// samples, and has one within 1e-5 on all but 0.025%.
#[test]
fn five_point_without_fallback_recovery_rate() {
    use openglue::geometry::fivept;
    let (mut missed7, mut missed5) = (0, 0);
    for seed in 0..20_000u64 {
        let (r, t, a, b) = scene(seed.wrapping_mul(0x9E37_79B9_7F4A_7C15), 5);
        let e_true = pose::essential_from_rt(&r, &t);
        let (a, b): ([Point; 5], [Point; 5]) = (std::array::from_fn(|i| a[i]), std::array::from_fn(|i| b[i]));
        let mut out = [[[0.0; 3]; 3]; 10];
        let n = fivept::essential_5pt_minimal(&a, &b, false, &mut out);
        let best = nearest(&out[..n], &e_true);
        missed7 += usize::from(best >= 1e-7);
        missed5 += usize::from(best >= 1e-5);
    }
    println!("missed without fallback: {missed7} (1e-7), {missed5} (1e-5) of 20000");
    assert!(missed7 <= 30 && missed5 <= 5, "missed {missed7} (1e-7), {missed5} (1e-5)");
}
