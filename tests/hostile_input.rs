//! Hostile inputs to the library: every one is refused with an error that names the file, tensor,
//! setting or line, or computed correctly — never a panic, a hang or a silent NaN. Each input is
//! built here, in the test.

use openglue::core::rng::SplitMix64;
use openglue::features::{Features, SideInfoMethod};
use openglue::nn::weights::random::random_state_dict;
use openglue::nn::weights::{load_weights, save_safetensors};
use openglue::nn::{ConfigHints, MatcherConfig, OpenGlue};
use openglue::pipeline::pairs::parse_pairs;
use openglue::pipeline::parse_intrinsics;

/// A small matcher (D = 16, 2 stages) with random weights, so that the tests stay fast.
fn small_config() -> MatcherConfig {
    let mut c = MatcherConfig::paper_default(16, SideInfoMethod::ScaleRotation);
    c.num_stages = 2;
    c.encoder_hidden = vec![8, 16];
    c
}

fn small_model_bytes(config: &MatcherConfig) -> Vec<u8> {
    save_safetensors(&random_state_dict(config, 7), config).unwrap()
}

fn features(n: usize, d: usize, seed: u64) -> Features {
    let mut rng = SplitMix64(seed);
    let mut u = move || rng.uniform() as f32;
    let keypoints: Vec<[f32; 2]> = (0..n).map(|_| [u() * 639.0, u() * 479.0]).collect();
    let lafs = keypoints
        .iter()
        .map(|&[x, y]| {
            let (s, a) = (2.0 + 10.0 * u(), u() * 6.0);
            [[s * a.cos(), -s * a.sin(), x], [s * a.sin(), s * a.cos(), y]]
        })
        .collect();
    Features {
        keypoints,
        lafs,
        responses: (0..n).map(|_| u() * 0.1).collect(),
        descriptors: (0..n * d).map(|_| u() * 0.3).collect(),
        descriptor_dim: d,
        image_size: [640, 480],
    }
}

fn error_text<T>(r: openglue::Result<T>) -> String {
    match r {
        Ok(_) => panic!("hostile input must be refused"),
        Err(e) => e.to_string(),
    }
}

/// A change to a stored config.
type ConfigEdit = Box<dyn Fn(&mut MatcherConfig)>;

/// The stored config with one field replaced, saved back with the same tensors.
fn with_stored(edit: impl Fn(&mut MatcherConfig)) -> Vec<u8> {
    let config = small_config();
    let w = load_weights(&small_model_bytes(&config), "m.safetensors").unwrap();
    let mut stored = w.config.unwrap();
    edit(&mut stored);
    save_safetensors(&w.state_dict, &stored).unwrap()
}

#[test]
fn stored_sinkhorn_settings_out_of_range_are_refused_before_any_work() {
    let cases: [(&str, ConfigEdit); 6] = [
        ("sinkhorn_iters = 0", Box::new(|c| c.sinkhorn_iters = 0)),
        ("sinkhorn_iters = 1000000000", Box::new(|c| c.sinkhorn_iters = 1_000_000_000)),
        ("sinkhorn_reg = 0", Box::new(|c| c.sinkhorn_reg = 0.0)),
        ("sinkhorn_reg = -1", Box::new(|c| c.sinkhorn_reg = -1.0)),
        ("match_threshold = 2", Box::new(|c| c.match_threshold = 2.0)),
        ("match_threshold = -1", Box::new(|c| c.match_threshold = -1.0)),
    ];
    for (expected, edit) in cases {
        let e = error_text(OpenGlue::<f32>::from_bytes(&with_stored(edit), "m.safetensors", &ConfigHints::default()));
        assert!(e.contains("m.safetensors") && e.contains("stored config") && e.contains(expected), "{e}");
    }
    // In range, the stored values are used.
    let m = OpenGlue::<f32>::from_bytes(&with_stored(|c| c.sinkhorn_iters = 7), "m", &ConfigHints::default()).unwrap();
    assert_eq!(m.config.sinkhorn_iters, 7);
}

#[test]
fn requested_settings_out_of_range_are_refused() {
    let bytes = small_model_bytes(&small_config());
    for t in [f64::NAN, f64::INFINITY, 2.0, -1.0] {
        let hints = ConfigHints { match_threshold: Some(t), ..Default::default() };
        let e = error_text(OpenGlue::<f32>::from_bytes(&bytes, "m", &hints));
        assert!(e.contains("match_threshold"), "{e}");
    }
    let hints = ConfigHints { sinkhorn_iters: Some(0), ..Default::default() };
    assert!(error_text(OpenGlue::<f32>::from_bytes(&bytes, "m", &hints)).contains("sinkhorn_iters = 0"));
    let hints = ConfigHints { num_heads: Some(0), ..Default::default() };
    let e = error_text(OpenGlue::<f32>::from_bytes(&bytes, "m.safetensors", &hints));
    assert!(
        e.contains("m.safetensors")
            && e.contains("0 attention heads (requested, e.g. with --heads)")
            && e.contains("D = 16"),
        "{e}"
    );
    // A config built in code is checked too.
    let config = MatcherConfig { sinkhorn_reg: f64::NAN, ..small_config() };
    let e = error_text(OpenGlue::<f32>::from_state_dict(&random_state_dict(&small_config(), 1), config));
    assert!(e.contains("sinkhorn_reg = NaN"), "{e}");
}

#[test]
fn a_stored_config_contradicting_the_tensors_is_refused() {
    let cases: [(&str, ConfigEdit); 3] = [
        ("side_info = none but the tensors imply scale_rotation", Box::new(|c| c.side_info = SideInfoMethod::None)),
        ("residual = false but the tensors imply true", Box::new(|c| c.residual = false)),
        ("encoder_hidden = [1, 2] but the tensors imply [8, 16]", Box::new(|c| c.encoder_hidden = vec![1, 2])),
    ];
    for (expected, edit) in cases {
        let e = error_text(OpenGlue::<f32>::from_bytes(&with_stored(edit), "m.safetensors", &ConfigHints::default()));
        assert!(e.contains("m.safetensors") && e.contains(expected), "{e}");
    }
}

/// The state dict with one value of `key` replaced, saved with the config.
fn with_weight(key: &str, value: f64) -> Vec<u8> {
    let config = small_config();
    let mut sd = random_state_dict(&config, 7);
    sd.tensors.get_mut(key).unwrap().data[0] = value;
    save_safetensors(&sd, &config).unwrap()
}

#[test]
fn non_finite_or_absurd_weights_are_refused_naming_the_tensor() {
    for (key, v, expected) in [
        ("dustbin_score", f64::INFINITY, "tensor 'dustbin_score' holds inf"),
        ("dustbin_score", 1e30, "tensor 'dustbin_score' is 1"),
        ("mix_coefs", f64::INFINITY, "tensor 'mix_coefs' holds inf"),
        ("mix_coefs", f64::NAN, "tensor 'mix_coefs' holds NaN"),
        ("linear_proj.weight", f64::NEG_INFINITY, "tensor 'linear_proj.weight' holds -inf"),
    ] {
        let e = error_text(OpenGlue::<f32>::from_bytes(&with_weight(key, v), "w.safetensors", &ConfigHints::default()));
        assert!(e.contains("w.safetensors") && e.contains(expected), "{key} = {v}: {e}");
    }
}

#[test]
fn huge_but_finite_mixing_coefficients_are_computed_exactly() {
    // sigmoid(±1e30) is exactly 1 or 0 in f32 and f64: a legitimate (if odd) model.
    let m = OpenGlue::<f32>::from_bytes(&with_weight("mix_coefs", 1e30), "w", &ConfigHints::default()).unwrap();
    assert_eq!(m.mix_alpha.as_ref().unwrap()[0], 1.0);
    let la = m.log_assignment(&features(30, 16, 1), &features(25, 16, 2)).unwrap();
    assert!(la.iter().all(|v| v.is_finite()));
}

#[test]
fn inputs_beyond_the_documented_ranges_are_refused_naming_the_tensor_and_keypoint() {
    let bytes = small_model_bytes(&small_config());
    let m32 = OpenGlue::<f32>::from_bytes(&bytes, "w", &ConfigHints::default()).unwrap();
    let (f0, f1) = (features(40, 16, 3), features(35, 16, 4));
    assert!(m32.log_assignment(&f0, &f1).unwrap().iter().all(|v| v.is_finite()));

    let mut huge_desc = f0.clone();
    huge_desc.descriptors[16 * 5 + 3] = 1e20;
    let mut huge_resp = f0.clone();
    huge_resp.responses[7] = 1e20;
    let mut far_xy = f0.clone();
    far_xy.keypoints[2][0] = 1e25;
    let mut far_laf = f0.clone();
    far_laf.lafs[4][1][2] = -1e4;
    let mut huge_shape = f0.clone();
    huge_shape.lafs[6][0][0] = 1e9;
    for (what, f) in [
        ("descriptors value #83 (keypoint 5) is 100000000000000000000", &huge_desc),
        ("responses value #7 (keypoint 7) is 100000000000000000000", &huge_resp),
        ("keypoint 2 is at (10000000000000000000000000,", &far_xy),
        ("LAF centre", &far_laf),
        ("LAF 6 has the shape entry 1000000000", &huge_shape),
    ] {
        let e = error_text(m32.match_features(f, &f1));
        assert!(e.contains("image 0") && e.contains(what), "{e}");
        // The features file reader refuses it, naming the file.
        let bytes = f.to_safetensors(None).unwrap();
        let e = error_text(Features::from_safetensors(&bytes, "f.safetensors"));
        assert!(e.contains("f.safetensors") && e.contains(what), "{e}");
    }
    // At the documented limits the values are accepted and the result is finite.
    let mut at_limit = f0.clone();
    at_limit.descriptors[0] = openglue::features::file::MAX_FEATURE_VALUE;
    at_limit.keypoints[0] = [-640.0, 960.0];
    assert!(m32.log_assignment(&at_limit, &f1).unwrap().iter().all(|v| v.is_finite()));
}

#[test]
fn an_overflowing_forward_pass_is_an_error_not_nan_scores() {
    // Finite weights so large that the f32 dot products overflow: the error says so.
    let config = small_config();
    let mut sd = random_state_dict(&config, 7);
    for v in &mut sd.tensors.get_mut("linear_proj.weight").unwrap().data {
        *v *= 1e25;
    }
    let bytes = save_safetensors(&sd, &config).unwrap();
    let m = OpenGlue::<f32>::from_bytes(&bytes, "w", &ConfigHints::default()).unwrap();
    let e = error_text(m.match_features(&features(40, 16, 3), &features(35, 16, 4)));
    assert!(e.contains("f32 arithmetic overflowed") && e.contains("descriptor values up to"), "{e}");
    // f64 holds them.
    let m = OpenGlue::<f64>::from_bytes(&bytes, "w", &ConfigHints::default()).unwrap();
    assert!(m.log_assignment(&features(40, 16, 3), &features(35, 16, 4)).unwrap().iter().all(|v| v.is_finite()));
}

#[test]
fn intrinsics_flags_name_the_flag_and_the_value() {
    for (s, expected) in [
        ("-800,800,320,240", "fx = -800 must be positive"),
        ("800,0,320,240", "fy = 0 must be positive"),
        ("1e300,800,320,240", "fx = 1e300 px is beyond"),
        ("800,800,nan,240", "cx = NaN is not a finite number"),
        ("800,800,320", "expected fx,fy,cx,cy"),
    ] {
        let e = error_text(parse_intrinsics(s, "--k0"));
        assert!(e.contains("--k0") && e.contains(expected), "{s}: {e}");
    }
    let long = "1,".repeat(10_000);
    let e = error_text(parse_intrinsics(&long, "--k1"));
    assert!(e.len() < 300, "a long value is shortened in the message: {} bytes", e.len());
    assert!(parse_intrinsics("800, 800, 320, 240", "--k0").is_ok());
}

/// A MegaDepth-format pairs line with the given K_A focal length and T_AB.
fn pairs_line(fx: f64, t: [f64; 16]) -> String {
    let k = |f: f64| format!("{f} 0 320 0 {f} 240 0 0 1");
    let t: Vec<String> = t.iter().map(|v| v.to_string()).collect();
    format!("a.jpg b.jpg 0 0 {} {} {}\n", k(fx), k(500.0), t.join(" "))
}

const RIGID: [f64; 16] = [1., 0., 0., 0.5, 0., 1., 0., 0., 0., 0., 1., 0.1, 0., 0., 0., 1.];

#[test]
fn pairs_with_impossible_ground_truth_are_refused_naming_the_line() {
    assert!(parse_pairs(&pairs_line(500.0, RIGID), "p.txt").is_ok());
    let mut scaled = RIGID;
    scaled[0] = 2.0;
    let mut reflected = RIGID;
    reflected[10] = -1.0;
    let mut no_translation = RIGID;
    no_translation[3] = 0.0;
    no_translation[11] = 0.0;
    for (line, expected) in [
        (pairs_line(-500.0, RIGID), "K_A: the focal length fx = -500 must be positive"),
        (pairs_line(500.0, [0.0; 16]), "T_AB: the last row is [0.0, 0.0, 0.0, 0.0]"),
        (pairs_line(500.0, scaled), "T_AB: R = T[:3, :3]"),
        (pairs_line(500.0, reflected), "is a reflection"),
        (pairs_line(500.0, no_translation), "the translation t = T[:3, 3] is zero"),
    ] {
        let text = format!("# header\n{}{line}", pairs_line(500.0, RIGID));
        let e = error_text(parse_pairs(&text, "p.txt"));
        assert!(e.contains("p.txt: line 3") && e.contains(expected), "{e}");
    }
}

#[test]
fn out_of_range_flags_are_usage_errors_naming_the_flag() {
    let fixtures = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/match");
    let (a, b) = (fixtures.join("motorcycle_left.jpg"), fixtures.join("motorcycle_right.jpg"));
    let run = |extra: &[&str]| {
        let o = std::process::Command::new(env!("CARGO_BIN_EXE_openglue"))
            .arg("match")
            .args([&a, &b])
            .args(["-o", "unused.json"])
            .args(extra)
            .output()
            .unwrap();
        (o.status.code(), String::from_utf8_lossy(&o.stderr).into_owned())
    };
    for t in ["NaN", "inf", "2", "-1"] {
        let (code, err) = run(&["--match-threshold", t]);
        assert_eq!(code, Some(2), "{err}");
        assert!(err.contains("--match-threshold") && err.contains("from 0 to 1"), "{err}");
    }
    // A negative focal length is a value, not a flag: the error is about the value.
    let (code, err) = run(&["--k0", "-800,800,320,240", "--k1", "800,800,320,240"]);
    assert_eq!(code, Some(1), "{err}");
    assert!(err.contains("--k0") && err.contains("fx = -800 must be positive") && !err.contains("'--'"), "{err}");
    let (code, err) = run(&["--k0", "800,800,320,240", "--k1", "1e300,800,320,240"]);
    assert_eq!(code, Some(1), "{err}");
    assert!(err.contains("--k1") && err.contains("fx = 1e300 px"), "{err}");
    assert!(!std::path::Path::new("unused.json").exists());
}

#[test]
fn a_flipped_bit_in_a_torch_checkpoint_is_a_crc_error() {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/weights/state_dict.pth");
    let bytes = std::fs::read(path).unwrap();
    assert!(openglue::io::torch::read_torch_checkpoint(&bytes, "w.pth").is_ok());
    // A byte in the middle of the file lies in a tensor's data (the pickle and the directory are small).
    let mut corrupt = bytes.clone();
    corrupt[bytes.len() / 2] ^= 0x10;
    let e = error_text(openglue::io::torch::read_torch_checkpoint(&corrupt, "w.pth"));
    assert!(e.contains("w.pth") && e.contains("CRC-32 mismatch") && e.contains("corrupt"), "{e}");
}

#[test]
fn safetensors_layout_errors_name_the_tensor() {
    use openglue::io::safetensors::{read_safetensors, write_safetensors, OwnedTensor};
    let good = write_safetensors(
        vec![("weight\u{1b}[2J".into(), OwnedTensor::f32(vec![2, 3], [1., 2., 3., 4., 5., 6.]))],
        None,
    )
    .unwrap();
    assert!(read_safetensors(&good, "t.safetensors").is_ok());
    let truncated = &good[..good.len() - 4];
    let e = error_text(read_safetensors(truncated, "t.safetensors"));
    assert!(e.contains("t.safetensors") && e.contains("truncated") && e.contains("\"weight\\u{1b}[2J\""), "{e}");
    assert!(!e.contains('\u{1b}'), "the escape code is quoted, not printed: {e}");
    let e = error_text(read_safetensors(&good[..20], "t.safetensors"));
    assert!(e.contains("truncated: the header length says"), "{e}");
    let e = error_text(read_safetensors(&good[..5], "t.safetensors"));
    assert!(e.contains("5 bytes: too short"), "{e}");
    // A header whose shape disagrees with the offsets.
    let n = u64::from_le_bytes(good[..8].try_into().unwrap()) as usize;
    let header = String::from_utf8(good[8..8 + n].to_vec()).unwrap().replace("[2,3]", "[3,3]");
    let mut bad = (header.len() as u64).to_le_bytes().to_vec();
    bad.extend_from_slice(header.as_bytes());
    bad.extend_from_slice(&good[8 + n..]);
    let e = error_text(read_safetensors(&bad, "t.safetensors"));
    assert!(e.contains("shape [3, 3] of F32 needs 36 bytes, but data_offsets [0, 24] span 24"), "{e}");
    // A shape claiming more values than any matcher or features file holds is refused before allocation.
    let header = String::from_utf8(good[8..8 + n].to_vec()).unwrap().replace("[2,3]", "[4294967296,4294967296]");
    let mut huge = (header.len() as u64).to_le_bytes().to_vec();
    huge.extend_from_slice(header.as_bytes());
    huge.extend_from_slice(&good[8 + n..]);
    assert!(error_text(read_safetensors(&huge, "t.safetensors")).contains("holds more than"));
}

/// A PNG file: signature, IHDR for `w × h` with `bit_depth` and `color_type`, then `rest`
/// (chunks already framed), then IEND. CRCs are computed.
fn png(w: u32, h: u32, bit_depth: u8, color_type: u8, rest: &[u8]) -> Vec<u8> {
    fn crc(data: &[u8]) -> u32 {
        let mut c = !0u32;
        for &b in data {
            c ^= b as u32;
            for _ in 0..8 {
                c = if c & 1 != 0 { 0xEDB8_8320 ^ (c >> 1) } else { c >> 1 };
            }
        }
        !c
    }
    let chunk = |kind: &[u8], body: &[u8]| {
        let mut c = (body.len() as u32).to_be_bytes().to_vec();
        let mut typed = kind.to_vec();
        typed.extend_from_slice(body);
        c.extend_from_slice(&typed);
        c.extend_from_slice(&crc(&typed).to_be_bytes());
        c
    };
    let mut ihdr = w.to_be_bytes().to_vec();
    ihdr.extend_from_slice(&h.to_be_bytes());
    ihdr.extend_from_slice(&[bit_depth, color_type, 0, 0, 0]);
    let mut out = b"\x89PNG\r\n\x1a\n".to_vec();
    out.extend(chunk(b"IHDR", &ihdr));
    out.extend_from_slice(rest);
    out.extend(chunk(b"IEND", &[]));
    out
}

#[test]
fn image_header_errors_are_plain_and_consistent() {
    use openglue::io::image::decode_gray_opencv;
    let e = error_text(decode_gray_opencv(&png(2_147_483_647, 1, 8, 0, &[]), "wide.png", 25_000_000));
    assert!(e.contains("wide.png") && e.contains("2147483647×1") && e.contains("--max-pixels"), "{e}");
    let e = error_text(decode_gray_opencv(b"P5\n0 64\n255\n", "empty.pgm", 25_000_000));
    assert!(e.contains("empty.pgm") && e.contains("expected at least 2×2"), "{e}");
    // An invalid colour type and a corrupt (CRC-failing) chunk: no Rust debug output in the message.
    let e = error_text(decode_gray_opencv(&png(4, 4, 8, 24, &[]), "odd.png", 25_000_000));
    assert!(e.contains("odd.png") && !e.contains(['{', '`']), "{e}");
    let mut corrupt = png(4, 4, 8, 0, &[0, 0, 0, 2, b'I', b'D', b'A', b'T', 0x78, 0x9c, 0, 0, 0, 0]);
    corrupt[40] ^= 0xff;
    let e = error_text(decode_gray_opencv(&corrupt, "crc.png", 25_000_000));
    assert!(e.contains("crc.png") && e.contains("corrupt or truncated") && !e.contains(['{', '`']), "{e}");
}

#[test]
fn keypoint_counts_beyond_the_matchers_bound_are_refused_before_any_work() {
    let bytes = small_model_bytes(&small_config());
    let m = OpenGlue::<f32>::from_bytes(&bytes, "w", &ConfigHints::default()).unwrap();
    let many = features(40_000, 16, 5);
    let e = error_text(m.match_features(&many, &features(3, 16, 6)));
    assert!(e.contains("image 0 has 40000 keypoints") && e.contains("at most 32768"), "{e}");
    let (a, b) = (features(12_000, 16, 7), features(12_000, 16, 8));
    let e = error_text(m.match_features(&a, &b));
    assert!(e.contains("(M+1)·(N+1) ≤ 134217728 (here 144024001)"), "{e}");

    let settings = openglue::ExtractSettings { max_keypoints: 40_000, ..Default::default() };
    let e = error_text(openglue::Extractor::new(settings));
    assert!(e.contains("--max-keypoints") && e.contains("40000"), "{e}");
}

#[test]
fn all_keypoints_of_a_textured_image_beyond_the_bound_is_an_error() {
    let (w, h) = (3000, 3000);
    let mut rng = SplitMix64(11);
    let pixels = (0..w * h).map(|_| (rng.next_u64() % 256) as f32).collect();
    let img = openglue::GrayImage { width: w, height: h, pixels };
    let all = openglue::Extractor::new(openglue::ExtractSettings {
        max_keypoints: 0,
        nms_diameter: 0.0,
        ..Default::default()
    })
    .unwrap();
    let e = error_text(all.extract(img.clone(), "noise.png", 0));
    assert!(e.contains("noise.png") && e.contains("more than 32768 keypoints"), "{e}");
    // A bound within the limit keeps the strongest.
    let some =
        openglue::Extractor::new(openglue::ExtractSettings { max_keypoints: 500, ..Default::default() }).unwrap();
    assert_eq!(some.extract(img, "noise.png", 0).unwrap().features.len(), 500);
}
