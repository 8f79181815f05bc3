//! Golden fixtures from the PyTorch reference (scripts/make_matcher_fixtures.py, cross-checked
//! against the upstream OpenGlue modules): every attention kind, side-info method, residual and
//! offset setting, 1/2/4 heads, unequal, empty and single-keypoint sets.
//!
//! Each case is its own test and asserts: the f32 log assignment within 1e-4 of PyTorch's f32 run,
//! the f64 one within 1e-9 of PyTorch's f64 run, identical matches, and the config recovered from
//! the weights' shapes. The f32 rounding error (Rust f32 vs PyTorch f64) is printed per case.
//! Per-layer goldens, which locate a difference, are in tests/matcher_layers_golden.rs.

use std::path::{Path, PathBuf};

use openglue::core::Tensor;
use openglue::features::{Features, SideInfoMethod};
use openglue::io::safetensors::read_safetensors;
use openglue::nn::{AttentionKind, ConfigHints, OpenGlue};
use openglue::Real;

struct Case {
    name: String,
    dir: PathBuf,
    json: serde_json::Value,
}

fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures")
}

fn cases() -> Vec<Case> {
    let mut dirs: Vec<PathBuf> = std::fs::read_dir(fixtures().join("matcher"))
        .expect("fixtures/matcher exists")
        .map(|e| e.unwrap().path())
        .filter(|p| p.join("case.json").exists())
        .collect();
    dirs.push(fixtures().join("weights/lightning_case"));
    dirs.sort();
    dirs.into_iter().map(Case::load).collect()
}

impl Case {
    fn load(dir: PathBuf) -> Case {
        Case {
            name: dir.file_name().unwrap().to_string_lossy().into_owned(),
            json: serde_json::from_slice(&std::fs::read(dir.join("case.json")).unwrap()).unwrap(),
            dir,
        }
    }
    fn hints(&self) -> ConfigHints {
        let j = &self.json;
        ConfigHints {
            attention: Some(AttentionKind::from_name(j["attention"].as_str().unwrap()).unwrap()),
            num_heads: Some(j["heads"].as_u64().unwrap() as usize),
            use_offset: Some(j["use_offset"].as_bool().unwrap()),
            log_response: Some(j["log_response"].as_bool().unwrap()),
            match_threshold: j["match_threshold"].as_f64(),
            sinkhorn_iters: j["sinkhorn_iters"].as_u64().map(|v| v as usize),
        }
    }
    fn weights_path(&self) -> PathBuf {
        let p = self.dir.join("model.safetensors");
        if p.exists() {
            p
        } else {
            fixtures().join("weights/lightning.ckpt")
        }
    }
    fn model<T: Real>(&self) -> OpenGlue<T> {
        let p = self.weights_path();
        OpenGlue::<T>::from_bytes(&std::fs::read(&p).unwrap(), &p.display().to_string(), &self.hints())
            .unwrap_or_else(|e| panic!("{}: {e}", self.name))
    }
    fn features(&self, i: usize) -> Features {
        let p = self.dir.join(format!("features{i}.safetensors"));
        Features::from_safetensors(&std::fs::read(&p).unwrap(), &p.display().to_string()).unwrap()
    }
    fn expected(&self) -> std::collections::BTreeMap<String, Tensor> {
        let p = self.dir.join("expected.safetensors");
        read_safetensors(&std::fs::read(&p).unwrap(), "expected").unwrap().tensors
    }
}

/// Max |a − b| over entries, treating equal non-finite values as equal; `inf` if they differ.
fn max_abs_diff(a: impl Iterator<Item = f64>, b: &[f64]) -> f64 {
    let mut worst = 0.0f64;
    let mut count = 0;
    for (x, &y) in a.zip(b) {
        count += 1;
        if x.is_finite() && y.is_finite() {
            worst = worst.max((x - y).abs());
        } else if !(x == y || (x.is_nan() && y.is_nan())) {
            return f64::INFINITY;
        }
    }
    assert_eq!(count, b.len(), "length mismatch");
    worst
}

#[test]
fn fixture_set_is_complete() {
    let cs = cases();
    assert!(cs.len() >= 17, "only {} cases", cs.len());
    let kinds: std::collections::BTreeSet<_> =
        cs.iter().map(|c| c.json["attention"].as_str().unwrap().to_string()).collect();
    assert_eq!(kinds.len(), 4, "attention kinds covered: {kinds:?}");
    let methods: std::collections::BTreeSet<_> =
        cs.iter().map(|c| c.json["side_info_method"].as_str().unwrap().to_string()).collect();
    assert_eq!(methods.len(), 5, "side-info methods covered: {methods:?}");
    for h in [1, 2, 4] {
        assert!(cs.iter().any(|c| c.json["heads"].as_u64() == Some(h)), "no case with {h} heads");
    }
}

/// The asserts of one case; its report line is printed (`--nocapture`).
fn check_case(case: &Case) {
    let f0 = case.features(0);
    let f1 = case.features(1);
    let exp = case.expected();

    let m32 = case.model::<f32>();
    let cfg = &m32.config;
    let j = &case.json;
    assert_eq!(cfg.descriptor_dim as u64, j["descriptor_dim"].as_u64().unwrap(), "{}", case.name);
    assert_eq!(cfg.num_stages as u64, j["num_stages"].as_u64().unwrap(), "{}", case.name);
    assert_eq!(cfg.residual, j["residual"].as_bool().unwrap(), "{}", case.name);
    assert_eq!(cfg.side_info, SideInfoMethod::from_name(j["side_info_method"].as_str().unwrap()).unwrap());
    let hidden: Vec<usize> =
        j["encoder_hidden"].as_array().unwrap().iter().map(|v| v.as_u64().unwrap() as usize).collect();
    assert_eq!(cfg.encoder_hidden, hidden, "{}", case.name);

    let out32 = m32.match_features(&f0, &f1).unwrap_or_else(|e| panic!("{}: {e}", case.name));
    let want32 = &exp["log_assignment"];
    assert_eq!(out32.log_assignment.shape(), want32.shape.as_slice(), "{}", case.name);
    let err32 = max_abs_diff(out32.log_assignment.iter().map(|&v| v as f64), &want32.data);
    assert!(err32 <= 1e-4, "{}: f32 log assignment differs from PyTorch by {err32}", case.name);

    let m64 = case.model::<f64>();
    let out64 = m64.match_features(&f0, &f1).unwrap();
    let want64 = &exp["log_assignment_f64"];
    let err64 = max_abs_diff(out64.log_assignment.iter().copied(), &want64.data);
    assert!(err64 <= 1e-9, "{}: f64 log assignment differs from PyTorch by {err64}", case.name);
    let f32_rounding = max_abs_diff(out32.log_assignment.iter().map(|&v| v as f64), &want64.data);

    let m = &out32.matches;
    let want_m0: Vec<i64> = exp["matches0"].data.iter().map(|&v| v as i64).collect();
    let want_m1: Vec<i64> = exp["matches1"].data.iter().map(|&v| v as i64).collect();
    assert_eq!(m.matches0, want_m0, "{}: matches0", case.name);
    assert_eq!(m.matches1, want_m1, "{}: matches1", case.name);
    let es0 = max_abs_diff(m.matching_scores0.iter().copied(), &exp["matching_scores0"].data);
    let es1 = max_abs_diff(m.matching_scores1.iter().copied(), &exp["matching_scores1"].data);
    assert!(es0 <= 1e-5 && es1 <= 1e-5, "{}: matching scores differ by {es0}, {es1}", case.name);
    let nm = m.matches0.iter().filter(|&&v| v >= 0).count();
    if let Some(k) = j["num_matches_f32"].as_u64() {
        assert_eq!(nm as u64, k, "{}", case.name);
    }
    eprintln!(
        "{:<42} M={:<4} N={:<4} matches={:<4} |Δf32|={err32:.2e} |Δf64|={err64:.2e} f32-vs-f64={f32_rounding:.2e}",
        case.name,
        f0.len(),
        f1.len(),
        nm
    );
}

/// One `#[test]` per folder of fixtures/matcher, so that one failing case does not hide the
/// others; [`MATCHER_CASES`] lets [`every_case_directory_has_a_test`] catch a folder left out.
macro_rules! matcher_goldens {
    ($($case:ident),* $(,)?) => {
        const MATCHER_CASES: &[&str] = &[$(stringify!($case)),*];
        mod case {
            $(
                #[test]
                fn $case() {
                    super::check_case(&super::Case::load(super::fixtures().join("matcher").join(stringify!($case))));
                }
            )*
        }
    };
}

matcher_goldens! {
    empty_m0_n0,
    empty_m0_n5,
    empty_m4_n0,
    favor_relu_h1_rotation,
    favor_relu_h4_perhead_scale_rotation,
    favor_softmax_h1_affine,
    favor_softmax_h2_perhead_scale,
    linear_h2_offset_scale,
    linear_h4_residual_rotation_logresp,
    paper_d128_h4_scale_rotation,
    single_m1_n1,
    single_m1_n20,
    softmax_h1_none_logresp_3stages,
    softmax_h2_offset_residual_scale,
    softmax_h2_residual_scale_rotation,
    softmax_h4_offset_affine,
}

/// The model loaded from the Lightning checkpoint (fixtures/weights/lightning_case).
#[test]
fn lightning_case() {
    check_case(&Case::load(fixtures().join("weights/lightning_case")));
}

#[test]
fn every_case_directory_has_a_test() {
    let mut on_disk: Vec<String> = std::fs::read_dir(fixtures().join("matcher"))
        .expect("fixtures/matcher exists")
        .map(|e| e.unwrap().file_name().into_string().unwrap())
        .collect();
    on_disk.sort();
    let mut listed: Vec<String> = MATCHER_CASES.iter().map(|s| s.to_string()).collect();
    listed.sort();
    assert_eq!(on_disk, listed, "fixtures/matcher folders vs the matcher_goldens! list");
}
