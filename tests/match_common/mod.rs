//! Helpers shared by tests/match_cli.rs and tests/match_pairs_cli.rs.

use std::path::{Path, PathBuf};

use openglue::nn::weights::{load_weights, save_safetensors};

pub fn fixture(rel: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures").join(rel)
}

/// The default model with its residual mix turned fully to the local descriptors
/// (`mix_coefs = −40`, α = sigmoid(−40) ≈ 4e−18): it matches RootSIFT descriptors by mutual
/// nearest neighbour through Sinkhorn, whatever the (re)trained GNN weights are. Tests that assert
/// match *quality* use it, so they do not depend on the state of the default model's training.
pub fn descriptor_only_model(dir: &Path) -> PathBuf {
    let src = fixture("models/default.safetensors");
    let w = load_weights(&std::fs::read(&src).unwrap(), "default.safetensors").unwrap();
    let mut sd = w.state_dict;
    let mix = sd.tensors.get_mut("mix_coefs").expect("the default model is residual");
    mix.data.iter_mut().for_each(|v| *v = -40.0);
    let config = w.config.expect("the default model stores its config");
    let path = dir.join("descriptor_only.safetensors");
    std::fs::write(&path, save_safetensors(&sd, &config).unwrap()).unwrap();
    path
}
