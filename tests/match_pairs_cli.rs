//! `openglue match-pairs` through the built binary: a small batch, resuming, failing pairs,
//! the MegaDepth format with metrics (and EXIF-style rotations), malformed lines, and thread-count
//! independence. Match quality is asserted with the descriptor-only variant of the default model
//! (see tests/match_common), the embedded model being still in training.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use serde_json::Value;

mod match_common;
use match_common::{descriptor_only_model, fixture};

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_openglue"))
}

fn tmpdir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("openglue-pairs-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(d.join("img")).unwrap();
    d
}

/// Three overlapping 200×150 crops of the coffee photo: a.png, sub/b.jpg, c.png.
fn write_crops(img: &Path) {
    let src = image::open(fixture("match/coffee_a.jpg")).unwrap().to_rgb8();
    std::fs::create_dir_all(img.join("sub")).unwrap();
    image::imageops::crop_imm(&src, 150, 100, 200, 150).to_image().save(img.join("a.png")).unwrap();
    image::imageops::crop_imm(&src, 180, 120, 200, 150).to_image().save(img.join("sub/b.jpg")).unwrap();
    image::imageops::crop_imm(&src, 130, 90, 200, 150).to_image().save(img.join("c.png")).unwrap();
}

fn run(d: &Path, pairs: &str, extra: &[&str]) -> Output {
    let pf = d.join("pairs.txt");
    std::fs::write(&pf, pairs).unwrap();
    bin()
        .arg("match-pairs")
        .arg(&pf)
        .arg("--image-dir")
        .arg(d.join("img"))
        .arg("--output")
        .arg(d.join("out"))
        .args(if extra.contains(&"--max-keypoints") { &[][..] } else { &["--max-keypoints", "128"][..] })
        .args(["--match-threshold", "0"])
        .args(extra)
        .output()
        .unwrap()
}

fn summary(d: &Path) -> Value {
    serde_json::from_slice(&std::fs::read(d.join("out/summary.json")).unwrap()).unwrap()
}

fn pair_outputs(d: &Path) -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(d.join("out"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "json") && !p.ends_with("summary.json"))
        .collect();
    v.sort();
    v
}

fn ok(o: &Output) {
    assert!(o.status.success(), "exit {:?}: {}", o.status, String::from_utf8_lossy(&o.stderr));
}

const BATCH: &str = "# three pairs\na.png sub/b.jpg\n\nsub/b.jpg c.png\n   \na.png c.png\n";

#[test]
fn batch_completes_and_resumes() {
    let d = tmpdir("batch");
    write_crops(&d.join("img"));
    let w = descriptor_only_model(&d);
    let w = w.to_str().unwrap();
    let o = run(&d, BATCH, &["--weights", w]);
    ok(&o);
    let s = summary(&d);
    assert_eq!((s["pairs"].as_u64(), s["matched"].as_u64(), s["failed"].as_u64()), (Some(3), Some(3), Some(0)));
    assert_eq!(s["images_extracted"], 3);
    assert!(s["metrics"].is_null());
    let outs = pair_outputs(&d);
    assert_eq!(outs.len(), 3);
    for p in &outs {
        let r: Value = serde_json::from_slice(&std::fs::read(p).unwrap()).unwrap();
        let m = r["matches"].as_array().unwrap();
        assert!(m.len() >= 20, "{}: {} matches", p.display(), m.len());
        assert_eq!(r["inliers"].as_array().unwrap().len(), m.len());
        assert_eq!(r["geometry"], "fundamental");
    }
    assert_eq!(std::fs::read_dir(d.join("out/features")).unwrap().count(), 3, "one cache entry per image");
    let mtimes: Vec<_> = outs.iter().map(|p| std::fs::metadata(p).unwrap().modified().unwrap()).collect();

    // Again: every pair is skipped, nothing extracted, outputs untouched.
    let o = run(&d, BATCH, &["--weights", w]);
    ok(&o);
    let s = summary(&d);
    assert_eq!((s["matched"].as_u64(), s["skipped"].as_u64()), (Some(0), Some(3)));
    assert_eq!(s["images_extracted"], 0);
    let again: Vec<_> = outs.iter().map(|p| std::fs::metadata(p).unwrap().modified().unwrap()).collect();
    assert_eq!(mtimes, again);

    // A removed output is redone from cached features.
    std::fs::remove_file(&outs[0]).unwrap();
    let o = run(&d, BATCH, &["--weights", w]);
    ok(&o);
    let s = summary(&d);
    assert_eq!((s["matched"].as_u64(), s["skipped"].as_u64()), (Some(1), Some(2)));
    assert_eq!((s["images_extracted"].as_u64(), s["images_from_cache"].as_u64()), (Some(0), Some(2)));

    // Other extraction settings: new cache entries, every pair redone.
    let o = run(&d, BATCH, &["--weights", w, "--max-keypoints", "100"]);
    ok(&o);
    let s = summary(&d);
    assert_eq!((s["matched"].as_u64(), s["images_extracted"].as_u64()), (Some(3), Some(3)));
    assert_eq!(std::fs::read_dir(d.join("out/features")).unwrap().count(), 6);
}

#[test]
fn failing_pairs_are_reported_and_the_rest_done() {
    let d = tmpdir("failing");
    write_crops(&d.join("img"));
    std::fs::write(d.join("img/corrupt.png"), b"\x89PNG\r\n\x1a\n garbage").unwrap();
    let pairs = "a.png sub/b.jpg\nmissing.png c.png\nsub/b.jpg c.png\ncorrupt.png a.png\n";
    let o = run(&d, pairs, &[]);
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!err.contains("panicked"), "{err}");
    assert!(err.contains("missing.png") && err.contains("line 2"), "{err}");
    assert!(err.contains("corrupt.png") && err.contains("line 4"), "{err}");
    let s = summary(&d);
    assert_eq!((s["matched"].as_u64(), s["failed"].as_u64()), (Some(2), Some(2)));
    let f = s["failures"].as_array().unwrap();
    assert_eq!(f[0]["line"], 2);
    assert_eq!(f[0]["image0"], "missing.png");
    assert!(f[0]["error"].as_str().unwrap().contains("missing.png"));
    assert_eq!(f[1]["line"], 4);
    assert_eq!(pair_outputs(&d).len(), 2);
    // No temporary files left behind.
    for e in std::fs::read_dir(d.join("out")).unwrap() {
        assert!(!e.unwrap().file_name().to_string_lossy().contains(".tmp"));
    }
}

/// The motorcycle stereo pair (rectified: R = I, t = (−baseline, 0, 0)) with skimage's calibration.
fn megadepth_line(rot0: u8, rot1: u8) -> String {
    let k0 = "994.978 0 311.193 0 994.978 254.877 0 0 1";
    let k1 = "994.978 0 342.279 0 994.978 254.877 0 0 1";
    let t = "1 0 0 -0.193 0 1 0 0 0 0 1 0 0 0 0 1";
    format!("left.jpg right.jpg {rot0} {rot1} {k0} {k1} {t} 0.5\n")
}

#[test]
fn megadepth_format_gives_metrics() {
    let d = tmpdir("megadepth");
    std::fs::copy(fixture("match/motorcycle_left.jpg"), d.join("img/left.jpg")).unwrap();
    std::fs::copy(fixture("match/motorcycle_right.jpg"), d.join("img/right.jpg")).unwrap();
    let pairs = format!("{}{}", megadepth_line(0, 0), megadepth_line(0, 1));
    let w = descriptor_only_model(&d);
    let flags = ["--weights", w.to_str().unwrap(), "--resize", "370x250", "--max-keypoints", "256"];
    let o = run(&d, &pairs, &flags);
    ok(&o);
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(stdout.contains("precision") && stdout.contains("AUC"), "{stdout}");
    let s = summary(&d);
    let m = &s["metrics"];
    assert_eq!(m["pairs_evaluated"], 2);
    let p = m["precision"].as_f64().unwrap();
    assert!(p > 0.5, "precision {p}");
    assert!(m["matching_score"].as_f64().unwrap() > 0.0);
    for k in ["5", "10", "20"] {
        let a = m["pose_auc"][k].as_f64().unwrap();
        assert!((0.0..=1.0).contains(&a), "AUC@{k} = {a}");
    }
    assert!(m["pose_auc"]["20"].as_f64().unwrap() > 0.5, "{m}");
    // Resuming with K and T in the settings: both pairs skipped, the same metrics from their outputs.
    let o = run(&d, &pairs, &flags);
    ok(&o);
    let s2 = summary(&d);
    assert_eq!((s2["skipped"].as_u64(), s2["matched"].as_u64()), (Some(2), Some(0)));
    assert_eq!(s2["metrics"], s["metrics"]);
    let outs = pair_outputs(&d);
    assert_eq!(outs.len(), 2, "the rotated pair is a pair of its own");
    for p in outs {
        let r: Value = serde_json::from_slice(&std::fs::read(&p).unwrap()).unwrap();
        assert_eq!(r["geometry"], "essential");
        assert_eq!(r["image_size1"], serde_json::json!([741, 500]));
        // Original-frame keypoints even for the rotated image.
        for kp in r["keypoints1"].as_array().unwrap() {
            let (x, y) = (kp[0].as_f64().unwrap(), kp[1].as_f64().unwrap());
            assert!((-0.5..741.0).contains(&x) && (-0.5..500.0).contains(&y), "{x}, {y}");
        }
    }
}

#[test]
fn malformed_lines_are_errors_with_their_number() {
    let d = tmpdir("malformed");
    write_crops(&d.join("img"));
    for (text, needle) in [
        ("a.png sub/b.jpg\n# fine\na.png\n", "line 3"),
        ("a.png sub/b.jpg x y z\n", "line 1"),
        ("\n\na.png c.png 0 0 1 0 0 0 1 0 0 0 1 1 0 0 0 1 0 0 0 nan 1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1\n", "line 3"),
        ("a.png c.png 5 0 1 0 0 0 1 0 0 0 1 1 0 0 0 1 0 0 0 1 1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1\n", "rotation"),
        ("a.png c.png 0 0 0 0 0 0 0 0 0 0 0 1 0 0 0 1 0 0 0 1 1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1\n", "singular"),
    ] {
        let o = run(&d, text, &[]);
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success(), "{text}");
        assert!(err.contains("pairs.txt") && err.contains(needle), "'{needle}' not in: {err}");
        assert!(!err.contains("panicked"));
    }
    let o = run(&d, "a.png c.png\n", &["--geometry", "essential"]);
    assert!(!o.status.success() && String::from_utf8_lossy(&o.stderr).contains("line 1"));
}

#[test]
fn outputs_do_not_depend_on_the_thread_count() {
    let mut results = Vec::new();
    for threads in ["1", "2"] {
        let d = tmpdir(&format!("threads{threads}"));
        write_crops(&d.join("img"));
        let pf = d.join("pairs.txt");
        std::fs::write(&pf, BATCH).unwrap();
        let o = bin()
            .env("RAYON_NUM_THREADS", threads)
            .arg("match-pairs")
            .arg(&pf)
            .arg("--image-dir")
            .arg(d.join("img"))
            .arg("--output")
            .arg(d.join("out"))
            .args(["--max-keypoints", "128", "--match-threshold", "0"])
            .output()
            .unwrap();
        ok(&o);
        let mut v = Vec::new();
        for p in pair_outputs(&d) {
            let mut r: Value = serde_json::from_slice(&std::fs::read(&p).unwrap()).unwrap();
            r.as_object_mut().unwrap().remove("seconds");
            v.push((p.file_name().unwrap().to_owned(), r));
        }
        results.push(v);
    }
    assert_eq!(results[0], results[1]);
}
