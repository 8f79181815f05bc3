//! Seeded random weights with OpenGlue's key names, for benchmarks and property tests.
//!
//! Convolutions are drawn uniformly in `±1/sqrt(fan_in)` (PyTorch's default initialisation range),
//! BatchNorm statistics and affine parameters away from the identity, FAVOR projection matrices
//! Gaussian. The generator is SplitMix64, so a seed gives the same weights on every platform.

use crate::core::rng::SplitMix64;
use crate::core::tensor::{StateDict, Tensor};
use crate::nn::config::MatcherConfig;

/// A complete state dict for `config` (values rounded to f32, as a PyTorch checkpoint holds).
pub fn random_state_dict(config: &MatcherConfig, seed: u64) -> StateDict {
    let mut rng = SplitMix64(seed);
    let mut sd = StateDict::new(format!("<random weights, seed {seed}>"));
    let put = |sd: &mut StateDict, key: String, shape: Vec<usize>, f: &mut dyn FnMut() -> f64| {
        let n = shape.iter().product();
        let data = (0..n).map(|_| f() as f32 as f64).collect();
        sd.tensors.insert(key, Tensor::new(shape, data));
    };
    let conv = |sd: &mut StateDict, rng: &mut SplitMix64, p: &str, i: usize, o: usize| {
        let b = 1.0 / (i as f64).sqrt();
        put(sd, format!("{p}.weight"), vec![o, i, 1], &mut || rng.range(-b, b));
        put(sd, format!("{p}.bias"), vec![o], &mut || rng.range(-b, b));
    };
    fn bn(sd: &mut StateDict, rng: &mut SplitMix64, p: &str, c: usize) {
        let mut put = |key: &str, f: &mut dyn FnMut(&mut SplitMix64) -> f64| {
            let data = (0..c).map(|_| f(rng) as f32 as f64).collect();
            sd.tensors.insert(format!("{p}.{key}"), Tensor::new(vec![c], data));
        };
        put("weight", &mut |r| r.range(0.5, 1.5));
        put("bias", &mut |r| r.range(-0.1, 0.1));
        put("running_mean", &mut |r| r.range(-0.3, 0.3));
        put("running_var", &mut |r| r.range(0.5, 2.0));
        sd.tensors.insert(format!("{p}.num_batches_tracked"), Tensor::new(vec![], vec![100.0]));
    }
    let d = config.descriptor_dim;
    let mut widths = vec![config.side_info.encoder_input_dim()];
    widths.extend(&config.encoder_hidden);
    widths.push(d);
    for l in 1..widths.len() {
        conv(&mut sd, &mut rng, &format!("positional_encoding.encoder.{}", 3 * (l - 1)), widths[l - 1], widths[l]);
        if l + 1 < widths.len() {
            bn(&mut sd, &mut rng, &format!("positional_encoding.encoder.{}", 3 * (l - 1) + 2), widths[l]);
        }
    }
    let dh = d / config.num_heads;
    for l in 0..2 * config.num_stages {
        let p = format!("attention_gnn.layers.{l}.module");
        for n in ["in_proj_q", "in_proj_k", "in_proj_v", "out_proj"] {
            conv(&mut sd, &mut rng, &format!("{p}.mha.{n}"), d, d);
        }
        if config.attention.is_favor() {
            put(&mut sd, format!("{p}.mha.attention_func.projection_matrix"), vec![2 * dh, dh], &mut || rng.normal());
        }
        conv(&mut sd, &mut rng, &format!("{p}.fc.0"), 2 * d, 2 * d);
        bn(&mut sd, &mut rng, &format!("{p}.fc.2"), 2 * d);
        conv(&mut sd, &mut rng, &format!("{p}.fc.3"), 2 * d, d);
    }
    conv(&mut sd, &mut rng, "linear_proj", d, d);
    if config.residual {
        put(&mut sd, "mix_coefs".into(), vec![d, 1], &mut || rng.normal());
    }
    put(&mut sd, "dustbin_score".into(), vec![], &mut || 1.0);
    sd
}
