//! Bit-identical results across runs and thread counts (1, 2 and 3 rayon threads), for every
//! attention kind, at sizes that span several work units (query tiles, point chunks, Sinkhorn
//! row and column chunks).

mod common;

use common::random_features;
use openglue::features::SideInfoMethod;
use openglue::nn::weights::random::random_state_dict;
use openglue::nn::{AttentionKind, MatcherConfig, OpenGlue};

fn bits(v: &ndarray::Array2<f32>) -> Vec<u32> {
    v.iter().map(|x| x.to_bits()).collect()
}

#[test]
fn results_do_not_depend_on_threads_or_runs() {
    let (m, n, d) = (530, 601, 64);
    let f0 = random_features(m, d, 1, 0.1);
    let f1 = random_features(n, d, 2, 0.1);
    for attention in AttentionKind::ALL {
        let mut cfg = MatcherConfig::paper_default(d, SideInfoMethod::ScaleRotation);
        cfg.num_stages = 2;
        cfg.attention = attention;
        let model = OpenGlue::<f32>::from_state_dict(&random_state_dict(&cfg, 42), cfg).unwrap();
        let mut reference: Option<Vec<u32>> = None;
        for threads in [1, 2, 3, 2, 1] {
            let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
            let out = pool.install(|| model.match_features(&f0, &f1).unwrap());
            let b = bits(&out.log_assignment);
            match &reference {
                None => reference = Some(b),
                Some(r) => assert!(r == &b, "{attention:?}: {threads} threads changed the result"),
            }
        }
    }
}
