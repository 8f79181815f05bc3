//! `openglue extract` and image decoding: formats (PNG grey/RGB/RGBA/16-bit, PGM, TIFF, JPEG), the
//! grey conversion against cv2, and clear errors (non-zero exit, message naming the file).

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use openglue::core::image::resize_bilinear;
use openglue::features::sift::{sift_opencv, SiftOpencvConfig};
use openglue::features::Features;
use openglue::io::image::decode_gray_opencv;
use openglue::GrayImage;

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_openglue"))
}

fn fixture(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/sift").join(name)
}

fn tmpdir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("openglue-extract-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn extract(image: &Path, extra: &[&str], output: &Path) -> Output {
    bin()
        .arg("extract")
        .arg(image)
        .args(["--features", "sift-opencv"])
        .args(extra)
        .arg("--output")
        .arg(output)
        .output()
        .unwrap()
}

fn decode(path: &Path) -> GrayImage {
    decode_gray_opencv(&std::fs::read(path).unwrap(), &path.display().to_string(), u64::MAX).unwrap()
}

fn load(path: &Path) -> Features {
    Features::from_safetensors(&std::fs::read(path).unwrap(), "out").unwrap()
}

#[test]
fn extract_writes_the_library_result() {
    let d = tmpdir("basic");
    let out = d.join("f.safetensors");
    let o = extract(&fixture("coffee.png"), &[], &out);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let f = load(&out);
    let lib = sift_opencv(&decode(&fixture("coffee.png")), &SiftOpencvConfig::default()).unwrap();
    assert_eq!(f, lib);
    assert_eq!(f.len(), 2048);
    assert_eq!(f.descriptor_dim, 128);
    assert_eq!(f.image_size, [600, 400]);
    // RootSIFT: unit L2 norm.
    for i in 0..f.len() {
        let n: f32 = f.descriptor(i).iter().map(|v| v * v).sum();
        assert!((n - 1.0).abs() < 1e-4);
    }
    // Flags reach the pipeline.
    let o = extract(&fixture("coffee.png"), &["--max-keypoints", "100", "--nms-diameter", "0"], &out);
    assert!(o.status.success());
    let f = load(&out);
    let lib = sift_opencv(
        &decode(&fixture("coffee.png")),
        &SiftOpencvConfig { max_keypoints: 100, nms_diameter: 0.0, rootsift: true },
    )
    .unwrap();
    assert_eq!(f, lib);
    assert_eq!(f.len(), 100);
    let o = extract(&fixture("coffee.png"), &["--resize", "300x200"], &out);
    assert!(o.status.success());
    assert_eq!(load(&out).image_size, [300, 200]);
}

#[test]
fn grey_conversion_matches_cv2_for_8_and_16_bit_rgb() {
    for name in ["coffee_rgb8", "coffee_rgb16"] {
        let ours = decode(&fixture(&format!("{name}.png")));
        let cv = decode(&fixture(&format!("{name}_cv2gray.png")));
        assert_eq!((ours.width, ours.height), (200, 150));
        let differ = ours.pixels.iter().zip(&cv.pixels).filter(|(a, b)| a != b).count();
        assert_eq!(differ, 0, "{name}: {differ} pixels differ from cv2");
    }
}

#[test]
fn all_formats_give_the_same_grey_levels() {
    let d = tmpdir("formats");
    let g = decode(&fixture("coffee_rgb8_cv2gray.png"));
    let (w, h) = (g.width as u32, g.height as u32);
    let l8: Vec<u8> = g.pixels.iter().map(|&v| v as u8).collect();
    let gray8 = image::GrayImage::from_raw(w, h, l8.clone()).unwrap();
    let rgb = image::RgbImage::from_fn(w, h, |x, y| {
        let v = l8[(y * w + x) as usize];
        image::Rgb([v, v, v])
    });
    let rgba = image::RgbaImage::from_fn(w, h, |x, y| {
        let v = l8[(y * w + x) as usize];
        image::Rgba([v, v, v, 17])
    });
    let g16 = image::ImageBuffer::<image::Luma<u16>, Vec<u16>>::from_fn(w, h, |x, y| {
        image::Luma([l8[(y * w + x) as usize] as u16 * 256 + 255])
    });
    gray8.save(d.join("g.pgm")).unwrap();
    gray8.save(d.join("g.tiff")).unwrap();
    rgb.save(d.join("rgb.png")).unwrap();
    rgba.save(d.join("rgba.png")).unwrap();
    g16.save(d.join("g16.png")).unwrap();
    g16.save(d.join("g16.tiff")).unwrap();
    for f in ["g.pgm", "g.tiff", "rgb.png", "rgba.png", "g16.png", "g16.tiff"] {
        assert!(decode(&d.join(f)) == g, "{f} decodes to different grey levels");
    }
    // JPEG is lossy: decodes to the right size, and the CLI accepts it.
    gray8.save(d.join("g.jpg")).unwrap();
    let j = decode(&d.join("g.jpg"));
    assert_eq!((j.width, j.height), (200, 150));
    let o = extract(&d.join("g.jpg"), &[], &d.join("j.safetensors"));
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
}

#[test]
fn resize_is_identity_at_the_same_size_and_averages_when_halving() {
    let g = decode(&fixture("coffee_rgb8_cv2gray.png"));
    assert_eq!(resize_bilinear(&g, g.width, g.height).unwrap(), g);
    let small = GrayImage { width: 2, height: 1, pixels: vec![10.0, 21.0] };
    // Halving: the sample at (0.5, ·) averages the two pixels; 15.5 rounds half to even → 16.
    assert_eq!(resize_bilinear(&small, 1, 1).unwrap().pixels, vec![16.0]);
    assert!(resize_bilinear(&small, 0, 1).is_err());
}

fn assert_fails_naming(o: &Output, what: &str, code: i32) {
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(code), "stderr: {err}");
    assert!(err.contains(what), "stderr does not name '{what}': {err}");
}

#[test]
fn bad_images_are_clear_errors_naming_the_file() {
    let d = tmpdir("bad");
    let out = d.join("o.safetensors");
    let missing = d.join("missing.png");
    assert_fails_naming(&extract(&missing, &[], &out), "missing.png", 1);
    let empty = d.join("empty.png");
    std::fs::write(&empty, b"").unwrap();
    assert_fails_naming(&extract(&empty, &[], &out), "empty.png", 1);
    let garbage = d.join("garbage.png");
    std::fs::write(&garbage, b"this is not an image at all").unwrap();
    assert_fails_naming(&extract(&garbage, &[], &out), "garbage.png", 1);
    let full = std::fs::read(fixture("coffee.png")).unwrap();
    let truncated = d.join("truncated.png");
    std::fs::write(&truncated, &full[..full.len() / 2]).unwrap();
    assert_fails_naming(&extract(&truncated, &[], &out), "truncated.png", 1);
    let header_only = d.join("header.png");
    std::fs::write(&header_only, &full[..20]).unwrap();
    assert_fails_naming(&extract(&header_only, &[], &out), "header.png", 1);
    // Oversized (limit from the header, before decoding).
    let o = extract(&fixture("coffee.png"), &["--max-pixels", "1000"], &out);
    assert_fails_naming(&o, "coffee.png", 1);
    assert!(String::from_utf8_lossy(&o.stderr).contains("240000 pixels"));
    let o = extract(&fixture("coffee.png"), &["--resize", "5000x5000", "--max-pixels", "1000000"], &out);
    assert_fails_naming(&o, "--max-pixels", 1);
    assert!(!out.exists(), "no output after failures");
    // 1×1 image: too small for SIFT.
    let tiny = d.join("tiny.png");
    image::GrayImage::from_raw(1, 1, vec![7]).unwrap().save(&tiny).unwrap();
    assert_fails_naming(&extract(&tiny, &[], &out), "tiny.png", 1);
    // Output naming the input is refused.
    let copy = d.join("copy.png");
    std::fs::copy(fixture("coffee.png"), &copy).unwrap();
    assert_fails_naming(&extract(&copy, &[], &copy), "copy.png", 1);
    assert_eq!(std::fs::read(&copy).unwrap(), full);
}

#[test]
fn usage_errors() {
    let d = tmpdir("usage");
    let out = d.join("o.safetensors");
    let o = bin()
        .arg("extract")
        .arg(fixture("coffee.png"))
        .args(["--features", "sift-kornia", "--output"])
        .arg(&out)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let f = Features::from_safetensors(&std::fs::read(&out).unwrap(), "o").unwrap();
    assert!(f.len() > 500 && f.descriptor_dim == 128, "{} sift-kornia keypoints", f.len());
    let o =
        bin().arg("extract").arg(fixture("coffee.png")).args(["--features", "surf", "-o"]).arg(&out).output().unwrap();
    assert_fails_naming(&o, "surf", 2);
    let o = extract(&fixture("coffee.png"), &["--resize", "640by480"], &out);
    assert_fails_naming(&o, "640by480", 2);
    let o = extract(&fixture("coffee.png"), &["--resize", "0x480"], &out);
    assert_fails_naming(&o, "0x480", 2);
}

#[test]
fn library_errors_instead_of_panics() {
    let bad = GrayImage { width: 3, height: 3, pixels: vec![0.0; 8] };
    assert!(sift_opencv(&bad, &SiftOpencvConfig::default()).is_err());
    let nan = GrayImage { width: 2, height: 2, pixels: vec![0.0, f32::NAN, 0.0, 0.0] };
    assert!(sift_opencv(&nan, &SiftOpencvConfig::default()).is_err());
    let empty = GrayImage { width: 0, height: 0, pixels: vec![] };
    assert!(sift_opencv(&empty, &SiftOpencvConfig::default()).is_err());
    // Tiny and flat images give no keypoints rather than failing.
    for (w, h) in [(1, 1), (2, 2), (7, 3), (16, 16)] {
        let flat = GrayImage { width: w, height: h, pixels: vec![128.0; w * h] };
        assert_eq!(sift_opencv(&flat, &SiftOpencvConfig::default()).unwrap().len(), 0, "{w}×{h}");
    }
}

/// The vectorised sample loops (`src/core/simd.rs`) give the same bits at every instruction-set level:
/// `OPENGLUE_SIMD=baseline` / `avx2` force the narrower builds of the same code.
#[test]
fn extraction_is_bit_identical_at_every_simd_level() {
    let d = tmpdir("simd");
    for features in ["sift-opencv", "sift-kornia"] {
        let mut outputs = Vec::new();
        for level in ["baseline", "avx2", "native"] {
            let out = d.join(format!("{features}-{level}.safetensors"));
            let o = bin()
                .arg("extract")
                .arg(fixture("coffee.png"))
                .args(["--features", features, "--output"])
                .arg(&out)
                .env("OPENGLUE_SIMD", level)
                .output()
                .unwrap();
            assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
            outputs.push(std::fs::read(&out).unwrap());
        }
        assert!(outputs.iter().all(|o| *o == outputs[0]), "{features}: output depends on OPENGLUE_SIMD");
    }
}
