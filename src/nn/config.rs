//! The matcher's configuration, and how it is recovered from a state dict.
//!
//! Shapes tell the descriptor width `D` (`linear_proj.weight`), the positional encoder's widths
//! (`positional_encoding.encoder.{3i}.weight`) and hence the side-info method (encoder input width
//! 3, 4, 5, 6, 8 = none, scale, rotation, scale_rotation, affine), the number of stages (count of
//! `attention_gnn.layers.*` / 2), residual mixing (`mix_coefs` present) and FAVOR attention
//! (`…mha.attention_func.projection_matrix` present; its column count is the head width, so it
//! also gives the number of heads). What shapes cannot tell — softmax vs linear attention, the
//! number of heads without FAVOR, `use_offset`, `log_response` — comes from the config stored in a
//! converted safetensors file, or from explicit [`ConfigHints`] (the CLI flags), or from OpenGlue's
//! defaults (softmax, 4 heads, no offset).

use std::collections::BTreeSet;

use serde::{Deserialize, Serialize};

use crate::core::error::{quoted_name, Error, Result};
use crate::core::tensor::StateDict;
use crate::features::SideInfoMethod;
use crate::nn::attention::AttentionKind;

/// Everything needed to build and run a matcher.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MatcherConfig {
    /// Descriptor width `D`, kept by the positional encoding and every GNN layer.
    pub descriptor_dim: usize,
    /// Number of (self, cross) layer pairs of the GNN.
    pub num_stages: usize,
    /// Attention heads per layer; they divide `D`.
    pub num_heads: usize,
    /// The attention function of every layer.
    pub attention: AttentionKind,
    /// OpenGlue's `use_offset`: the layers' FFN sees `[x − m; m]` instead of `[x; m]`.
    pub use_offset: bool,
    /// Residual mixing of the projected and the local descriptors (`mix_coefs` present).
    pub residual: bool,
    /// The LAF geometry fed to the positional encoder.
    pub side_info: SideInfoMethod,
    /// Hidden widths of the positional encoder (OpenGlue default `[32, 64, 128]`).
    pub encoder_hidden: Vec<usize>,
    /// OpenGlue's `log_transform_response`: use `log(response + 0.1)`.
    #[serde(default)]
    pub log_response: bool,
    /// Sinkhorn iterations (OpenGlue default 20).
    #[serde(default = "default_iters")]
    pub sinkhorn_iters: usize,
    /// Sinkhorn regularisation: scores and dustbin score are divided by it (default 1).
    #[serde(default = "default_reg")]
    pub sinkhorn_reg: f64,
    /// A mutual match is kept when `exp(log_assignment)` exceeds this (default 0.2; see [`crate::nn::matches`]).
    #[serde(default = "default_threshold")]
    pub match_threshold: f64,
}

fn default_iters() -> usize {
    20
}
fn default_reg() -> f64 {
    1.0
}
fn default_threshold() -> f64 {
    0.2
}

/// Settings a user gives explicitly; `None` leaves the stored or default value.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ConfigHints {
    /// [`MatcherConfig::attention`]; FAVOR weights accept only the FAVOR kinds.
    pub attention: Option<AttentionKind>,
    /// [`MatcherConfig::num_heads`]; with FAVOR weights it must match the projection's width.
    pub num_heads: Option<usize>,
    /// [`MatcherConfig::use_offset`].
    pub use_offset: Option<bool>,
    /// [`MatcherConfig::log_response`].
    pub log_response: Option<bool>,
    /// [`MatcherConfig::match_threshold`].
    pub match_threshold: Option<f64>,
    /// [`MatcherConfig::sinkhorn_iters`].
    pub sinkhorn_iters: Option<usize>,
}

/// Key under which converted safetensors files store the config (JSON) in their metadata.
pub const CONFIG_METADATA_KEY: &str = "openglue_config";

/// The most Sinkhorn iterations a config may ask for. OpenGlue trains with 20 and SuperGlue with
/// 100; each iteration is two log-sum-exp passes over the `(M+1)×(N+1)` couplings, so a stored
/// `1e9` would run for days. Beyond a few hundred iterations the f32 assignment no longer changes.
pub const MAX_SINKHORN_ITERS: usize = 1000;

/// The range of the Sinkhorn regularisation. Scores and the dustbin score are divided by it, so `0`
/// gives infinities and a tiny value overflows f32; OpenGlue uses 1.
pub const SINKHORN_REG_RANGE: (f64, f64) = (1e-3, 1e3);

/// The largest `|dustbin_score|` accepted from weights. A trained model's is of the order of 1; at
/// 1e6 an f32 score's spacing is already 0.06, which erases the assignment's probabilities, and
/// larger values turn the Sinkhorn iterations into differences of huge numbers.
pub const MAX_DUSTBIN_SCORE: f64 = 1e6;

/// The checks of [`MatcherConfig::check_numbers`] for one value, naming where it came from.
fn check_number_fields(
    what: &str,
    sinkhorn_iters: Option<usize>,
    sinkhorn_reg: Option<f64>,
    match_threshold: Option<f64>,
) -> Result<()> {
    if let Some(i) = sinkhorn_iters {
        if !(1..=MAX_SINKHORN_ITERS).contains(&i) {
            return Err(Error::Config(format!(
                "{what}: sinkhorn_iters = {i}, expected 1 to {MAX_SINKHORN_ITERS} (0 leaves the assignment unnormalised)"
            )));
        }
    }
    if let Some(r) = sinkhorn_reg {
        let (lo, hi) = SINKHORN_REG_RANGE;
        if !(lo..=hi).contains(&r) {
            return Err(Error::Config(format!("{what}: sinkhorn_reg = {r}, expected a number from {lo} to {hi}")));
        }
    }
    if let Some(t) = match_threshold {
        if !(0.0..=1.0).contains(&t) {
            return Err(Error::Config(format!("{what}: match_threshold = {t}, expected a confidence from 0 to 1")));
        }
    }
    Ok(())
}

impl MatcherConfig {
    /// The config of the state dict `sd` (see the module docs). `stored` is a config found in the
    /// file's metadata; `hints` override it. Every inconsistency is an error naming the key.
    pub fn infer(sd: &StateDict, stored: Option<&MatcherConfig>, hints: &ConfigHints) -> Result<MatcherConfig> {
        let src = sd.source.clone();
        check_number_fields("requested settings", hints.sinkhorn_iters, None, hints.match_threshold)?;
        if let Some(s) = stored {
            check_number_fields(
                &format!("{src}: stored config"),
                Some(s.sinkhorn_iters),
                Some(s.sinkhorn_reg),
                Some(s.match_threshold),
            )?;
        }
        let shape_err = |key: &str, expected: String, found: &[usize]| Error::Shape {
            source: src.clone(),
            key: key.into(),
            expected,
            found: found.to_vec(),
        };
        let lp = sd.require("linear_proj.weight")?;
        if lp.shape.len() != 3 || lp.shape[0] != lp.shape[1] || lp.shape[2] != 1 || lp.shape[0] == 0 {
            return Err(shape_err("linear_proj.weight", "(D, D, 1)".into(), &lp.shape));
        }
        let d = lp.shape[0];

        // Positional encoder: FeedForwardNet convs at indices 0, 3, 6, …
        let mut widths = Vec::new();
        let mut i = 0;
        while let Some(t) = sd.get(&format!("positional_encoding.encoder.{i}.weight")) {
            let key = format!("positional_encoding.encoder.{i}.weight");
            if t.shape.len() != 3 || t.shape[2] != 1 {
                return Err(shape_err(&key, "(out, in, 1)".into(), &t.shape));
            }
            if let Some(&prev) = widths.last() {
                if t.shape[1] != prev {
                    return Err(shape_err(&key, format!("(_, {prev}, 1)"), &t.shape));
                }
            } else {
                widths.push(t.shape[1]);
            }
            widths.push(t.shape[0]);
            i += 3;
        }
        if widths.is_empty() {
            return Err(Error::MissingTensor { source: src, key: "positional_encoding.encoder.0.weight".into() });
        }
        if *widths.last().unwrap() != d {
            let key = format!("positional_encoding.encoder.{}.weight", i - 3);
            return Err(shape_err(
                &key,
                format!("({d}, _, 1): the encoder must output D = {d}"),
                &sd.get(&key).unwrap().shape,
            ));
        }
        let side_info = SideInfoMethod::from_encoder_input_dim(widths[0]).ok_or_else(|| {
            Error::format(
                src.clone(),
                format!(
                    "positional_encoding.encoder.0.weight takes {} inputs; expected 3, 4, 5, 6 or 8 (xy + response + geometry of none, scale, rotation, scale_rotation, affine)",
                    widths[0]
                ),
            )
        })?;
        let encoder_hidden = widths[1..widths.len() - 1].to_vec();

        let mut layers = 0;
        while sd.contains(&format!("attention_gnn.layers.{layers}.module.mha.in_proj_q.weight")) {
            layers += 1;
        }
        if layers % 2 != 0 {
            return Err(Error::format(
                src,
                format!("attention_gnn has {layers} layers; expected an even number (self and cross layer per stage)"),
            ));
        }
        let residual = sd.contains("mix_coefs");
        sd.require("dustbin_score")?;

        let favor_key = "attention_gnn.layers.0.module.mha.attention_func.projection_matrix";
        let favor_heads = match sd.get(favor_key) {
            Some(p) if layers > 0 => {
                if p.shape.len() != 2 || p.shape[1] == 0 || d % p.shape[1] != 0 {
                    return Err(shape_err(favor_key, format!("(K, D/heads) with D = {d}"), &p.shape));
                }
                Some(d / p.shape[1])
            }
            _ => None,
        };

        let mut attention = hints.attention.or(stored.map(|c| c.attention)).unwrap_or(match favor_heads {
            Some(_) => AttentionKind::FavorRelu,
            None => AttentionKind::Softmax,
        });
        if favor_heads.is_some() && !attention.is_favor() {
            if hints.attention.is_some() {
                return Err(Error::Config(format!(
                    "{}: the weights hold FAVOR projection matrices ('{favor_key}'), so the attention must be favor_relu or favor_softmax, not {}",
                    sd.source,
                    attention.name()
                )));
            }
            attention = AttentionKind::FavorRelu;
        }
        if favor_heads.is_none() && attention.is_favor() && layers > 0 {
            return Err(Error::MissingTensor { source: sd.source.clone(), key: favor_key.into() });
        }
        let requested_heads = hints.num_heads.or(stored.map(|c| c.num_heads));
        let num_heads = match (favor_heads, requested_heads) {
            (Some(f), Some(r)) if f != r && hints.num_heads.is_some() => {
                return Err(Error::Config(format!(
                    "{}: '{favor_key}' has {} columns, i.e. {f} head(s) of width {}, but {r} heads were requested",
                    sd.source,
                    d / f,
                    d / f
                )))
            }
            (Some(f), _) => f,
            (None, Some(r)) => r,
            (None, None) => 4,
        };
        if num_heads == 0 || d % num_heads != 0 {
            let origin =
                if hints.num_heads.is_some() { "requested, e.g. with --heads" } else { "in the stored config" };
            return Err(Error::Config(format!(
                "{}: {num_heads} attention heads ({origin}) do not divide the descriptor width D = {d} \
                 (linear_proj.weight); the heads must be a divisor of D",
                sd.source
            )));
        }
        let pick = |h: Option<bool>, s: Option<bool>| h.or(s).unwrap_or(false);
        let cfg = MatcherConfig {
            descriptor_dim: d,
            num_stages: layers / 2,
            num_heads,
            attention,
            use_offset: pick(hints.use_offset, stored.map(|c| c.use_offset)),
            residual,
            side_info,
            encoder_hidden,
            log_response: pick(hints.log_response, stored.map(|c| c.log_response)),
            sinkhorn_iters: hints.sinkhorn_iters.or(stored.map(|c| c.sinkhorn_iters)).unwrap_or(20),
            sinkhorn_reg: stored.map(|c| c.sinkhorn_reg).unwrap_or(1.0),
            match_threshold: hints.match_threshold.or(stored.map(|c| c.match_threshold)).unwrap_or(0.2),
        };
        if let Some(s) = stored {
            let contradiction = |what: &str, stored: String, tensors: String| {
                Error::format(
                    sd.source.clone(),
                    format!("the stored config says {what} = {stored} but the tensors imply {tensors}"),
                )
            };
            for (what, a, b) in
                [("descriptor_dim", s.descriptor_dim, cfg.descriptor_dim), ("num_stages", s.num_stages, cfg.num_stages)]
            {
                if a != b {
                    return Err(contradiction(what, a.to_string(), b.to_string()));
                }
            }
            if s.side_info != cfg.side_info {
                return Err(contradiction("side_info", s.side_info.name().into(), cfg.side_info.name().into()));
            }
            if s.residual != cfg.residual {
                let implied = if cfg.residual { "true (mix_coefs present)" } else { "false (no mix_coefs)" };
                return Err(contradiction("residual", s.residual.to_string(), implied.into()));
            }
            if s.encoder_hidden != cfg.encoder_hidden {
                return Err(contradiction(
                    "encoder_hidden",
                    format!("{:?}", s.encoder_hidden),
                    format!("{:?} (positional_encoding.encoder.*.weight)", cfg.encoder_hidden),
                ));
            }
            if favor_heads.is_some() && s.num_heads != cfg.num_heads && hints.num_heads.is_none() {
                return Err(contradiction("num_heads", s.num_heads.to_string(), cfg.num_heads.to_string()));
            }
        }
        cfg.check_keys(sd)?;
        Ok(cfg)
    }

    /// Checks the numeric settings: Sinkhorn iterations in `1..=`[`MAX_SINKHORN_ITERS`], the
    /// regularisation in [`SINKHORN_REG_RANGE`], the match threshold a confidence in `[0, 1]`
    /// (NaN fails every one of these tests). `what` names the config in the error.
    pub fn check_numbers(&self, what: &str) -> Result<()> {
        check_number_fields(what, Some(self.sinkhorn_iters), Some(self.sinkhorn_reg), Some(self.match_threshold))
    }

    /// Every state-dict key this config reads (BatchNorm's `num_batches_tracked` excluded).
    pub fn expected_keys(&self) -> BTreeSet<String> {
        let mut keys = BTreeSet::new();
        let conv = |keys: &mut BTreeSet<String>, p: String| {
            keys.insert(format!("{p}.weight"));
            keys.insert(format!("{p}.bias"));
        };
        let bn = |keys: &mut BTreeSet<String>, p: String| {
            for n in ["weight", "bias", "running_mean", "running_var"] {
                keys.insert(format!("{p}.{n}"));
            }
        };
        let hidden = self.encoder_hidden.len();
        for i in 0..hidden {
            conv(&mut keys, format!("positional_encoding.encoder.{}", 3 * i));
            bn(&mut keys, format!("positional_encoding.encoder.{}", 3 * i + 2));
        }
        conv(&mut keys, format!("positional_encoding.encoder.{}", 3 * hidden));
        for l in 0..2 * self.num_stages {
            let p = format!("attention_gnn.layers.{l}.module");
            for n in ["in_proj_q", "in_proj_k", "in_proj_v", "out_proj"] {
                conv(&mut keys, format!("{p}.mha.{n}"));
            }
            if self.attention.is_favor() {
                keys.insert(format!("{p}.mha.attention_func.projection_matrix"));
            }
            conv(&mut keys, format!("{p}.fc.0"));
            bn(&mut keys, format!("{p}.fc.2"));
            conv(&mut keys, format!("{p}.fc.3"));
        }
        conv(&mut keys, "linear_proj".into());
        if self.residual {
            keys.insert("mix_coefs".into());
        }
        keys.insert("dustbin_score".into());
        keys
    }

    /// Fails on keys this config would not read (as PyTorch's strict `load_state_dict`).
    pub fn check_keys(&self, sd: &StateDict) -> Result<()> {
        let expected = self.expected_keys();
        let unexpected: Vec<&String> =
            sd.tensors.keys().filter(|k| !expected.contains(*k) && !k.ends_with(".num_batches_tracked")).collect();
        if !unexpected.is_empty() {
            let shown: Vec<_> = unexpected.iter().take(5).map(|s| quoted_name(s)).collect();
            return Err(Error::format(
                sd.source.clone(),
                format!(
                    "{} unexpected tensor(s) for an OpenGlue matcher with {} stages: {}{}",
                    unexpected.len(),
                    self.num_stages,
                    shown.join(", "),
                    if unexpected.len() > 5 { ", …" } else { "" }
                ),
            ));
        }
        Ok(())
    }

    /// The paper's default matcher for descriptors of width `d`: 9 stages, 4 heads, softmax,
    /// residual, encoder `[32, 64, 128]`.
    pub fn paper_default(d: usize, side_info: SideInfoMethod) -> MatcherConfig {
        MatcherConfig {
            descriptor_dim: d,
            num_stages: 9,
            num_heads: 4,
            attention: AttentionKind::Softmax,
            use_offset: false,
            residual: true,
            side_info,
            encoder_hidden: vec![32, 64, 128],
            log_response: false,
            sinkhorn_iters: 20,
            sinkhorn_reg: 1.0,
            match_threshold: 0.2,
        }
    }
}
