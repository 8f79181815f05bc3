//! Bit-identical results across runs and thread counts (1, 2 and 3 rayon threads), for every
//! attention kind, at sizes that span several work units (query tiles, point chunks, Sinkhorn
//! row and column chunks).

use openglue::features::laf::laf_from_center_scale_ori;
use openglue::features::{Features, SideInfoMethod};
use openglue::nn::weights::random::{random_state_dict, SplitMix64};
use openglue::nn::{AttentionKind, MatcherConfig, OpenGlue};

fn features(n: usize, d: usize, seed: u64) -> Features {
    let mut rng = SplitMix64(seed);
    let keypoints: Vec<[f32; 2]> =
        (0..n).map(|_| [rng.range(0.0, 959.0) as f32, rng.range(0.0, 719.0) as f32]).collect();
    let lafs = keypoints
        .iter()
        .map(|&c| laf_from_center_scale_ori(c, rng.range(2.0, 30.0) as f32, rng.range(-3.1, 3.1) as f32))
        .collect();
    Features {
        responses: (0..n).map(|_| rng.range(0.01, 0.1) as f32).collect(),
        descriptors: (0..n * d).map(|_| rng.normal() as f32 * 0.1).collect(),
        descriptor_dim: d,
        image_size: [960, 720],
        keypoints,
        lafs,
    }
}

fn bits(v: &ndarray::Array2<f32>) -> Vec<u32> {
    v.iter().map(|x| x.to_bits()).collect()
}

#[test]
fn results_do_not_depend_on_threads_or_runs() {
    let (m, n, d) = (530, 601, 64);
    let f0 = features(m, d, 1);
    let f1 = features(n, d, 2);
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
