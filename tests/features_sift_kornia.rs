//! `sift-kornia` against kornia 0.9.2 as OpenGlue configures it (fixtures from
//! scripts/make_sift_kornia_fixtures.py: scikit-image's `camera` 512×512 and `coffee` 600×400 in
//! grey, and a synthetic 200×160 image of blobs and a checkerboard; input = 8-bit grey / 255).
//!
//! - kernels, pyramid levels and DoG levels (crops and whole-plane sums) within 1e-4;
//! - the detector's top-2048 (before orientation) and the patch sampler;
//! - the final keypoints after OpenGlue's NMS: a kornia keypoint is reproduced by a Rust keypoint
//!   within 0.1 px, 2% in scale and 2° in orientation whose descriptor has cosine ≥ 0.99 with
//!   kornia's; ≥ 99% per image is asserted, percentages and worst errors are printed
//!   (`cargo test --release --test features_sift_kornia -- --nocapture`);
//! - bit-identical across thread counts; properties of the helpers.

mod common;

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use openglue::features::laf::{laf_orientation, laf_scale};
use openglue::features::sift::kornia::detect::{openglue_nms, Detection};
use openglue::features::sift::kornia::patches::{PatchPyramid, PatchSampler};
use openglue::features::sift::kornia::pyramid::{
    gaussian_kernel2d_f32, gaussian_kernel_f32, pyramid_kernel, scale_space_kernels, ScaleSpace,
};
use openglue::features::sift::kornia::sort::argsort_unstable;
use openglue::features::sift::kornia::{describe, detect, orient};
use openglue::features::sift::{sift_kornia, SiftKorniaConfig};
use openglue::io::image::decode_gray_opencv;
use openglue::io::safetensors::read_safetensors;
use openglue::GrayImage;
use proptest::prelude::*;

const IMAGES: [&str; 3] = ["camera", "coffee", "synthetic_kornia"];

fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/sift")
}

struct Fixture {
    t: HashMap<String, (Vec<usize>, Vec<f64>)>,
}

impl Fixture {
    fn load(name: &str) -> Fixture {
        let p = fixtures().join(format!("{name}_kornia.safetensors"));
        let c = read_safetensors(&std::fs::read(&p).unwrap(), name).unwrap();
        Fixture { t: c.tensors.into_iter().map(|(k, v)| (k, (v.shape.clone(), v.data.clone()))).collect() }
    }
    fn f32(&self, k: &str) -> Vec<f32> {
        self.t[k].1.iter().map(|&v| v as f32).collect()
    }
    fn f64(&self, k: &str) -> Vec<f64> {
        self.t[k].1.clone()
    }
    fn lafs(&self, k: &str) -> Vec<[[f32; 3]; 2]> {
        self.f32(k).chunks_exact(6).map(|c| [[c[0], c[1], c[2]], [c[3], c[4], c[5]]]).collect()
    }
}

/// The input as OpenGlue makes it: OpenCV's 8-bit grey / 255 (f64), as f32.
fn input(name: &str) -> GrayImage {
    let bytes = std::fs::read(fixtures().join(format!("{name}.png"))).unwrap();
    let mut img = decode_gray_opencv(&bytes, name, 1 << 30).unwrap();
    img.pixels.iter_mut().for_each(|v| *v = (*v as f64 / 255.0) as f32);
    img
}

fn plane(img: &GrayImage) -> GrayImage {
    img.clone()
}

fn max_abs_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0, f32::max)
}

fn crops(p: &GrayImage) -> Vec<f32> {
    let c = 16;
    let (y0, x0) = ((p.height - c) / 2, (p.width - c) / 2);
    let mut out = Vec::with_capacity(3 * c * c);
    for (oy, ox) in [(0, 0), (y0, x0), (p.height - c, p.width - c)] {
        for y in oy..oy + c {
            out.extend_from_slice(&p.row(y)[ox..ox + c]);
        }
    }
    out
}

#[test]
fn kernels_match_kornia() {
    let f = Fixture::load("camera");
    let ks = scale_space_kernels();
    let sizes = f.f64("pyr_kernel_sizes");
    let padded = f.f32("pyr_kernels");
    for (i, (_, k)) in ks.iter().enumerate() {
        assert_eq!(k.len(), sizes[i] as usize, "kernel {i} size");
        let want = &padded[i * 25..i * 25 + k.len()];
        assert!(max_abs_diff(k, want) <= 1e-8, "pyramid kernel {i}: {k:?} vs {want:?}");
    }
    assert_eq!(orient::ANGULAR_SMOOTH.to_vec(), f.f32("ang_smooth"));
    let exact = orient::discrete_gaussian_exact(5, 1.6);
    for (a, b) in orient::ANGULAR_SMOOTH.iter().zip(&exact) {
        assert!((*a as f64 - b).abs() < 1e-6, "discrete Gaussian {a} vs exact {b}");
    }
    let w19 = gaussian_kernel2d_f32(19, 19.0 / 6.0);
    assert!(max_abs_diff(&w19, &f.f32("ori_weighting")) <= 1e-8);
    let gk = gaussian_kernel2d_f32(41, (41.0f64 / 2f64.sqrt()) as f32);
    assert!(max_abs_diff(&gk, &f.f32("sift_gk")) <= 1e-8);
    assert_eq!(describe::pooling_kernel(), f.f32("sift_pk"));
}

#[test]
fn pyramid_and_dog_levels_match_kornia_within_1e4() {
    for name in IMAGES {
        let f = Fixture::load(name);
        let img = input(name);
        let mut ss = ScaleSpace::new(&plane(&img), true);
        let mut o = 0;
        let mut worst = 0f32;
        let mut worst_stat = 0f64;
        while let Some(oct) = ss.next_octave() {
            let shape = f.f64(&format!("oct{o}_shape"));
            assert_eq!(
                (oct.levels[0].height, oct.levels[0].width),
                (shape[0] as usize, shape[1] as usize),
                "{name} oct {o}"
            );
            let stats = f.f64(&format!("oct{o}_stats"));
            let n = stats.len() / 2;
            for (l, p) in oct.levels.iter().chain(&oct.dog).enumerate() {
                let key = if l < 6 { format!("oct{o}_level{l}_crops") } else { format!("oct{o}_dog{}_crops", l - 6) };
                let d = max_abs_diff(&crops(p), &f.f32(&key));
                assert!(d <= 1e-4, "{name} {key}: {d}");
                worst = worst.max(d);
                // Whole-plane sums (f64): mean difference within 1e-6 per pixel.
                let px = (p.width * p.height) as f64;
                let sum: f64 = p.pixels.iter().map(|&v| v as f64).sum();
                let sum_abs: f64 = p.pixels.iter().map(|&v| (v as f64).abs()).sum();
                let ds = ((sum - stats[l]) / px).abs().max(((sum_abs - stats[n + l]) / px).abs());
                assert!(ds <= 1e-6, "{name} {key}: plane mean differs by {ds}");
                worst_stat = worst_stat.max(ds);
            }
            o += 1;
        }
        assert_eq!(o, f.f64("num_octaves")[0] as usize, "{name} octaves");
        println!("{name}: {o} octaves, crops within {worst:.2e}, plane means within {worst_stat:.2e}");
    }
}

fn center_dist(a: &[[f32; 3]; 2], b: &[[f32; 3]; 2]) -> f32 {
    ((a[0][2] - b[0][2]).powi(2) + (a[1][2] - b[1][2]).powi(2)).sqrt()
}

fn angle_diff_deg(a: f32, b: f32) -> f32 {
    let d = (a - b).rem_euclid(360.0);
    d.min(360.0 - d)
}

/// For each reference LAF, the closest of ours by centre (within `radius`) with matching scale.
fn matches(reference: &[[[f32; 3]; 2]], ours: &[[[f32; 3]; 2]], radius: f32, scale_tol: f32) -> Vec<Option<usize>> {
    reference
        .iter()
        .map(|r| {
            let rs = laf_scale(r);
            ours.iter()
                .enumerate()
                .filter(|(_, o)| center_dist(r, o) <= radius && (laf_scale(o) - rs).abs() <= scale_tol * rs)
                .min_by(|a, b| center_dist(r, a.1).total_cmp(&center_dist(r, b.1)))
                .map(|(j, _)| j)
        })
        .collect()
}

#[test]
fn detector_top_k_matches_kornia() {
    for name in IMAGES {
        let f = Fixture::load(name);
        let img = input(name);
        let (dets, slots) = detect(&plane(&img), 2048);
        assert_eq!(slots, 2048);
        let want = f.lafs("det_lafs");
        let want_resp = f.f32("det_resp");
        let filled: Vec<usize> = (0..want.len()).filter(|&i| want[i].iter().flatten().any(|&v| v != 0.0)).collect();
        let ours: Vec<_> = dets.iter().map(|d| d.laf).collect();
        let m = matches(&filled.iter().map(|&i| want[i]).collect::<Vec<_>>(), &ours, 0.1, 0.02);
        let found = m.iter().filter(|x| x.is_some()).count();
        let mut worst_resp = 0f32;
        for (k, j) in m.iter().enumerate() {
            if let Some(j) = j {
                worst_resp = worst_resp.max((dets[*j].response - want_resp[filled[k]]).abs());
            }
        }
        let frac = found as f64 / filled.len() as f64;
        println!(
            "{name}: detector {} of kornia's {} detections reproduced ({:.2}%), ours {}; response within {worst_resp:.2e}",
            found,
            filled.len(),
            100.0 * frac,
            dets.len()
        );
        assert!(frac >= 0.99, "{name}: {:.2}%", 100.0 * frac);
        assert!(dets.len() == filled.len() || (dets.len() as f64 - filled.len() as f64).abs() <= 0.01 * 2048.0);
    }
}

#[test]
fn patches_match_kornia_within_1e4() {
    for name in IMAGES {
        let f = Fixture::load(name);
        let p = plane(&input(name));
        let pyr = PatchPyramid::new(&p, 19);
        for (ps, lafs_key, key) in [(19usize, "det_lafs", "patch19"), (41, "lafs", "patch41")] {
            let sampler = PatchSampler::new(&pyr, ps);
            let lafs = f.lafs(lafs_key);
            let want = f.f32(key);
            let mut out = vec![0f32; ps * ps];
            for i in 0..8.min(want.len() / (ps * ps)) {
                sampler.extract(&lafs[i], &mut out);
                let d = max_abs_diff(&out, &want[i * ps * ps..(i + 1) * ps * ps]);
                assert!(d <= 1e-4, "{name} {key} #{i}: {d}");
            }
        }
    }
}

#[test]
fn sift_kornia_reproduces_kornia_keypoints() {
    for name in IMAGES {
        let f = Fixture::load(name);
        let img = input(name);
        let ours = sift_kornia(&img, &SiftKorniaConfig::default()).unwrap();
        assert_eq!(ours.image_size, [img.width as u32, img.height as u32]);
        let want = f.lafs("lafs");
        let want_desc = f.f32("desc");
        let n = want.len();
        let (mut ok, mut geo) = (0usize, 0usize);
        let (mut w_c, mut w_s, mut w_a, mut w_cos) = (0f32, 0f32, 0f32, 1f32);
        for (i, r) in want.iter().enumerate() {
            let rd = &want_desc[i * 128..(i + 1) * 128];
            let mut best: Option<(f32, f32, f32, f32)> = None;
            for (j, o) in ours.lafs.iter().enumerate() {
                let dc = center_dist(r, o);
                let ds = (laf_scale(o) / laf_scale(r) - 1.0).abs();
                let da = angle_diff_deg(laf_orientation(o).to_degrees(), laf_orientation(r).to_degrees());
                if dc > 0.1 || ds > 0.02 || da > 2.0 {
                    continue;
                }
                let d = ours.descriptor(j);
                let cos = d.iter().zip(rd).map(|(a, b)| a * b).sum::<f32>()
                    / (d.iter().map(|v| v * v).sum::<f32>().sqrt() * rd.iter().map(|v| v * v).sum::<f32>().sqrt());
                if best.is_none_or(|b| cos > b.3) {
                    best = Some((dc, ds, da, cos));
                }
            }
            if let Some((dc, ds, da, cos)) = best {
                geo += 1;
                if cos >= 0.99 {
                    ok += 1;
                    w_c = w_c.max(dc);
                    w_s = w_s.max(ds);
                    w_a = w_a.max(da);
                    w_cos = w_cos.min(cos);
                }
            }
        }
        let frac = ok as f64 / n as f64;
        println!(
            "{name}: kornia {n} keypoints, ours {}; reproduced {:.2}% (geometry only {:.2}%); worst among \
             reproduced: centre {w_c:.2e} px, scale {:.3}%, angle {w_a:.3}°, descriptor cosine {w_cos:.5}",
            ours.len(),
            100.0 * frac,
            100.0 * geo as f64 / n as f64,
            100.0 * w_s
        );
        assert!(frac >= 0.99, "{name}: only {:.2}% of kornia's keypoints reproduced", 100.0 * frac);
        assert!((ours.len() as f64 - n as f64).abs() <= 0.01 * n as f64, "{name}: {} vs {n}", ours.len());
        // Descending responses; keypoints are the LAF centres.
        assert!(ours.responses.windows(2).all(|w| w[0] >= w[1]));
        assert!(ours.keypoints.iter().zip(&ours.lafs).all(|(k, l)| k[0] == l[0][2] && k[1] == l[1][2]));
    }
}

#[test]
fn bit_identical_across_thread_counts_and_runs() {
    let img = input("coffee");
    let run = |threads: usize| {
        let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
        pool.install(|| sift_kornia(&img, &SiftKorniaConfig::default()).unwrap())
    };
    let one = common::feature_bits(&run(1));
    assert!(one.len() > 1000);
    for t in [2, 1] {
        assert_eq!(one, common::feature_bits(&run(t)), "{t} threads");
    }
}

#[test]
fn openglue_nms_keeps_strict_window_maxima() {
    let det = |x: f32, y: f32, r: f32| Detection { laf: [[6.0, 0.0, x], [0.0, 6.0, y]], response: r };
    let dets = vec![
        det(20.0, 20.0, 0.5),
        det(23.4, 20.0, 0.4),  // within 4 px of a stronger one: dropped
        det(30.0, 20.0, 0.3),  // 10 px away: kept
        det(20.2, 19.8, 0.2),  // same rounded pixel as #0, weaker: deduplicated
        det(40.0, 40.0, -0.1), // non-positive: never a strict maximum over the empty map
        det(2.0, 2.0, 0.9),    // window leaves the image: dropped
    ];
    let keep = openglue_nms(&dets, dets.len(), 64, 64, 9, 0);
    assert_eq!(keep, vec![0, 2]);
    assert_eq!(openglue_nms(&dets, dets.len(), 64, 64, 9, 1), vec![0]);
}

#[test]
fn argsort_matches_known_torch_orders_and_sorts() {
    // Distinct keys: any sort gives the same permutation.
    let keys: Vec<f32> = (0..100).map(|i| ((i * 37) % 101) as f32).collect();
    let p = argsort_unstable(&keys);
    assert!(p.windows(2).all(|w| keys[w[0]] < keys[w[1]]));
    // Small inputs are insertion-sorted, hence stable.
    let ties = [1.0f32, 0.0, 1.0, 0.0, 1.0];
    assert_eq!(argsort_unstable(&ties), vec![1, 3, 0, 2, 4]);
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(64))]

    #[test]
    fn gaussian_kernels_sum_to_one_and_are_symmetric(k in 1usize..40, sigma in 0.3f32..20.0) {
        let g = gaussian_kernel_f32(k, sigma);
        let s: f32 = g.iter().sum();
        prop_assert!((s - 1.0).abs() < 1e-5);
        for i in 0..k {
            prop_assert!((g[i] - g[k - 1 - i]).abs() <= 1e-7);
        }
        let kk = 2 * (k / 2) + 1;
        let p = pyramid_kernel(sigma as f64, kk);
        prop_assert!((p.iter().map(|&v| v as f64).sum::<f64>() - 1.0).abs() < 1e-6);
    }

    #[test]
    fn patches_of_a_constant_image_are_constant(
        w in 20usize..120, h in 20usize..120, v in 0.0f32..1.0,
        x in 0.0f32..1.0, y in 0.0f32..1.0, s in 0.5f32..80.0, theta in -3.2f32..3.2,
    ) {
        let img = GrayImage { width: w, height: h, pixels: vec![v; w * h] };
        let pyr = PatchPyramid::new(&img, 19);
        let laf = openglue::features::laf::laf_from_center_scale_ori([x * w as f32, y * h as f32], s, theta);
        for ps in [19usize, 41] {
            let sampler = PatchSampler::new(&pyr, ps);
            let mut out = vec![0f32; ps * ps];
            sampler.extract(&laf, &mut out);
            for &o in &out {
                prop_assert!((o - v).abs() <= 1e-6 * v.max(1.0), "{} vs {}", o, v);
            }
        }
    }

    #[test]
    fn argsort_unstable_is_a_sorting_permutation(keys in proptest::collection::vec(0u8..20, 0..300)) {
        let keys: Vec<f32> = keys.into_iter().map(|k| k as f32).collect();
        let p = argsort_unstable(&keys);
        let mut seen = vec![false; keys.len()];
        for &i in &p {
            prop_assert!(!seen[i]);
            seen[i] = true;
        }
        prop_assert!(p.windows(2).all(|w| keys[w[0]] <= keys[w[1]]));
    }
}
