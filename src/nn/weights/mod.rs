//! Reading model weights: safetensors (optionally with a stored [`MatcherConfig`]), and PyTorch
//! checkpoints — Lightning `.ckpt` and plain `.pth` state dicts, zip or legacy format — through a
//! safe pickle reader.

pub mod random;

use std::collections::HashMap;

use crate::core::error::{Error, Result};
use crate::core::tensor::StateDict;
use crate::core::text::shorten;
use crate::io::safetensors::{looks_like_safetensors, read_safetensors, write_safetensors, OwnedTensor};
use crate::io::torch;
use crate::nn::config::{MatcherConfig, CONFIG_METADATA_KEY};

/// A state dict and, for converted safetensors files, the config stored with it.
#[derive(Debug, Clone)]
pub struct LoadedWeights {
    /// The tensors by OpenGlue's key names (`superglue.` prefix removed), widened to f64.
    pub state_dict: StateDict,
    /// The config stored in a converted safetensors file's metadata; `None` for torch checkpoints
    /// and safetensors files without one.
    pub config: Option<MatcherConfig>,
}

/// The prefix OpenGlue's Lightning module puts before the matcher's keys.
pub const LIGHTNING_PREFIX: &str = "superglue.";

/// Reads weights from memory, telling the format from the bytes: safetensors, or a torch
/// checkpoint, zip or legacy (Lightning `.ckpt`: its `state_dict`, keys with the `superglue.`
/// prefix; `.pth`: a plain state dict; see [`torch::read_torch_checkpoint`]). Keys under
/// `superglue.` are kept with the prefix removed and all other keys are dropped when any key has
/// that prefix.
pub fn load_weights(bytes: &[u8], source: &str) -> Result<LoadedWeights> {
    let (sd, config) = if torch::is_zip(bytes) || torch::is_legacy_torch(bytes) {
        (torch::read_torch_checkpoint(bytes, source)?, None)
    } else if looks_like_safetensors(bytes) {
        let c = read_safetensors(bytes, source)?;
        let config = match c.metadata.get(CONFIG_METADATA_KEY) {
            Some(json) => Some(parse_stored_config(json, source)?),
            None => None,
        };
        (StateDict { source: source.into(), tensors: c.tensors }, config)
    } else if bytes.is_empty() {
        return Err(Error::format(source, "the weights file is empty"));
    } else if bytes[0] == 0x80 {
        // It starts like a pickle: the torch reader's error says what is wrong with it.
        (torch::read_torch_checkpoint(bytes, source)?, None)
    } else {
        return Err(Error::format(
            source,
            "unrecognised weights format: expected safetensors or a PyTorch checkpoint (.ckpt/.pth)",
        ));
    };
    let sd =
        if sd.tensors.keys().any(|k| k.starts_with(LIGHTNING_PREFIX)) { sd.strip_prefix(LIGHTNING_PREFIX) } else { sd };
    if sd.tensors.is_empty() {
        return Err(Error::format(source, "the file holds no tensors"));
    }
    Ok(LoadedWeights { state_dict: sd, config })
}

/// Parses the config JSON a converted safetensors file stores under [`CONFIG_METADATA_KEY`];
/// `source` names the file in errors, which keep the JSON error as their source.
pub fn parse_stored_config(json: &str, source: &str) -> Result<MatcherConfig> {
    serde_json::from_str::<MatcherConfig>(json).map_err(|e| {
        // serde_json quotes an offending string value whole: a huge one is cut.
        let why = shorten(&e.to_string(), 300);
        Error::format_with_source(source, format!("metadata '{CONFIG_METADATA_KEY}' is not a valid config: {why}"), e)
    })
}

/// Serialises a state dict and its config as safetensors (what `openglue convert` writes). Tensors
/// whose values are all exact in f32 are stored as F32 (`num_batches_tracked` as I64), others as
/// F64, so converting never changes a value.
pub fn save_safetensors(sd: &StateDict, config: &MatcherConfig) -> Result<Vec<u8>> {
    let tensors = sd
        .tensors
        .iter()
        .map(|(k, t)| {
            let owned = if k.ends_with("num_batches_tracked") && t.data.iter().all(|v| v.fract() == 0.0) {
                OwnedTensor::i64(t.shape.clone(), t.data.iter().map(|&v| v as i64))
            } else if t.data.iter().all(|&v| (v as f32) as f64 == v || v.is_nan()) {
                OwnedTensor::f32(t.shape.clone(), t.data.iter().map(|&v| v as f32))
            } else {
                OwnedTensor::f64(t.shape.clone(), t.data.iter().copied())
            };
            (k.clone(), owned)
        })
        .collect();
    let mut meta = HashMap::new();
    meta.insert(CONFIG_METADATA_KEY.to_string(), serde_json::to_string(config).expect("config serialises"));
    meta.insert("format".to_string(), "openglue-rs matcher weights".to_string());
    write_safetensors(tensors, Some(meta))
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::error::Error as _;

    #[test]
    fn an_invalid_stored_config_keeps_the_json_error_as_source() {
        let tensor = OwnedTensor::f32(vec![1], [1.0]);
        let meta = HashMap::from([(CONFIG_METADATA_KEY.to_string(), "{\"descriptor_dim\": ".to_string())]);
        let bytes = write_safetensors(vec![("dustbin_score".into(), tensor)], Some(meta)).unwrap();
        let e = load_weights(&bytes, "bad.safetensors").unwrap_err();
        let text = e.to_string();
        assert!(text.starts_with("bad.safetensors: metadata 'openglue_config' is not a valid config: "), "{text}");
        let json = e.source().and_then(|s| s.downcast_ref::<serde_json::Error>()).expect("a serde_json::Error source");
        assert!(json.is_eof(), "{json}");
        assert!(text.ends_with(&json.to_string()), "{text}");
    }

    #[test]
    fn legacy_torch_files_are_recognised() {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/weights/torch_legacy/batchnorm.pth");
        let w = load_weights(&std::fs::read(path).unwrap(), "bn.pth").unwrap();
        assert_eq!(w.state_dict.expect("1.num_batches_tracked", &[]).unwrap().data, vec![3.0]);
        // A pickle that is not a torch.save file gets the torch reader's explanation.
        let e = load_weights(b"\x80\x02}q\x00.", "p.pkl").unwrap_err().to_string();
        assert!(e.contains("nor a legacy torch.save file (its first pickle holds a dict"), "{e}");
    }

    #[test]
    fn a_huge_string_in_the_stored_config_is_not_echoed_whole() {
        let json = format!(r#"{{"descriptor_dim": 4, "attention": "{}"}}"#, "x".repeat(1_000_000));
        let e = parse_stored_config(&json, "big.safetensors").unwrap_err().to_string();
        assert!(
            e.starts_with("big.safetensors: metadata 'openglue_config' is not a valid config: unknown variant"),
            "{e}"
        );
        assert!(e.len() < 500, "{} bytes of error", e.len());
    }
}
