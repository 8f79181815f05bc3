//! What each fuzz target does with one input: run the parser, then check what a success promises.
//!
//! A parser may reject any input, but must do so with an error, never a panic, hang or huge
//! allocation (the fuzzer catches those); an input it accepts must give a value that keeps the
//! documented invariants (asserted here); an error message stays short (a hostile input cannot
//! make it megabytes long). Each function returns whether the parser accepted the input.
//!
//! The main crate's `tests/fuzz_corpus.rs` includes this file, so the committed seed corpora run
//! through exactly these checks in `cargo test` as well.

use std::sync::OnceLock;

use openglue::core::StateDict;
use openglue::features::file::Features;
use openglue::nn::weights::parse_stored_config;
use openglue::nn::weights::random::random_state_dict;
use openglue::nn::{AttentionKind, ConfigHints, MatcherConfig, OpenGlue};
use openglue::Error;

/// The longest error message a parser may print for a hostile input, in bytes.
pub const MAX_ERROR_BYTES: usize = 2000;

/// The pixel limit given to the image decoder: small, so that each input stays cheap.
pub const MAX_PIXELS: u64 = 1 << 16;

fn short(e: &Error) {
    let m = e.to_string();
    assert!(
        m.len() <= MAX_ERROR_BYTES,
        "{} bytes of error message: {}…",
        m.len(),
        m.chars().take(300).collect::<String>()
    );
}

fn accepted<T>(r: Result<T, Error>) -> Option<T> {
    r.map_err(|e| short(&e)).ok()
}

fn check_state_dict(sd: &StateDict) {
    for (key, t) in &sd.tensors {
        let n = t.shape.iter().try_fold(1usize, |a, &d| a.checked_mul(d));
        assert_eq!(n, Some(t.data.len()), "tensor '{key}': shape {:?} but {} values", t.shape, t.data.len());
    }
}

/// `torch_checkpoint`: a PyTorch zip checkpoint (`.pth`, Lightning `.ckpt`).
pub fn torch_checkpoint(data: &[u8]) -> bool {
    let Some(sd) = accepted(openglue::io::torch::read_torch_checkpoint(data, "fuzz.pth")) else { return false };
    check_state_dict(&sd);
    // The materialiser's budget: 4 elements per input byte, plus 2^20.
    let elements: usize = sd.tensors.values().map(|t| t.data.len()).sum();
    assert!(elements <= data.len() * 4 + (1 << 20), "{elements} elements from {} bytes", data.len());
    true
}

/// `safetensors_weights`: a safetensors file, then the whole weights loading path of a matcher
/// (format detection, stored config, config inference, building the layers).
pub fn safetensors_weights(data: &[u8]) -> bool {
    let Some(c) = accepted(openglue::io::safetensors::read_safetensors(data, "fuzz.safetensors")) else {
        return false;
    };
    for (key, t) in &c.tensors {
        let n = t.shape.iter().try_fold(1usize, |a, &d| a.checked_mul(d));
        assert_eq!(n, Some(t.data.len()), "tensor '{key}': shape {:?} but {} values", t.shape, t.data.len());
    }
    if let Some(m) = accepted(OpenGlue::<f32>::from_bytes(data, "fuzz.safetensors", &ConfigHints::default())) {
        check_config(&m.config);
    }
    true
}

/// `features_file`: a features file; an accepted one is valid and survives a write/read round trip.
pub fn features_file(data: &[u8]) -> bool {
    let Some(f) = accepted(Features::from_safetensors(data, "fuzz.features")) else { return false };
    f.validate("fuzz.features").expect("from_safetensors returns validated features");
    let bytes = f.to_safetensors(None).expect("valid features serialise");
    let back = Features::from_safetensors(&bytes, "round trip").expect("written features read back");
    assert_eq!(back, f);
    true
}

/// `image_decode`: the image decoder front end (format sniffing, header and size checks, JPEG
/// completeness, decoding to grey levels), with a small pixel limit.
pub fn image_decode(data: &[u8]) -> bool {
    let Some(img) = accepted(openglue::io::image::decode_gray_opencv(data, "fuzz.img", MAX_PIXELS)) else {
        return false;
    };
    assert!(img.width >= 1 && img.height >= 1);
    assert!((img.width * img.height) as u64 <= MAX_PIXELS, "{}×{}", img.width, img.height);
    assert_eq!(img.pixels.len(), img.width * img.height);
    assert!(img.pixels.iter().all(|&v| (0.0..=255.0).contains(&v) && v.fract() == 0.0));
    true
}

fn text(data: &[u8]) -> Option<&str> {
    std::str::from_utf8(data).ok()
}

/// `correspondences_csv`: `openglue estimate --input`'s CSV.
pub fn correspondences_csv(data: &[u8]) -> bool {
    let Some(t) = text(data) else { return false };
    let Some((a, b)) = accepted(openglue::pipeline::parse_correspondences_csv(t, "fuzz.csv")) else { return false };
    assert_eq!(a.len(), b.len());
    assert!(a.iter().chain(&b).flatten().all(|v| v.is_finite()));
    true
}

/// `batch_jsonl`: `openglue estimate --batch`'s JSON lines, every line.
pub fn batch_jsonl(data: &[u8]) -> bool {
    let Some(t) = text(data) else { return false };
    let mut all = true;
    for (n, line) in openglue::pipeline::batch_lines(t) {
        assert!(n >= 1);
        let Some(p) = accepted(openglue::pipeline::parse_batch_line(line, "fuzz.jsonl", n)) else {
            all = false;
            continue;
        };
        assert_eq!(p.x0.len(), p.x1.len());
        for k in p.k0.iter().chain(&p.k1) {
            assert!(k.iter().flatten().all(|v| v.is_finite()) && k[0][0] > 0.0 && k[1][1] > 0.0, "{k:?}");
        }
    }
    all
}

/// `pairs_file`: a pairs file (`openglue match-pairs`).
pub fn pairs_file(data: &[u8]) -> bool {
    let Some(t) = text(data) else { return false };
    let Some(pairs) = accepted(openglue::pipeline::pairs::parse_pairs(t, "fuzz.pairs")) else { return false };
    let mut last = 0;
    for p in &pairs {
        assert!(p.line > last, "line numbers increase");
        last = p.line;
        assert!(!p.image0.is_empty() && !p.image1.is_empty());
        if let Some(gt) = &p.gt {
            assert!(gt.rot0 < 4 && gt.rot1 < 4);
            assert!(gt.k0.iter().chain(&gt.k1).chain(&gt.r).flatten().chain(&gt.t).all(|v| v.is_finite()));
        }
    }
    true
}

fn check_config(c: &MatcherConfig) {
    assert!(c.descriptor_dim > 0 && c.num_heads > 0 && c.descriptor_dim.is_multiple_of(c.num_heads), "{c:?}");
    assert!(c.sinkhorn_reg.is_finite() && c.sinkhorn_reg > 0.0, "sinkhorn_reg {}", c.sinkhorn_reg);
    assert!(c.match_threshold.is_finite(), "match_threshold {}", c.match_threshold);
}

/// Small state dicts of a few architectures that stored configs are checked against.
fn tiny_models() -> &'static [StateDict] {
    static MODELS: OnceLock<Vec<StateDict>> = OnceLock::new();
    MODELS.get_or_init(|| {
        use openglue::features::SideInfoMethod;
        let base = MatcherConfig {
            num_stages: 1,
            num_heads: 2,
            encoder_hidden: vec![2],
            ..MatcherConfig::paper_default(4, SideInfoMethod::Scale)
        };
        let favor = MatcherConfig { attention: AttentionKind::FavorRelu, residual: false, ..base.clone() };
        let plain = MatcherConfig {
            num_stages: 0,
            num_heads: 1,
            encoder_hidden: vec![],
            side_info: SideInfoMethod::None,
            ..base.clone()
        };
        [base, favor, plain].iter().map(|c| random_state_dict(c, 1)).collect()
    })
}

/// `model_config`: the config JSON a converted weights file stores in its metadata, parsed, then
/// combined with the tensors of a few small models as loading a weights file does (a config that
/// does not fit a model is rejected there; accepted means the JSON parsed).
pub fn model_config(data: &[u8]) -> bool {
    let Some(t) = text(data) else { return false };
    let Some(stored) = accepted(parse_stored_config(t, "fuzz.safetensors")) else { return false };
    for sd in tiny_models() {
        let Some(cfg) = accepted(MatcherConfig::infer(sd, Some(&stored), &ConfigHints::default())) else { continue };
        check_config(&cfg);
        assert_eq!((cfg.descriptor_dim, cfg.num_stages), (stored.descriptor_dim, stored.num_stages));
        OpenGlue::<f32>::from_state_dict(sd, cfg).expect("an inferred config builds its model");
    }
    true
}
