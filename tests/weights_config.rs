//! Weight loading: config inference from shapes, and errors that name the file, the key, the
//! expected and the found shape; safetensors conversion round trip.

use openglue::core::Tensor;
use openglue::features::SideInfoMethod;
use openglue::nn::weights::random::random_state_dict;
use openglue::nn::weights::{load_weights, save_safetensors};
use openglue::nn::{AttentionKind, ConfigHints, MatcherConfig, OpenGlue};

fn config(attention: AttentionKind, heads: usize) -> MatcherConfig {
    let mut c = MatcherConfig::paper_default(32, SideInfoMethod::Affine);
    c.num_stages = 2;
    c.num_heads = heads;
    c.attention = attention;
    c.encoder_hidden = vec![16, 32];
    c
}

#[test]
fn config_is_inferred_from_shapes() {
    for side in SideInfoMethod::ALL {
        for (attention, heads) in
            [(AttentionKind::Softmax, 4), (AttentionKind::FavorRelu, 2), (AttentionKind::FavorSoftmax, 1)]
        {
            let mut c = config(attention, heads);
            c.side_info = side;
            c.residual = side != SideInfoMethod::Scale;
            let sd = random_state_dict(&c, 5);
            let hints = ConfigHints {
                attention: (attention == AttentionKind::FavorSoftmax).then_some(attention),
                ..Default::default()
            };
            let got = MatcherConfig::infer(&sd, None, &hints).unwrap();
            assert_eq!(got, c, "{side:?} {attention:?}");
        }
    }
}

#[test]
fn shape_mismatch_names_file_key_and_shapes() {
    let c = config(AttentionKind::Softmax, 4);
    let mut sd = random_state_dict(&c, 1);
    sd.source = "my_model.ckpt".into();
    let key = "attention_gnn.layers.1.module.mha.in_proj_v.weight";
    sd.tensors.insert(key.into(), Tensor::new(vec![32, 31, 1], vec![0.0; 32 * 31]));
    let e = OpenGlue::<f32>::from_state_dict(&sd, c.clone()).unwrap_err().to_string();
    assert!(
        e.contains("my_model.ckpt") && e.contains(key) && e.contains("[32, 31, 1]") && e.contains("[32, 32, 1]"),
        "{e}"
    );

    let mut sd = random_state_dict(&c, 1);
    sd.source = "my_model.ckpt".into();
    sd.tensors.remove("attention_gnn.layers.2.module.fc.2.running_var");
    let e = OpenGlue::<f32>::from_state_dict(&sd, c.clone()).unwrap_err().to_string();
    assert!(e.contains("my_model.ckpt") && e.contains("fc.2.running_var") && e.contains("missing"), "{e}");

    let mut sd = random_state_dict(&c, 1);
    sd.tensors.insert("attention_gnn.layers.0.module.extra.weight".into(), Tensor::new(vec![1], vec![0.0]));
    let e = MatcherConfig::infer(&sd, None, &ConfigHints::default()).unwrap_err().to_string();
    assert!(e.contains("unexpected") && e.contains("extra.weight"), "{e}");

    let mut sd = random_state_dict(&c, 1);
    sd.tensors.insert("positional_encoding.encoder.0.weight".into(), Tensor::new(vec![16, 7, 1], vec![0.0; 112]));
    let e = MatcherConfig::infer(&sd, None, &ConfigHints::default()).unwrap_err().to_string();
    assert!(e.contains("7 inputs"), "{e}");
}

#[test]
fn conversion_round_trips_values_and_config() {
    let mut c = config(AttentionKind::Linear, 2);
    c.use_offset = true;
    c.log_response = true;
    let sd = random_state_dict(&c, 9);
    let bytes = save_safetensors(&sd, &c).unwrap();
    let back = load_weights(&bytes, "converted.safetensors").unwrap();
    assert_eq!(back.config.as_ref(), Some(&c));
    assert_eq!(back.state_dict.tensors, sd.tensors);
    // The stored config needs no hints, and hints still override it.
    assert_eq!(MatcherConfig::infer(&back.state_dict, back.config.as_ref(), &ConfigHints::default()).unwrap(), c);
    let hints = ConfigHints { use_offset: Some(false), ..Default::default() };
    assert!(!MatcherConfig::infer(&back.state_dict, back.config.as_ref(), &hints).unwrap().use_offset);
}

#[test]
fn favor_heads_conflict_is_an_error() {
    let c = config(AttentionKind::FavorRelu, 2);
    let sd = random_state_dict(&c, 3);
    let hints = ConfigHints { num_heads: Some(4), ..Default::default() };
    let e = MatcherConfig::infer(&sd, None, &hints).unwrap_err().to_string();
    assert!(e.contains("projection_matrix") && e.contains("4 heads"), "{e}");
}
