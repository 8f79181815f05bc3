//! `openglue match` through the built binary: a real pair, original-frame coordinates under
//! `--resize`, `--viz`, every input format, empty results, and clear errors for bad input.
//!
//! The embedded default model is still being trained, so tests that assert match *quality* (the
//! homography, original-frame coordinates) use it with the residual mix turned to the descriptors
//! (`match_common::descriptor_only_model`) and `--match-threshold 0` (every mutual match); the
//! default model itself is run for consistency only.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use serde_json::Value;

mod match_common;
use match_common::{descriptor_only_model, fixture};

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_openglue"))
}

fn tmpdir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("openglue-match-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn run_match(a: &Path, b: &Path, extra: &[&str], out: &Path) -> Output {
    bin().arg("match").arg(a).arg(b).args(extra).arg("--output").arg(out).output().unwrap()
}

fn ok(o: &Output) {
    assert!(o.status.success(), "exit {:?}: {}", o.status, String::from_utf8_lossy(&o.stderr));
    assert!(!String::from_utf8_lossy(&o.stderr).contains("panicked"));
}

fn fails_naming(o: &Output, needle: &str) {
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success(), "expected failure, stderr: {err}");
    assert!(!err.contains("panicked"), "panic: {err}");
    assert!(err.contains("error:") && err.contains(needle), "stderr does not name '{needle}': {err}");
}

fn load(p: &Path) -> Value {
    serde_json::from_slice(&std::fs::read(p).unwrap()).unwrap()
}

/// Every length and index of a result is consistent; returns the number of matches.
fn check_consistent(r: &Value) -> usize {
    let n0 = r["keypoints0"].as_array().unwrap().len();
    let n1 = r["keypoints1"].as_array().unwrap().len();
    let m = r["matches"].as_array().unwrap();
    for p in m {
        let (i, j) = (p[0].as_u64().unwrap() as usize, p[1].as_u64().unwrap() as usize);
        assert!(i < n0 && j < n1, "match {p} out of range ({n0}, {n1})");
    }
    assert_eq!(r["confidence"].as_array().unwrap().len(), m.len());
    assert_eq!(r["inliers"].as_array().unwrap().len(), m.len());
    assert_eq!(r["num_matches"].as_u64().unwrap() as usize, m.len());
    let inl = r["inliers"].as_array().unwrap().iter().filter(|v| v.as_bool().unwrap()).count();
    assert_eq!(r["num_inliers"].as_u64().unwrap() as usize, inl);
    for k in ["decode", "extract0", "extract1", "match", "geometry", "total"] {
        assert!(r["seconds"][k].as_f64().unwrap() >= 0.0, "seconds.{k}");
    }
    m.len()
}

fn mat(v: &Value) -> [[f64; 3]; 3] {
    let mut m = [[0.0; 3]; 3];
    for (i, row) in m.iter_mut().enumerate() {
        for (j, x) in row.iter_mut().enumerate() {
            *x = v[i][j].as_f64().unwrap();
        }
    }
    m
}

fn apply(h: &[[f64; 3]; 3], p: [f64; 2]) -> [f64; 2] {
    let w = h[2][0] * p[0] + h[2][1] * p[1] + h[2][2];
    [(h[0][0] * p[0] + h[0][1] * p[1] + h[0][2]) / w, (h[1][0] * p[0] + h[1][1] * p[1] + h[1][2]) / w]
}

/// The homography fixtures/match/coffee_b_warped.jpg was made with.
fn true_h() -> [[f64; 3]; 3] {
    let text = std::fs::read_to_string(fixture("match/coffee_H_a_to_b.txt")).unwrap();
    let v: Vec<f64> = text.split_whitespace().map(|t| t.parse().unwrap()).collect();
    [[v[0], v[1], v[2]], [v[3], v[4], v[5]], [v[6], v[7], v[8]]]
}

/// Largest distance between the estimated and the true homography over a grid of the image.
fn h_error(r: &Value) -> f64 {
    let (h, t) = (mat(&r["model"]), true_h());
    let mut worst: f64 = 0.0;
    for x in [60.0, 300.0, 540.0] {
        for y in [50.0, 200.0, 350.0] {
            let (a, b) = (apply(&h, [x, y]), apply(&t, [x, y]));
            worst = worst.max(((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt());
        }
    }
    worst
}

#[test]
fn real_pair_gives_consistent_matches_and_the_true_homography() {
    let d = tmpdir("real");
    let out = d.join("m.json");
    let (a, b) = (fixture("match/coffee_a.jpg"), fixture("match/coffee_b_warped.jpg"));
    // The embedded default model: a consistent result with mutual matches.
    let o = run_match(&a, &b, &["--max-keypoints", "256", "--match-threshold", "0"], &out);
    ok(&o);
    let r = load(&out);
    assert!(check_consistent(&r) > 0);
    assert_eq!(r["geometry"], "fundamental", "default geometry without intrinsics");
    assert!(r["settings"]["weights"].as_str().unwrap().contains("embedded"));
    // Quality, with the descriptor-only model.
    let w = descriptor_only_model(&d);
    let w = w.to_str().unwrap();
    let o = run_match(
        &a,
        &b,
        &[
            "--weights",
            w,
            "--max-keypoints",
            "256",
            "--match-threshold",
            "0",
            "--geometry",
            "homography",
            "--threshold",
            "2",
        ],
        &out,
    );
    ok(&o);
    let r = load(&out);
    let m = check_consistent(&r);
    assert!(m >= 40, "{m} matches");
    assert_eq!(r["found"], true);
    assert_eq!(r["geometry"], "homography");
    assert!(r["num_inliers"].as_u64().unwrap() as usize >= m / 2);
    assert_eq!(r["image_size0"], serde_json::json!([600, 400]));
    let e = h_error(&r);
    assert!(e < 3.0, "homography off by {e} px");
    // With both intrinsics: essential, with R and t when found.
    let k = "500,500,300,200";
    let o = run_match(&a, &b, &["--max-keypoints", "256", "--match-threshold", "0", "--k0", k, "--k1", k], &out);
    ok(&o);
    let r = load(&out);
    check_consistent(&r);
    assert_eq!(r["geometry"], "essential");
    assert!(r["found"] == false || (r["R"].is_array() && r["t"].is_array()));
}

#[test]
fn resize_reports_original_image_coordinates() {
    let d = tmpdir("resize");
    let out = d.join("m.json");
    let (a, b) = (fixture("match/coffee_a.jpg"), fixture("match/coffee_b_warped.jpg"));
    let w = descriptor_only_model(&d);
    let o = run_match(
        &a,
        &b,
        &[
            "--weights",
            w.to_str().unwrap(),
            "--max-keypoints",
            "256",
            "--match-threshold",
            "0",
            "--geometry",
            "homography",
            "--threshold",
            "3",
            "--resize",
            "300x200",
        ],
        &out,
    );
    ok(&o);
    let r = load(&out);
    check_consistent(&r);
    assert_eq!(r["image_size0"], serde_json::json!([600, 400]));
    let kp = r["keypoints0"].as_array().unwrap();
    let max_x = kp.iter().map(|p| p[0].as_f64().unwrap()).fold(0.0, f64::max);
    assert!(max_x > 400.0 && max_x < 600.0, "keypoints span up to x = {max_x}: not the original frame");
    // The homography, fitted on reported coordinates, is the original-frame one.
    assert_eq!(r["found"], true);
    let e = h_error(&r);
    assert!(e < 6.0, "homography off by {e} px");
}

fn write_images(d: &Path) -> (PathBuf, PathBuf, PathBuf, PathBuf) {
    let src = image::open(fixture("match/coffee_a.jpg")).unwrap().to_rgb8();
    let crop = image::imageops::crop_imm(&src, 150, 100, 240, 160).to_image();
    let rgba = d.join("crop_rgba.png");
    image::DynamicImage::ImageRgb8(crop.clone()).to_rgba8().save(&rgba).unwrap();
    let g16 = d.join("crop_gray16.png");
    image::DynamicImage::ImageRgb8(crop.clone()).to_luma16().save(&g16).unwrap();
    let gray = d.join("crop_gray8.pgm");
    image::DynamicImage::ImageRgb8(crop.clone()).to_luma8().save(&gray).unwrap();
    let small = d.join("small.jpg");
    image::imageops::crop_imm(&crop, 20, 10, 180, 120).to_image().save(&small).unwrap();
    (rgba, g16, gray, small)
}

#[test]
fn gray_rgba_16_bit_images_and_viz_size() {
    let d = tmpdir("formats");
    let (rgba, g16, gray, small) = write_images(&d);
    let out = d.join("m.json");
    let viz = d.join("m.png");
    let w = descriptor_only_model(&d);
    let flags = [
        "--weights",
        w.to_str().unwrap(),
        "--max-keypoints",
        "128",
        "--match-threshold",
        "0",
        "--viz",
        viz.to_str().unwrap(),
    ];
    ok(&run_match(&rgba, &g16, &flags, &out));
    let r = load(&out);
    let m = check_consistent(&r);
    assert!(m >= 30, "same picture in RGBA and 16-bit grey: {m} matches");
    let png = image::open(&viz).unwrap();
    assert_eq!((png.width(), png.height()), (240 + 240, 160));
    // Grey 8-bit PGM against a smaller JPEG: the viz is padded to the taller image.
    ok(&run_match(&small, &gray, &flags, &out));
    check_consistent(&load(&out));
    let png = image::open(&viz).unwrap();
    assert_eq!((png.width(), png.height()), (180 + 240, 160));
}

#[test]
fn constant_image_gives_a_valid_empty_result() {
    let d = tmpdir("constant");
    let flat = d.join("flat.png");
    image::GrayImage::from_pixel(64, 48, image::Luma([128])).save(&flat).unwrap();
    let out = d.join("m.json");
    let viz = d.join("m.png");
    let o = bin()
        .arg("match")
        .arg(&flat)
        .arg(fixture("match/coffee_a.jpg"))
        .args(["--max-keypoints", "64", "--output"])
        .arg(&out)
        .arg("--viz")
        .arg(&viz)
        .output()
        .unwrap();
    ok(&o);
    let r = load(&out);
    assert_eq!(check_consistent(&r), 0);
    assert_eq!(r["keypoints0"].as_array().unwrap().len(), 0);
    assert_eq!(r["found"], false);
    assert!(r["model"].is_null());
    assert_eq!(image::open(&viz).unwrap().width(), 64 + 600);
    // Both constant.
    let o = run_match(&flat, &flat, &[], &out);
    ok(&o);
    assert_eq!(check_consistent(&load(&out)), 0);
}

#[test]
fn bad_images_are_clear_errors_and_keep_existing_outputs() {
    let d = tmpdir("bad");
    let good = fixture("match/coffee_a.jpg");
    let out = d.join("m.json");
    std::fs::write(&out, b"users data").unwrap();
    let missing = d.join("missing.png");
    fails_naming(&run_match(&missing, &good, &[], &out), "missing.png");
    let empty = d.join("empty.png");
    std::fs::write(&empty, b"").unwrap();
    fails_naming(&run_match(&good, &empty, &[], &out), "empty.png");
    let garbage = d.join("garbage.jpg");
    std::fs::write(&garbage, b"\xff\xd8\xff\xe0 not really a jpeg").unwrap();
    fails_naming(&run_match(&garbage, &good, &[], &out), "garbage.jpg");
    let full = std::fs::read(&good).unwrap();
    let truncated = d.join("truncated.jpg");
    std::fs::write(&truncated, &full[..full.len() / 2]).unwrap();
    fails_naming(&run_match(&good, &truncated, &[], &out), "truncated.jpg");
    let png = std::fs::read(fixture("sift/coffee.png")).unwrap();
    let truncated_png = d.join("truncated.png");
    std::fs::write(&truncated_png, &png[..png.len() / 2]).unwrap();
    fails_naming(&run_match(&truncated_png, &good, &[], &out), "truncated.png");
    let tiny = d.join("tiny.png");
    image::GrayImage::from_raw(1, 1, vec![7]).unwrap().save(&tiny).unwrap();
    fails_naming(&run_match(&tiny, &good, &[], &out), "tiny.png");
    // A resize target below 2×2 is named as the cause, not the file.
    fails_naming(&run_match(&good, &good, &["--resize", "1x5"], &out), "--resize 1x5 makes the image 1×5");
    fails_naming(&run_match(&good, &good, &["--max-pixels", "1000"], &out), "coffee_a.jpg");
    fails_naming(&run_match(&good, &good, &["--geometry", "essential"], &out), "--k0");
    // A malformed value is named as such, even without its partner flag.
    fails_naming(&run_match(&good, &good, &["--k0", "1,1,0"], &out), "expected fx,fy,cx,cy");
    fails_naming(&run_match(&good, &good, &["--k0", "500,500,320,240"], &out), "must be given together");
    assert_eq!(std::fs::read(&out).unwrap(), b"users data", "a failing run must not touch the output");
    // An output that names an input is refused, the input kept.
    let copy = d.join("copy.jpg");
    std::fs::copy(&good, &copy).unwrap();
    fails_naming(&run_match(&copy, &good, &[], &copy), "copy.jpg");
    assert_eq!(std::fs::read(&copy).unwrap(), full);
}

#[test]
fn weights_that_do_not_fit_the_features_are_refused() {
    let d = tmpdir("weights");
    let out = d.join("m.json");
    let good = fixture("match/coffee_a.jpg");
    // D = 32 with scale_rotation side info.
    let w = fixture("matcher/softmax_h2_residual_scale_rotation/model.safetensors");
    let o = run_match(&good, &good, &["--weights", w.to_str().unwrap()], &out);
    fails_naming(&o, "softmax_h2_residual_scale_rotation");
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("D = 32") && err.contains("128"), "{err}");
    // Affine side info (and D = 32).
    let w = fixture("matcher/softmax_h4_offset_affine/model.safetensors");
    let o = run_match(&good, &good, &["--weights", w.to_str().unwrap()], &out);
    fails_naming(&o, "affine");
    // Not a model at all.
    let o = run_match(&good, &good, &["--weights", good.to_str().unwrap()], &out);
    fails_naming(&o, "coffee_a.jpg");
    assert!(!out.exists());
    // The paper-sized fixture model (D = 128, scale_rotation) fits.
    let w = fixture("matcher/paper_d128_h4_scale_rotation/model.safetensors");
    let o = run_match(&good, &good, &["--weights", w.to_str().unwrap(), "--max-keypoints", "64"], &out);
    ok(&o);
    check_consistent(&load(&out));
}
