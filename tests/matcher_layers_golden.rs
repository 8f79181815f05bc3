//! Per-layer golden fixtures from the PyTorch reference (scripts/make_matcher_layer_fixtures.py):
//! the positional encoder, each attention kind, one self and one cross GNN layer, the GNN, the
//! final projection, the scores and Sinkhorn, each fed exactly the inputs PyTorch fed it, so a
//! failure names the layer instead of the whole matcher. One `#[test]` per case, layer and dtype.
//!
//! Tolerances, on `|rust − pytorch| / max(1, |pytorch|)` (absolute for values up to 1, relative
//! above; non-finite values must be identical):
//! - f32 against PyTorch's f32 run: 1e-5. A layer's f32 result depends on its summation order
//!   (this crate's gemm and fused kernels and PyTorch's CPU kernels differ), which moves it by a
//!   few ulp times the sum's condition: for these O(1)–O(100) values and sums of up to ~100 terms,
//!   measured ≤ 1.1e-6, and 2.8e-6 for Sinkhorn on scores of std 25. PyTorch's own f32 run is
//!   1e-6–4e-6 from its f64 run (the script prints it). 1e-5 leaves that headroom; a wrong formula
//!   (a term left out, the cross layer's update order) moves values by far more, and constants off
//!   in the 7th digit (an epsilon) are left to the f64 tests.
//! - f64 against PyTorch's f64 run: 1e-9, as the whole-matcher goldens (measured ≤ 7e-15).
//!
//! The worst error of each test is printed (`--nocapture`).

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

use ndarray::{s, Array2, ArrayView2};
use openglue::core::{StateDict, Tensor};
use openglue::features::laf::push_side_info;
use openglue::features::Features;
use openglue::io::safetensors::read_safetensors;
use openglue::nn::attention::{Attention, AttentionKind};
use openglue::nn::matcher::scaled_dot_products;
use openglue::nn::sinkhorn::{log_optimal_transport, log_optimal_transport_log_domain};
use openglue::nn::{MatcherConfig, OpenGlue};
use openglue::Real;
use serde_json::Value;

const TOL_F32: f64 = 1e-5;
const TOL_F64: f64 = 1e-9;

/// The fixture files of a model case (besides model.safetensors and the features files).
const MODEL_LAYERS: [&str; 7] = ["positional", "attention", "gnn_self", "gnn_cross", "gnn", "projection", "sinkhorn"];

fn fixtures_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/matcher_layers")
}

fn is_f64<T: Real>() -> bool {
    std::mem::size_of::<T>() == 8
}

/// The key of an output for `T`: `name` (f32) or `name_f64`.
fn out_key<T: Real>(name: &str) -> String {
    if is_f64::<T>() {
        format!("{name}_f64")
    } else {
        name.to_string()
    }
}

struct Case {
    name: String,
    dir: PathBuf,
    json: Value,
}

impl Case {
    fn load(name: &str) -> Case {
        let dir = fixtures_dir().join(name);
        let json = serde_json::from_slice(
            &std::fs::read(dir.join("case.json"))
                .unwrap_or_else(|e| panic!("{name}: {e} (regenerate with scripts/make_matcher_layer_fixtures.py)")),
        )
        .unwrap();
        Case { name: name.to_string(), dir, json }
    }

    fn layer(&self, file: &str) -> Layer {
        let p = self.dir.join(format!("{file}.safetensors"));
        let bytes = std::fs::read(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
        Layer { what: format!("{}/{file}", self.name), tensors: read_safetensors(&bytes, file).unwrap().tensors }
    }

    fn config(&self) -> MatcherConfig {
        serde_json::from_value(self.json["config"].clone()).unwrap_or_else(|e| panic!("{}: config: {e}", self.name))
    }

    /// The case's one-stage matcher, its config taken from case.json rather than inferred, so that
    /// these tests do not depend on the config inference.
    fn model<T: Real>(&self) -> OpenGlue<T> {
        let p = self.dir.join("model.safetensors");
        let tensors = read_safetensors(&std::fs::read(&p).unwrap(), "model").unwrap().tensors;
        let sd = StateDict { source: p.display().to_string(), tensors };
        OpenGlue::from_state_dict(&sd, self.config()).unwrap_or_else(|e| panic!("{}: {e}", self.name))
    }

    fn features(&self, i: usize) -> Features {
        let p = self.dir.join(format!("features{i}.safetensors"));
        Features::from_safetensors(&std::fs::read(&p).unwrap(), &p.display().to_string()).unwrap()
    }

    /// Attention kind and heads: the model's for a model case, case.json's for an attention case.
    fn attention_kind(&self) -> (AttentionKind, usize) {
        if self.json["kind"] == "model" {
            let c = self.config();
            (c.attention, c.num_heads)
        } else {
            let kind = AttentionKind::from_name(self.json["attention"].as_str().unwrap()).unwrap();
            (kind, self.json["heads"].as_u64().unwrap() as usize)
        }
    }

    /// Sinkhorn iterations and regularisation.
    fn sinkhorn_params(&self) -> (usize, f64) {
        if self.json["kind"] == "model" {
            let c = self.config();
            (c.sinkhorn_iters, c.sinkhorn_reg)
        } else {
            (self.json["iters"].as_u64().unwrap() as usize, self.json["reg"].as_f64().unwrap())
        }
    }
}

/// One fixture file's tensors.
struct Layer {
    what: String,
    tensors: BTreeMap<String, Tensor>,
}

impl Layer {
    fn get(&self, key: &str) -> &Tensor {
        self.tensors.get(key).unwrap_or_else(|| panic!("{}: no tensor '{key}'", self.what))
    }
    fn has(&self, key: &str) -> bool {
        self.tensors.contains_key(key)
    }
    /// A 2-D tensor as a `T` matrix (f32 tensors widen exactly, so an f64 test sees the f32 input).
    fn matrix<T: Real>(&self, key: &str) -> Array2<T> {
        let t = self.get(key);
        assert_eq!(t.shape.len(), 2, "{}: '{key}' has shape {:?}", self.what, t.shape);
        Array2::from_shape_vec((t.shape[0], t.shape[1]), t.data.iter().map(|&v| T::of(v)).collect()).unwrap()
    }
    fn scalar<T: Real>(&self, key: &str) -> T {
        let t = self.get(key);
        assert_eq!(t.numel(), 1, "{}: '{key}' has shape {:?}", self.what, t.shape);
        T::of(t.data[0])
    }

    /// Asserts `got` matches output `name` for `T` (see the module docs for the tolerance).
    fn assert_output<T: Real>(&self, name: &str, got: ArrayView2<'_, T>) {
        let key = out_key::<T>(name);
        let want = self.get(&key);
        assert_close(&format!("{}.{key}", self.what), got, &want.shape, &want.data);
    }
}

fn assert_close<T: Real>(what: &str, got: ArrayView2<'_, T>, want_shape: &[usize], want: &[f64]) {
    assert_eq!(got.shape(), want_shape, "{what}: shape");
    let tol = if is_f64::<T>() { TOL_F64 } else { TOL_F32 };
    let (mut worst_abs, mut worst_scaled, mut at) = (0.0f64, 0.0f64, 0);
    for (i, (g, &w)) in got.iter().map(|v| v.to_f64().unwrap()).zip(want).enumerate() {
        if !(g.is_finite() && w.is_finite()) {
            assert!(g == w, "{what}[{i}]: got {g}, PyTorch {w}");
            continue;
        }
        let d = (g - w).abs();
        worst_abs = worst_abs.max(d);
        if d / w.abs().max(1.0) > worst_scaled {
            (worst_scaled, at) = (d / w.abs().max(1.0), i);
        }
    }
    eprintln!("{what}: max|Δ| {worst_abs:.2e}, max|Δ|/max(1,|x|) {worst_scaled:.2e} (tolerance {tol:.0e})");
    assert!(
        worst_scaled <= tol,
        "{what}: entry {at} is {} but PyTorch has {}: |Δ|/max(1,|x|) = {worst_scaled:.2e} > {tol:.0e}",
        got.iter().nth(at).unwrap(),
        want[at]
    );
}

/// The layer checks, each generic over the dtype; `case` is a folder of fixtures/matcher_layers.
mod checks {
    use super::*;

    /// `[response, geometry]` of every keypoint (rows 2.. of the encoder input).
    pub fn side_info<T: Real>(case: &str) {
        let c = Case::load(case);
        let cfg = c.config();
        let pos = c.layer("positional");
        for i in 0..2 {
            let f = c.features(i);
            let rows = cfg.side_info.encoder_input_dim() - 2;
            let mut got = Array2::<T>::zeros((rows, f.len()));
            let mut side = Vec::new();
            for (j, (laf, &r)) in f.lafs.iter().zip(&f.responses).enumerate() {
                side.clear();
                let laf = laf.map(|row| row.map(|v| T::of(v as f64)));
                push_side_info(cfg.side_info, &laf, T::of(r as f64), cfg.log_response, &mut side);
                assert_eq!(side.len(), rows, "{case}: side info of keypoint {j}");
                for (r, &v) in side.iter().enumerate() {
                    got[(r, j)] = v;
                }
            }
            let key = out_key::<T>(&format!("encoder_input{i}"));
            // rows 0 and 1 are the normalised keypoints, checked by positional_encoding
            let want = pos.matrix::<f64>(&key).slice(s![2.., ..]).to_owned();
            assert_close(&format!("{}.{key}[2..]", pos.what), got.view(), want.shape(), want.as_slice().unwrap());
        }
    }

    /// The encoder MLP alone, on PyTorch's encoder input.
    pub fn keypoint_encoder<T: Real>(case: &str) {
        let c = Case::load(case);
        let model = c.model::<T>();
        let pos = c.layer("positional");
        for i in 0..2 {
            let input = pos.matrix::<T>(&out_key::<T>(&format!("encoder_input{i}")));
            let pe = model.positional_encoder.forward_cat(&[input.view()]);
            pos.assert_output(&format!("pe{i}"), pe.view());
        }
    }

    /// Keypoint normalisation, side info and the encoder, from the features file.
    pub fn positional_encoding<T: Real>(case: &str) {
        let c = Case::load(case);
        let model = c.model::<T>();
        let pos = c.layer("positional");
        for i in 0..2 {
            pos.assert_output(&format!("pe{i}"), model.positional_encoding(&c.features(i)).view());
        }
    }

    /// One attention function on PyTorch's projected queries, keys and values, with the
    /// fixture's FAVOR random features.
    pub fn attention<T: Real>(case: &str) {
        let c = Case::load(case);
        let att = c.layer("attention");
        let (kind, heads) = c.attention_kind();
        assert_eq!(kind.is_favor(), att.has("projection_matrix"), "{case}: FAVOR features stored iff FAVOR");
        let projection = kind.is_favor().then(|| att.matrix::<T>("projection_matrix"));
        if c.json["kind"] == "model" {
            // the layer that produced q, k, v: its loaded features must be the fixture's
            let model = c.model::<T>();
            let loaded = &model.gnn.layers[1].attention;
            assert_eq!((loaded.kind, loaded.heads), (kind, heads), "{case}: cross layer attention");
            assert!(loaded.projection == projection, "{case}: loaded projection_matrix differs");
        }
        let attention = Attention { kind, heads, projection };
        let out = attention.forward(&att.matrix("q"), &att.matrix("k"), &att.matrix("v"));
        att.assert_output("out", out.view());
    }

    /// The first (self) layer on each image.
    pub fn gnn_self<T: Real>(case: &str) {
        let c = Case::load(case);
        let model = c.model::<T>();
        let layer = &model.gnn.layers[0];
        let g = c.layer("gnn_self");
        let (x0, x1) = (g.matrix::<T>("x0"), g.matrix::<T>("x1"));
        g.assert_output("y0", layer.forward(&x0, &x0).view());
        g.assert_output("y1", layer.forward(&x1, &x1).view());
    }

    /// The second (cross) layer: image 0 attends to image 1, then image 1 to the updated image 0.
    pub fn gnn_cross<T: Real>(case: &str) {
        let c = Case::load(case);
        let model = c.model::<T>();
        let layer = &model.gnn.layers[1];
        let g = c.layer("gnn_cross");
        let (x0, x1) = (g.matrix::<T>("x0"), g.matrix::<T>("x1"));
        let y0 = layer.forward(&x0, &x1);
        g.assert_output("y0", y0.view());
        g.assert_output("y1", layer.forward(&x1, &y0).view());
    }

    /// The whole (one-stage) GNN: the order of self and cross layers and the sequential update.
    pub fn gnn<T: Real>(case: &str) {
        let c = Case::load(case);
        let model = c.model::<T>();
        assert_eq!(model.gnn.layers.len(), 2, "{case}: one stage");
        let g = c.layer("gnn");
        let (y0, y1) = model.gnn.forward(g.matrix("x0"), g.matrix("x1"));
        g.assert_output("y0", y0.view());
        g.assert_output("y1", y1.view());
    }

    /// `linear_proj` and the residual mix with the local descriptors.
    pub fn final_projection<T: Real>(case: &str) {
        let c = Case::load(case);
        let model = c.model::<T>();
        let p = c.layer("projection");
        assert_eq!(model.mix_alpha.is_some(), c.config().residual, "{case}: residual mix");
        for i in 0..2 {
            let out = model.project(&p.matrix(&format!("g{i}")), &p.matrix(&format!("local{i}")));
            p.assert_output(&format!("p{i}"), out.view());
        }
    }

    /// `S = p0ᵀ p1 / sqrt(D)` on PyTorch's f32 projections.
    pub fn scores<T: Real>(case: &str) {
        let c = Case::load(case);
        let p = c.layer("projection");
        let d = c.config().descriptor_dim;
        let s = scaled_dot_products(&p.matrix::<T>("p0"), &p.matrix::<T>("p1"), T::of((d as f64).powf(-0.5)));
        p.assert_output("scores", s.view());
    }

    /// Optimal transport with dustbins as the matcher runs it (scaling domain).
    pub fn sinkhorn<T: Real>(case: &str) {
        let c = Case::load(case);
        let sk = c.layer("sinkhorn");
        let (iters, reg) = c.sinkhorn_params();
        let la = log_optimal_transport(sk.matrix::<T>("scores").view(), sk.scalar("dustbin"), iters, T::of(reg));
        sk.assert_output("log_assignment", la.view());
    }

    /// The log-domain formulation (PyTorch's operation order) on the same fixture.
    pub fn sinkhorn_log_domain<T: Real>(case: &str) {
        let c = Case::load(case);
        let sk = c.layer("sinkhorn");
        let (iters, reg) = c.sinkhorn_params();
        let scores = sk.matrix::<T>("scores");
        let la = log_optimal_transport_log_domain(scores.view(), sk.scalar("dustbin"), iters, T::of(reg));
        sk.assert_output("log_assignment", la.view());
    }
}

/// `check => { #[test] f32, #[test] f64 }` in a module named after the check.
macro_rules! dtype_tests {
    ($($check:ident),*) => {
        $(
            mod $check {
                #[test]
                fn f32() {
                    crate::checks::$check::<f32>(super::CASE)
                }
                #[test]
                fn f64() {
                    crate::checks::$check::<f64>(super::CASE)
                }
            }
        )*
    };
}

/// The tests that read one fixture file.
macro_rules! file_tests {
    (positional) => {
        dtype_tests!(side_info, keypoint_encoder, positional_encoding);
    };
    (attention) => {
        dtype_tests!(attention);
    };
    (gnn_self) => {
        dtype_tests!(gnn_self);
    };
    (gnn_cross) => {
        dtype_tests!(gnn_cross);
    };
    (gnn) => {
        dtype_tests!(gnn);
    };
    (projection) => {
        dtype_tests!(final_projection, scores);
    };
    (sinkhorn) => {
        dtype_tests!(sinkhorn, sinkhorn_log_domain);
    };
}

/// `case: [fixture files]`: a module of tests per case folder, and [`CASES`] for the
/// completeness check.
macro_rules! layer_goldens {
    ($($case:ident: [$($file:ident),* $(,)?]),* $(,)?) => {
        const CASES: &[(&str, &[&str])] = &[$((stringify!($case), &[$(stringify!($file)),*])),*];
        $(
            mod $case {
                const CASE: &str = stringify!($case);
                $(file_tests!($file);)*
            }
        )*
    };
}

layer_goldens! {
    softmax_h2_scale_rotation: [positional, attention, gnn_self, gnn_cross, gnn, projection, sinkhorn],
    linear_h4_offset_affine: [positional, attention, gnn_self, gnn_cross, gnn, projection, sinkhorn],
    favor_relu_h1_rotation_logresp: [positional, attention, gnn_self, gnn_cross, gnn, projection, sinkhorn],
    favor_softmax_h2_offset_scale: [positional, attention, gnn_self, gnn_cross, gnn, projection, sinkhorn],
    softmax_h4_offset_none_logresp: [positional, attention, gnn_self, gnn_cross, gnn, projection, sinkhorn],
    attention_softmax_h2_tiles: [attention],
    attention_linear_h1: [attention],
    attention_favor_relu_h4_k24: [attention],
    attention_favor_softmax_h4_k12: [attention],
    sinkhorn_reg0p5_iters7: [sinkhorn],
    sinkhorn_wide_range: [sinkhorn],
    sinkhorn_m1_n1: [sinkhorn],
    sinkhorn_m1_n9: [sinkhorn],
    sinkhorn_empty_m0_n4: [sinkhorn],
    sinkhorn_empty_m3_n0: [sinkhorn],
    sinkhorn_empty_m0_n0: [sinkhorn],
}

/// Every case folder and every layer file in it is tested: a folder or file the list above does
/// not name would otherwise be skipped silently.
#[test]
fn every_fixture_file_has_tests() {
    let listed: BTreeMap<&str, BTreeSet<&str>> =
        CASES.iter().map(|(case, files)| (*case, files.iter().copied().collect())).collect();
    let mut on_disk = BTreeMap::new();
    for entry in std::fs::read_dir(fixtures_dir()).expect("fixtures/matcher_layers exists") {
        let dir = entry.unwrap().path();
        assert!(dir.is_dir(), "{}: only case folders belong here", dir.display());
        let mut files = BTreeSet::new();
        for f in std::fs::read_dir(&dir).unwrap() {
            let name = f.unwrap().file_name().into_string().unwrap();
            if let Some(stem) = name.strip_suffix(".safetensors") {
                if !["model", "features0", "features1"].contains(&stem) {
                    files.insert(stem.to_string());
                }
            } else {
                assert_eq!(name, "case.json", "{}: unexpected file", dir.display());
            }
        }
        on_disk.insert(dir.file_name().unwrap().to_string_lossy().into_owned(), files);
    }
    let disk_names: BTreeSet<&str> = on_disk.keys().map(|s| s.as_str()).collect();
    let listed_names: BTreeSet<&str> = listed.keys().copied().collect();
    assert_eq!(disk_names, listed_names, "case folders on disk vs the layer_goldens! list");
    for (case, files) in &on_disk {
        let files: BTreeSet<&str> = files.iter().map(|s| s.as_str()).collect();
        assert_eq!(files, listed[case.as_str()], "{case}: layer files on disk vs the layer_goldens! list");
        if Case::load(case).json["kind"] == "model" {
            assert_eq!(files, MODEL_LAYERS.into_iter().collect(), "{case}: a model case has every layer");
        }
    }
}

/// The fixtures cover every attention kind, side-info method and the Sinkhorn edge cases.
#[test]
fn fixture_set_covers_every_layer_variant() {
    let cases: Vec<Case> = CASES.iter().map(|(name, _)| Case::load(name)).collect();
    let models: Vec<MatcherConfig> = cases.iter().filter(|c| c.json["kind"] == "model").map(|c| c.config()).collect();
    let methods: BTreeSet<_> = models.iter().map(|c| c.side_info.name()).collect();
    assert_eq!(methods.len(), 5, "side-info methods: {methods:?}");
    assert!(models.iter().any(|c| c.log_response) && models.iter().any(|c| !c.log_response));
    assert!(models.iter().any(|c| c.use_offset) && models.iter().any(|c| !c.use_offset));
    assert!(models.iter().any(|c| c.residual) && models.iter().any(|c| !c.residual));
    let mut kinds = BTreeMap::<&str, usize>::new();
    for c in cases.iter().filter(|c| c.dir.join("attention.safetensors").exists()) {
        *kinds.entry(c.attention_kind().0.name()).or_default() += 1;
    }
    assert_eq!(kinds.len(), 4, "attention kinds: {kinds:?}");
    let sinkhorn_shapes: Vec<Vec<usize>> = cases
        .iter()
        .filter(|c| c.dir.join("sinkhorn.safetensors").exists())
        .map(|c| c.layer("sinkhorn").get("scores").shape.clone())
        .collect();
    type ShapeTest = fn(&[usize]) -> bool;
    let wanted: [(&str, ShapeTest); 5] = [
        ("M = 0", |s| s[0] == 0),
        ("N = 0", |s| s[1] == 0),
        ("M = N = 0", |s| s[0] == 0 && s[1] == 0),
        ("M = 1", |s| s[0] == 1),
        ("more than 32 rows", |s| s[0] + 1 > 32),
    ];
    for (what, pred) in wanted {
        assert!(sinkhorn_shapes.iter().any(|s| pred(s)), "no Sinkhorn case with {what}: {sinkhorn_shapes:?}");
    }
}
