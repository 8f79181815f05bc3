//! SuperPoint against OpenGlue's own `SuperPointNet` and `SuperPointNetBn` (fixtures from
//! scripts/make_superpoint_fixtures.py: random He-normal weights with a sharpened detector and
//! random batch-norm statistics, saved in the legacy torch format of the published files; images
//! scikit-image's `camera` 512×512 and `coffee` cropped to 595×397, so that neither side is a
//! multiple of 8).
//!
//! Per variant and image:
//! - the weights file is recognised (variant, descriptor width);
//! - the score map against PyTorch's: three 32×32 crops within 5e-5 relative (measured: at most
//!   2e-5) and the sum, sum of squares and maximum of the whole map within 1e-5; the coarse
//!   descriptors: two 4×4 crops of all channels within 1e-5 (measured: 4e-7), sum and sum of
//!   squares; the worst errors are printed;
//! - the keypoints (OpenGlue's 2048, and its top 256): ≥ 99% of PyTorch's reproduced within
//!   0.1 px (in practice all, exactly, in the same order), their scores within 1e-4 relative, and
//!   the descriptor of every 8th keypoint with cosine ≥ 0.999;
//! - bit-identical across thread counts;
//! - loading errors (missing, mis-shaped, non-finite, unexpected tensors) name the tensor and the
//!   file; bad images and settings are errors; a proptest compares keypoint selection with a
//!   literal implementation of kornia's strict NMS, the threshold, the border and top-k.
//!
//! `cargo test --release --test features_superpoint -- --nocapture` prints the agreement numbers.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use openglue::cnn::Maps;
use openglue::core::error::Error;
use openglue::core::tensor::{StateDict, Tensor};
use openglue::features::superpoint::{
    detect_and_describe, sample_descriptors, select_keypoints, superpoint, SuperPoint, SuperPointConfig,
    SuperPointVariant, PYTORCH_SUPERPOINT_RENAMES,
};
use openglue::features::Features;
use openglue::io::image::decode_gray_opencv;
use openglue::io::safetensors::read_safetensors;
use openglue::io::torch::read_torch_checkpoint;
use openglue::GrayImage;
use proptest::prelude::*;

const VARIANTS: [(&str, &str, SuperPointVariant); 2] = [
    ("magicleap", "superpoint_v1.pth", SuperPointVariant::MagicLeap),
    ("bn", "superpoint_bn.pth.tar", SuperPointVariant::BatchNorm),
];
const IMAGES: [&str; 2] = ["camera", "coffee_crop"];

fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures")
}

/// The weights file `file` of fixtures/superpoint (legacy torch.save format, as published).
fn weights_bytes(file: &str) -> Vec<u8> {
    std::fs::read(fixtures().join("superpoint").join(file)).unwrap()
}

fn model(variant: usize) -> &'static SuperPoint<f32> {
    static MODELS: OnceLock<Vec<SuperPoint<f32>>> = OnceLock::new();
    &MODELS.get_or_init(|| {
        VARIANTS.iter().map(|(_, file, _)| SuperPoint::from_checkpoint(&weights_bytes(file), file).unwrap()).collect()
    })[variant]
}

struct Fixture {
    t: HashMap<String, (Vec<usize>, Vec<f64>)>,
}

impl Fixture {
    fn load(variant: &str, image: &str) -> Fixture {
        let name = format!("{variant}_{image}.safetensors");
        let c = read_safetensors(&std::fs::read(fixtures().join("superpoint").join(&name)).unwrap(), &name).unwrap();
        Fixture { t: c.tensors.into_iter().map(|(k, v)| (k, (v.shape.clone(), v.data.clone()))).collect() }
    }
    fn f64(&self, k: &str) -> &[f64] {
        &self.t[k].1
    }
    fn points(&self, k: &str) -> Vec<[f32; 2]> {
        self.f64(k).chunks_exact(2).map(|c| [c[0] as f32, c[1] as f32]).collect()
    }
}

/// The fixture's input: OpenCV's 8-bit grey of the PNG, cropped as the generator crops it.
fn image(fx: &Fixture, name: &str) -> GrayImage {
    let file = if name == "camera" { "camera.png" } else { "coffee.png" };
    let bytes = std::fs::read(fixtures().join("sift").join(file)).unwrap();
    let full = decode_gray_opencv(&bytes, file, 1 << 30).unwrap();
    let c: Vec<usize> = fx.f64("crop").iter().map(|&v| v as usize).collect();
    let (y0, x0, h, w) = (c[0], c[1], c[2], c[3]);
    let pixels = (y0..y0 + h).flat_map(|y| full.row(y)[x0..x0 + w].to_vec()).collect();
    GrayImage { width: w, height: h, pixels }
}

fn rel(a: f64, b: f64) -> f64 {
    (a - b).abs() / b.abs().max(1e-30)
}

/// The three 32×32 crops of the score map the generator stores.
fn heat_crops(s: &Maps<f32>) -> Vec<f32> {
    let (hs, ws, c) = (s.height, s.width, 32);
    let (cy, cx) = ((hs - c) / 2 / 8 * 8, (ws - c) / 2 / 8 * 8);
    let mut out = Vec::new();
    for (y0, x0) in [(0, 0), (cy, cx), (hs - c, ws - c)] {
        for y in y0..y0 + c {
            out.extend((x0..x0 + c).map(|x| s.at(0, 0, y, x)));
        }
    }
    out
}

/// The two (D, 4, 4) crops of the coarse descriptors the generator stores.
fn desc_crops(d: &Maps<f32>) -> Vec<f32> {
    let mut out = Vec::new();
    for (y0, x0) in [(0, 0), (d.height - 4, d.width - 4)] {
        for c in 0..d.channels {
            for y in y0..y0 + 4 {
                out.extend((x0..x0 + 4).map(|x| d.at(0, c, y, x)));
            }
        }
    }
    out
}

/// Fraction of `want` keypoints found in `got` within 0.1 px, and the (want, got) index pairs.
fn matched(want: &[[f32; 2]], got: &[[f32; 2]]) -> (f64, Vec<(usize, usize)>) {
    let mut at: HashMap<(i64, i64), usize> = HashMap::new();
    for (i, p) in got.iter().enumerate() {
        at.insert((p[0].round() as i64, p[1].round() as i64), i);
    }
    let pairs: Vec<(usize, usize)> = want
        .iter()
        .enumerate()
        .filter_map(|(i, p)| {
            let j = *at.get(&(p[0].round() as i64, p[1].round() as i64))?;
            ((got[j][0] - p[0]).abs() <= 0.1 && (got[j][1] - p[1]).abs() <= 0.1).then_some((i, j))
        })
        .collect();
    (pairs.len() as f64 / want.len().max(1) as f64, pairs)
}

#[test]
fn dense_outputs_and_features_match_openglue() {
    for (v, (variant, file, kind)) in VARIANTS.iter().enumerate() {
        let m = model(v);
        assert_eq!(m.variant(), *kind, "{file}");
        assert_eq!(m.descriptor_dim(), 256);
        for name in IMAGES {
            let fx = Fixture::load(variant, name);
            let img = image(&fx, name);
            let size: Vec<u32> = fx.f64("image_size").iter().map(|&v| v as u32).collect();
            assert_eq!(size, [img.width as u32, img.height as u32]);
            let case = format!("{variant}/{name}");

            let dense = m.forward(&img).unwrap();
            let (hc, wc) = (img.height / 8, img.width / 8);
            assert_eq!((dense.scores.height, dense.scores.width), (8 * hc, 8 * wc), "{case}");
            assert_eq!((dense.descriptors.channels, dense.descriptors.height, dense.descriptors.width), (256, hc, wc));
            // Score map: crops element-wise (relative to the value, floored at 1e-6 of the map's
            // maximum) and whole-map statistics.
            let want = fx.f64("heat_crops");
            let peak = fx.f64("heat_stats")[2];
            let worst = heat_crops(&dense.scores)
                .iter()
                .zip(want)
                .map(|(&g, &e)| (g as f64 - e).abs() / e.abs().max(1e-6 * peak))
                .fold(0.0, f64::max);
            let s64: Vec<f64> = dense.scores.data.iter().map(|&v| v as f64).collect();
            let stats =
                [s64.iter().sum::<f64>(), s64.iter().map(|v| v * v).sum(), s64.iter().cloned().fold(0.0, f64::max)];
            let stat_err = stats.iter().zip(fx.f64("heat_stats")).map(|(&a, &b)| rel(a, b)).fold(0.0, f64::max);
            // Coarse descriptors: unit vectors, so absolute errors.
            let dc = desc_crops(&dense.descriptors);
            let d_err = dc.iter().zip(fx.f64("desc_crops")).map(|(&g, &e)| (g as f64 - e).abs()).fold(0.0, f64::max);
            let d64: Vec<f64> = dense.descriptors.data.iter().map(|&v| v as f64).collect();
            let dstats = [d64.iter().sum::<f64>(), d64.iter().map(|v| v * v).sum()];
            let dsum_err = (dstats[0] - fx.f64("desc_stats")[0]).abs() / dstats[1];
            let dsq_err = rel(dstats[1], fx.f64("desc_stats")[1]);

            let features = superpoint(&img, m, &SuperPointConfig::default()).unwrap();
            features.validate(&case).unwrap();
            let want_kp = fx.points("keypoints");
            let (frac, pairs) = matched(&want_kp, &features.keypoints);
            let same_order = pairs.iter().filter(|(i, j)| i == j).count() as f64 / want_kp.len() as f64;
            let want_scores = fx.f64("scores");
            let score_err =
                pairs.iter().map(|&(i, j)| rel(features.responses[j] as f64, want_scores[i])).fold(0.0, f64::max);
            let want_desc = fx.f64("desc_every8");
            let mut cos_min = 1.0f64;
            let mut compared = 0;
            for &(i, j) in pairs.iter().filter(|(i, _)| i % 8 == 0) {
                let e = &want_desc[i / 8 * 256..(i / 8 + 1) * 256];
                let g = features.descriptor(j);
                let dot: f64 = e.iter().zip(g).map(|(a, &b)| a * b as f64).sum();
                let ne = e.iter().map(|a| a * a).sum::<f64>().sqrt();
                cos_min = cos_min.min(dot / ne);
                compared += 1;
            }
            let top = superpoint(&img, m, &SuperPointConfig { max_keypoints: 256, ..Default::default() }).unwrap();
            let want_top = fx.points("top256_keypoints");
            let (top_frac, top_pairs) = matched(&want_top, &top.keypoints);
            let top_order = top_pairs.iter().filter(|(i, j)| i == j).count() as f64 / want_top.len() as f64;
            println!(
                "{case}: heat crops worst rel {worst:.2e}, stats {stat_err:.2e}; coarse desc worst abs {d_err:.2e}, \
                 sum {dsum_err:.2e}, sumsq {dsq_err:.2e}; keypoints {} vs {}: {:.2}% matched, {:.2}% same index, \
                 scores worst rel {score_err:.2e}, desc min cosine {cos_min:.6} ({compared}); top-256 {:.2}% \
                 matched, {:.2}% same index",
                features.len(),
                want_kp.len(),
                100.0 * frac,
                100.0 * same_order,
                100.0 * top_frac,
                100.0 * top_order
            );
            assert!(worst < 5e-5 && stat_err < 1e-5, "{case}: score map differs ({worst:e}, {stat_err:e})");
            assert!(d_err < 1e-5 && dsum_err < 1e-5 && dsq_err < 1e-6, "{case}: coarse descriptors differ");
            assert!(frac >= 0.99 && top_frac >= 0.99, "{case}: {frac} / {top_frac} of the keypoints reproduced");
            assert!(features.len().abs_diff(want_kp.len()) <= want_kp.len() / 100, "{case}: keypoint count");
            assert!(score_err < 1e-4, "{case}: scores differ by {score_err:e}");
            assert!(compared >= want_kp.len() / 8 * 99 / 100 && cos_min >= 0.999, "{case}: descriptors differ");
            // LAFs: unit scale, centred on the keypoint.
            for (laf, kp) in features.lafs.iter().zip(&features.keypoints) {
                assert_eq!(*laf, [[1.0, 0.0, kp[0]], [0.0, 1.0, kp[1]]]);
            }
        }
    }
}

fn bits(f: &Features) -> Vec<u32> {
    f.keypoints
        .iter()
        .flatten()
        .chain(f.lafs.iter().flatten().flatten())
        .chain(&f.responses)
        .chain(&f.descriptors)
        .map(|v| v.to_bits())
        .collect()
}

#[test]
fn bit_identical_for_any_thread_count() {
    let fx = Fixture::load("bn", "coffee_crop");
    let img = image(&fx, "coffee_crop");
    let run = |threads: usize| {
        let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
        pool.install(|| superpoint(&img, model(1), &SuperPointConfig::default()).unwrap())
    };
    let one = run(1);
    assert!(one.len() > 1000);
    let two = run(2);
    assert_eq!(bits(&one), bits(&two), "1 vs 2 threads");
    assert_eq!(one.image_size, two.image_size);
}

#[test]
fn invariants_of_the_features() {
    let fx = Fixture::load("magicleap", "camera");
    let img = image(&fx, "camera");
    let m = model(0);
    let dense = m.forward(&img).unwrap();
    for config in [
        SuperPointConfig::default(),
        SuperPointConfig { max_keypoints: 0, keypoint_threshold: 0.0, ..Default::default() },
        SuperPointConfig { max_keypoints: 100, nms_kernel: 4, remove_borders: 30, keypoint_threshold: 0.05 },
    ] {
        let f = superpoint(&img, m, &config).unwrap();
        assert!(!f.is_empty());
        assert!(config.max_keypoints == 0 || f.len() <= config.max_keypoints);
        let (hs, ws) = (dense.scores.height as f32, dense.scores.width as f32);
        let b = config.remove_borders as f32;
        for (i, (&[x, y], &r)) in f.keypoints.iter().zip(&f.responses).enumerate() {
            assert!(x >= b && x < ws - b && y >= b && y < hs - b, "keypoint {i} at ({x}, {y})");
            assert_eq!(r, dense.scores.at(0, 0, y as usize, x as usize));
            assert!(r > config.keypoint_threshold);
            let d = f.descriptor(i);
            let n = d.iter().map(|v| v * v).sum::<f32>().sqrt();
            assert!((n - 1.0).abs() < 1e-5, "descriptor {i} has norm {n}");
        }
        if config.max_keypoints > 0 && f.len() == config.max_keypoints {
            assert!(f.responses.windows(2).all(|w| w[0] >= w[1]), "top-k in decreasing order");
        } else {
            let idx: Vec<(u32, u32)> = f.keypoints.iter().map(|p| (p[1] as u32, p[0] as u32)).collect();
            assert!(idx.windows(2).all(|w| w[0] < w[1]), "row-major order below the limit");
        }
    }
}

#[test]
fn f64_network_agrees_with_pytorch() {
    // The f64 network computes the same function with less rounding; PyTorch's f32 result lies
    // within its own rounding error of it.
    let fx = Fixture::load("magicleap", "coffee_crop");
    let img = image(&fx, "coffee_crop");
    let m64 = SuperPoint::<f64>::from_checkpoint(&weights_bytes("superpoint_v1.pth"), "superpoint_v1.pth").unwrap();
    let dense = m64.forward(&img).unwrap();
    let (hs, ws) = (dense.scores.height, dense.scores.width);
    let s = Maps::from_vec(1, 1, hs, ws, dense.scores.data.iter().map(|&v| v as f32).collect()).unwrap();
    let peak = fx.f64("heat_stats")[2];
    let worst = heat_crops(&s)
        .iter()
        .zip(fx.f64("heat_crops"))
        .map(|(&g, &e)| (g as f64 - e).abs() / e.abs().max(1e-6 * peak))
        .fold(0.0, f64::max);
    println!("f64 network vs PyTorch f32: heat crops worst rel {worst:.2e}");
    assert!(worst < 1e-4);
    let det = detect_and_describe(&img, &m64, &SuperPointConfig::default()).unwrap();
    let got: Vec<[f32; 2]> = det.keypoints.iter().map(|p| [p[0] as f32, p[1] as f32]).collect();
    let (frac, _) = matched(&fx.points("keypoints"), &got);
    assert!(frac >= 0.99, "{frac}");
}

fn state_dict(v: usize) -> StateDict {
    let (_, file, _) = VARIANTS[v];
    read_torch_checkpoint(&weights_bytes(file), file).unwrap()
}

#[test]
fn the_variant_is_recognised_from_the_names() {
    // pytorch-superpoint's names renamed as OpenGlue renames them load as the same network.
    let psp = state_dict(1);
    assert!(psp.contains("down2.mpconv.1.conv.4.running_var"));
    let mut og = StateDict::new("renamed");
    for (k, t) in &psp.tensors {
        let k = PYTORCH_SUPERPOINT_RENAMES.iter().fold(k.clone(), |k, (from, to)| k.replace(from, to));
        og.tensors.insert(k, t.clone());
    }
    assert!(og.contains("bn3b.running_var") && og.contains("convDb.weight"));
    let a = SuperPoint::<f32>::from_state_dict(&og).unwrap();
    assert_eq!(a.variant(), SuperPointVariant::BatchNorm);
    let fx = Fixture::load("bn", "coffee_crop");
    let img = image(&fx, "coffee_crop");
    let config = SuperPointConfig { max_keypoints: 64, ..Default::default() };
    assert_eq!(bits(&superpoint(&img, &a, &config).unwrap()), bits(&superpoint(&img, model(1), &config).unwrap()));
    // num_batches_tracked is optional, as PyTorch fills it in.
    og.tensors.retain(|k, _| !k.ends_with("num_batches_tracked"));
    assert!(SuperPoint::<f32>::from_state_dict(&og).is_ok());

    // The descriptor width comes from convDb.
    let mut narrow = state_dict(0);
    for key in ["convDb.weight", "convDb.bias"] {
        let t = narrow.tensors.get_mut(key).unwrap();
        let per = t.numel() / 256;
        t.data.truncate(96 * per);
        t.shape[0] = 96;
    }
    let m = SuperPoint::<f32>::from_state_dict(&narrow).unwrap();
    assert_eq!((m.variant(), m.descriptor_dim()), (SuperPointVariant::MagicLeap, 96));
    let f = superpoint(&img, &m, &config).unwrap();
    assert_eq!(f.descriptor_dim, 96);
    assert_eq!(f.descriptors.len(), 96 * f.len());
    assert_eq!(f.keypoints, superpoint(&img, model(0), &config).unwrap().keypoints);
}

#[test]
fn loading_errors_name_the_tensor_and_the_file() {
    let text = |r: Result<SuperPoint<f32>, Error>| r.unwrap_err().to_string();
    let file = VARIANTS[0].1;

    let mut sd = state_dict(0);
    sd.tensors.remove("convPa.bias");
    let e = SuperPoint::<f32>::from_state_dict(&sd).unwrap_err();
    assert_eq!(e, Error::MissingTensor { source: file.into(), key: "convPa.bias".into() });

    let mut sd = state_dict(0);
    sd.tensors.insert("conv2a.weight".into(), Tensor::new(vec![64, 64, 3, 2], vec![0.0; 64 * 64 * 6]));
    let m = text(SuperPoint::from_state_dict(&sd));
    assert!(m.contains(file) && m.contains("conv2a.weight") && m.contains("[64, 64, 3, 2]"), "{m}");

    let mut sd = state_dict(0);
    sd.tensors.get_mut("conv3b.weight").unwrap().data[5] = f64::NAN;
    let m = text(SuperPoint::from_state_dict(&sd));
    assert!(m.contains(file) && m.contains("'conv3b.weight'") && m.contains("NaN"), "{m}");

    let mut sd = state_dict(0);
    sd.tensors.insert("conv5a.weight".into(), Tensor::new(vec![1], vec![0.0]));
    let m = text(SuperPoint::from_state_dict(&sd));
    assert!(m.contains("unexpected tensor \"conv5a.weight\""), "{m}");
    // Names from the file are quoted with control characters escaped.
    let mut sd = state_dict(0);
    sd.tensors.insert("conv1a.weight\u{1b}[2J".into(), Tensor::new(vec![1], vec![0.0]));
    let m = text(SuperPoint::from_state_dict(&sd));
    assert!(m.contains("unexpected tensor \"conv1a.weight\\u{1b}[2J\"") && !m.contains('\u{1b}'), "{m}");

    let mut sd = state_dict(0);
    sd.tensors.insert("convDb.weight".into(), Tensor::new(vec![256, 128, 1, 1], vec![0.0; 256 * 128]));
    let m = text(SuperPoint::from_state_dict(&sd));
    assert!(m.contains("convDb.weight") && m.contains("(D, 256, 1, 1)"), "{m}");

    // pytorch-superpoint files: errors name the tensors as the file does, not as OpenGlue renames them.
    let psp_file = VARIANTS[1].1;
    let mut sd = state_dict(1);
    sd.tensors.remove("down2.mpconv.1.conv.4.running_var");
    assert_eq!(
        SuperPoint::<f32>::from_state_dict(&sd).unwrap_err(),
        Error::MissingTensor { source: psp_file.into(), key: "down2.mpconv.1.conv.4.running_var".into() }
    );
    let mut sd = state_dict(1);
    sd.tensors.get_mut("inc.conv.conv.1.running_var").unwrap().data[0] = f64::INFINITY;
    let m = text(SuperPoint::from_state_dict(&sd));
    assert!(m.contains(psp_file) && m.contains("'inc.conv.conv.1.running_var'") && m.contains("inf"), "{m}");
    let mut sd = state_dict(1);
    sd.tensors.insert("down3.mpconv.1.conv.9.weight".into(), Tensor::new(vec![1], vec![0.0]));
    let m = text(SuperPoint::from_state_dict(&sd));
    assert!(m.contains("unexpected tensor \"down3.mpconv.1.conv.9.weight\""), "{m}");
    // A file holding both names of one tensor is ambiguous.
    let mut sd = state_dict(1);
    let t = sd.tensors["inc.conv.conv.0.weight"].clone();
    sd.tensors.insert("conv1a.weight".into(), t);
    let m = text(SuperPoint::from_state_dict(&sd));
    assert!(m.contains("\"conv1a.weight\" and \"inc.conv.conv.0.weight\" are both OpenGlue's"), "{m}");

    let m = text(SuperPoint::from_state_dict(&StateDict::new("empty.pth")));
    assert!(m.contains("empty.pth") && m.contains("not a SuperPoint state dict"), "{m}");
    let m = text(SuperPoint::from_checkpoint(b"not a checkpoint", "junk.pth"));
    assert!(m.contains("junk.pth"), "{m}");
}

#[test]
fn bad_images_and_settings_are_errors() {
    let m = model(0);
    let img = |w: usize, h: usize, v: f32| GrayImage { width: w, height: h, pixels: vec![v; w * h] };
    let config = SuperPointConfig::default();
    for (bad, what) in [
        (img(7, 20, 10.0), "at least 8×8"),
        (img(20, 5, 10.0), "at least 8×8"),
        (img(16, 16, 256.0), "0..=255"),
        (img(16, 16, -1.0), "0..=255"),
        (img(16, 16, f32::NAN), "finite"),
        (GrayImage { width: 16, height: 16, pixels: vec![0.0; 10] }, "width·height"),
    ] {
        let e = superpoint(&bad, m, &config).unwrap_err().to_string();
        assert!(e.contains(what), "{e}");
    }
    // The smallest image works (no keypoint: the NMS window does not fit an 8×8 score map).
    let f = superpoint(&img(8, 8, 100.0), m, &config).unwrap();
    assert!(f.is_empty());
    assert_eq!(f.image_size, [8, 8]);
    let ok = img(16, 16, 10.0);
    for bad in
        [SuperPointConfig { nms_kernel: 0, ..config }, SuperPointConfig { keypoint_threshold: f32::NAN, ..config }]
    {
        assert!(superpoint(&ok, m, &bad).is_err());
    }
}

/// kornia's nms2d + threshold + nonzero + remove_borders + top-k, written out literally.
fn reference_selection(s: &[f32], hs: usize, ws: usize, c: &SuperPointConfig) -> Vec<(usize, usize, f32)> {
    let before = (c.nms_kernel - 1) / 2;
    let after = c.nms_kernel - 1 - before;
    let mut out = Vec::new();
    for y in 0..hs {
        for x in 0..ws {
            let v = s[y * ws + x];
            let fits = y >= before && y + after < hs && x >= before && x + after < ws;
            let is_max = fits
                && (y - before..=y + after)
                    .all(|r| (x - before..=x + after).all(|q| (r == y && q == x) || v > s[r * ws + q]));
            let nms = if is_max { v } else { 0.0 };
            let thresholded = if nms > c.keypoint_threshold { nms } else { 0.0 };
            let b = c.remove_borders;
            if thresholded != 0.0 && y >= b && y + b < hs && x >= b && x + b < ws {
                out.push((y, x, v));
            }
        }
    }
    if c.max_keypoints > 0 && c.max_keypoints < out.len() {
        out.sort_by(|a, b| b.2.partial_cmp(&a.2).unwrap().then((a.0, a.1).cmp(&(b.0, b.1))));
        out.truncate(c.max_keypoints);
    }
    out
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(64))]

    #[test]
    fn keypoint_selection_is_korniass_rule(
        hs in 1usize..40, ws in 1usize..40, seed in any::<u64>(), levels in 2u32..50,
        kernel in 1usize..10, border in 0usize..6, max in 0usize..30, threshold in -0.1f32..0.5,
    ) {
        // Quantised values, so that ties (plateaus, equal top-k scores) occur.
        let mut st = seed;
        let s: Vec<f32> = (0..hs * ws)
            .map(|_| {
                st = st.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                ((st >> 33) % levels as u64) as f32 / levels as f32
            })
            .collect();
        let config = SuperPointConfig { max_keypoints: max, nms_kernel: kernel, remove_borders: border, keypoint_threshold: threshold };
        let maps = Maps::from_vec(1, 1, hs, ws, s.clone()).unwrap();
        let got = select_keypoints(&maps, &config).unwrap();
        prop_assert_eq!(got, reference_selection(&s, hs, ws, &config));
    }

    #[test]
    fn sampled_descriptors_have_unit_norm(seed in any::<u64>(), hc in 2usize..6, wc in 2usize..6, d in 1usize..9) {
        let mut st = seed;
        let mut next = || {
            st = st.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            (st >> 40) as f32 / (1u64 << 24) as f32
        };
        let coarse = Maps::from_vec(1, d, hc, wc, (0..d * hc * wc).map(|_| next() + 0.1).collect()).unwrap();
        // Keypoints inside the 4-pixel border, as remove_borders leaves them: every one has a
        // neighbouring cell inside the map.
        let pts: Vec<[f32; 2]> = (0..20)
            .map(|_| [4.0 + (next() * (8 * wc - 8) as f32).floor(), 4.0 + (next() * (8 * hc - 8) as f32).floor()])
            .collect();
        let desc = sample_descriptors(&coarse, &pts);
        prop_assert_eq!(desc.len(), 20 * d);
        for row in desc.chunks(d) {
            let n = row.iter().map(|v| v * v).sum::<f32>().sqrt();
            prop_assert!((n - 1.0).abs() < 1e-5);
        }
    }
}
