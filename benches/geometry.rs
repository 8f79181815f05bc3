//! Two-view geometry micro-benchmark (`cargo bench --bench geometry`): the 5-point solver
//! (allocation-free with fallback, and its RANSAC variant) on random exact minimal samples, and
//! `magsac::estimate` for E, F and H on a synthetic scene (300 matches, 30% outliers, 0.8 px noise).
//! Prints the median of 5 repetitions per item, in microseconds per call.

use std::hint::black_box;
use std::time::Instant;

use openglue::core::SplitMix64;
use openglue::geometry::linalg::{self, Mat3};
use openglue::geometry::magsac::{self, MagsacConfig, ModelKind};
use openglue::geometry::solvers::{self, Point};
use openglue::geometry::{fivept, pose};

fn rotation(rng: &mut SplitMix64, max_angle: f64) -> Mat3 {
    let w = [rng.range(-1.0, 1.0), rng.range(-1.0, 1.0), rng.range(-1.0, 1.0)];
    let n = linalg::dot(&w, &w).sqrt().max(1e-12);
    let a = rng.range(0.0, max_angle);
    pose::rotation_exp(&[w[0] / n * a, w[1] / n * a, w[2] / n * a])
}

/// Calibrated correspondences of random points seen from (I, 0) and (R, t).
fn views(rng: &mut SplitMix64, n: usize) -> (Mat3, [f64; 3], Vec<Point>, Vec<Point>) {
    let r = rotation(rng, 0.3);
    let t = [rng.range(-1.0, 1.0), rng.range(-0.3, 0.3), rng.range(-0.3, 0.3)];
    let (mut a, mut b) = (vec![], vec![]);
    while a.len() < n {
        let p = [rng.range(-2.0, 2.0), rng.range(-1.5, 1.5), rng.range(4.0, 10.0)];
        let q = linalg::mul_vec(&r, &p);
        let q = [q[0] + t[0], q[1] + t[1], q[2] + t[2]];
        if q[2] < 0.5 {
            continue;
        }
        a.push([p[0] / p[2], p[1] / p[2]]);
        b.push([q[0] / q[2], q[1] / q[2]]);
    }
    (r, t, a, b)
}

fn median_us(reps: usize, calls: usize, mut f: impl FnMut()) -> f64 {
    let mut v: Vec<f64> = (0..reps)
        .map(|_| {
            let s = Instant::now();
            for _ in 0..calls {
                f();
            }
            s.elapsed().as_secs_f64() * 1e6 / calls as f64
        })
        .collect();
    v.sort_by(f64::total_cmp);
    v[reps / 2]
}

fn main() {
    // `cargo bench --bench geometry -- solver` runs the solver part only.
    let solver_only = std::env::args().any(|a| a == "solver");
    let essential_only = std::env::args().any(|a| a == "essential");
    let mut rng = SplitMix64(1);
    let samples: Vec<(Vec<Point>, Vec<Point>)> = (0..1000).map(|_| views(&mut rng, 5)).map(|s| (s.2, s.3)).collect();
    let mut i = 0;
    let fast = median_us(if solver_only { 50 } else { 5 }, 2000, || {
        let (a, b) = &samples[i % samples.len()];
        i += 1;
        black_box(solvers::essential_5pt(a, b).unwrap());
    });
    // The RANSAC variant (Sturm roots, no near-double candidates or fallback).
    let minimal: Vec<([Point; 5], [Point; 5])> =
        samples.iter().map(|(a, b)| (std::array::from_fn(|k| a[k]), std::array::from_fn(|k| b[k]))).collect();
    let ransac = median_us(if solver_only { 50 } else { 5 }, 2000, || {
        let (a, b) = &minimal[i % minimal.len()];
        i += 1;
        let mut out = [[[0.0; 3]; 3]; 10];
        black_box(fivept::essential_5pt_minimal(a, b, false, &mut out));
    });
    println!("5-point solver: allocation-free {fast:.2} µs, RANSAC variant {ransac:.2} µs");

    if solver_only {
        return;
    }
    // A pixel scene for MAGSAC++.
    let k = magsac::intrinsics(800.0, 800.0, 320.0, 240.0);
    let (_, _, a, b) = views(&mut rng, 300);
    let px = |p: &Point| [800.0 * p[0] + 320.0, 800.0 * p[1] + 240.0];
    let (mut x0, mut x1): (Vec<Point>, Vec<Point>) = (a.iter().map(px).collect(), b.iter().map(px).collect());
    for j in 0..x0.len() {
        for v in x0[j].iter_mut().chain(x1[j].iter_mut()) {
            *v += 0.8 * rng.normal();
        }
        if j % 10 < 3 {
            x1[j] = [rng.range(0.0, 640.0), rng.range(0.0, 480.0)];
        }
    }
    for (kind, name) in [
        (ModelKind::Essential, "essential"),
        (ModelKind::Fundamental, "fundamental"),
        (ModelKind::Homography, "homography"),
    ] {
        if essential_only && kind != ModelKind::Essential {
            continue;
        }
        let cfg = MagsacConfig { threshold: 2.0, ..Default::default() };
        let us = median_us(5, 3, || {
            black_box(magsac::estimate(kind, &x0, &x1, Some((&k, &k)), &cfg).unwrap());
        });
        println!("magsac::estimate {name}: {:.2} ms", us / 1e3);
    }
}
