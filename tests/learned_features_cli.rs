//! The learned flavours (`dog-affnet-hardnet`, `superpoint`) through the built binary and the
//! library: `--feature-weights` handling and its errors, `extract` equal to the library,
//! `match` end to end on a model trained for the features, a model that does not fit refused
//! before any image work, and the feature cache of `match-pairs` keyed by the weights' hash.
//! The weights are the golden fixtures' random ones (scripts/make_superpoint_fixtures.py,
//! scripts/make_affnet_hardnet_fixtures.py), in the published files' formats.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::sync::Arc;

use openglue::features::SideInfoMethod;
use openglue::nn::weights::random::random_state_dict;
use openglue::nn::weights::save_safetensors;
use openglue::nn::MatcherConfig;
use openglue::pipeline::{ExtractSettings, Extractor, FeatureWeights, Flavour, DOG_AFFNET_HARDNET_FILES};
use serde_json::Value;

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_openglue"))
}

fn fixture(rel: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures").join(rel)
}

fn tmpdir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("openglue-learned-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// Runs and asserts failure (exit 1, no panic); returns stderr.
fn fails(cmd: &mut Command) -> String {
    let o = cmd.output().unwrap();
    let e = stderr(&o);
    assert_eq!(o.status.code(), Some(1), "expected exit 1, got {:?}: {e}", o.status);
    assert!(!e.contains("panicked"), "{e}");
    e
}

fn ok(o: &Output) {
    assert!(o.status.success(), "exit {:?}: {}", o.status, stderr(o));
}

/// `openglue match` of the coffee pair with `--features flavour --feature-weights weights`,
/// writing `out`.
fn match_with(flavour: &str, weights: &Path, out: &Path) -> Command {
    let [a, b] = image_pair();
    let mut cmd = bin();
    cmd.arg("match").args([&a, &b]).args(["--features", flavour, "--feature-weights"]).arg(weights).arg("-o").arg(out);
    cmd
}

const SUPERPOINT_V1: &str = "superpoint/superpoint_v1.pth";
const SUPERPOINT_BN: &str = "superpoint/superpoint_bn.pth.tar";
const AFFNET_DIR: &str = "affnet_hardnet/weights";

fn image_pair() -> [PathBuf; 2] {
    [fixture("match/coffee_a.jpg"), fixture("match/coffee_b_warped.jpg")]
}

/// A random matcher for `d`-wide descriptors with `side_info`, as safetensors with its config.
fn random_model(dir: &Path, d: usize, side_info: SideInfoMethod) -> PathBuf {
    let mut config = MatcherConfig::paper_default(d, side_info);
    config.num_stages = 2;
    let sd = random_state_dict(&config, 7);
    let path = dir.join(format!("model_d{d}_{}.safetensors", side_info.name()));
    std::fs::write(&path, save_safetensors(&sd, &config).unwrap()).unwrap();
    path
}

#[test]
fn learned_flavours_need_their_weights() {
    let [a, b] = image_pair();
    let d = tmpdir("need");
    for flavour in ["superpoint", "dog-affnet-hardnet"] {
        let e = fails(bin().arg("match").args([&a, &b]).args(["--features", flavour, "-o"]).arg(d.join("m.json")));
        assert!(e.contains("--feature-weights") && e.contains(flavour), "{e}");
        assert!(!d.join("m.json").exists());
    }
    let e = fails(bin().arg("extract").arg(&a).args(["--features", "superpoint", "-o"]).arg(d.join("f.safetensors")));
    assert!(e.contains("superpoint_v1.pth"), "{e}");
    // SIFT takes no weights.
    let e = fails(
        bin()
            .arg("match")
            .args([&a, &b])
            .arg("--feature-weights")
            .arg(fixture(SUPERPOINT_V1))
            .arg("-o")
            .arg(d.join("m.json")),
    );
    assert!(e.contains("takes no weights"), "{e}");
    // dog-affnet-hardnet takes a folder with all three files; superpoint a file.
    let e = fails(&mut match_with("dog-affnet-hardnet", &fixture(SUPERPOINT_V1), &d.join("m.json")));
    assert!(e.contains("is not a folder"), "{e}");
    let partial = d.join("partial");
    std::fs::create_dir_all(&partial).unwrap();
    std::fs::copy(fixture(AFFNET_DIR).join("AffNet.pth"), partial.join("AffNet.pth")).unwrap();
    let e = fails(&mut match_with("dog-affnet-hardnet", &partial, &d.join("m.json")));
    assert!(
        e.contains("OriNet.pth") && e.contains("checkpoint_liberty_with_aug.pth") && !e.contains("has no AffNet"),
        "{e}"
    );
    let e = fails(&mut match_with("superpoint", &fixture(AFFNET_DIR), &d.join("m.json")));
    assert!(e.contains("is a folder"), "{e}");
    // Weights of the other learned flavour.
    let e = fails(
        bin()
            .arg("match")
            .args([&a, &b])
            .args(["--features", "superpoint", "--feature-weights"])
            .arg(fixture(AFFNET_DIR).join("AffNet.pth"))
            .arg("-o")
            .arg(d.join("m.json")),
    );
    assert!(e.contains("AffNet.pth"), "{e}");
}

#[test]
fn a_model_that_does_not_fit_is_refused_before_image_work() {
    let d = tmpdir("fit");
    // The default model: D = 128 with scale_rotation side information; SuperPoint gives D = 256
    // without frames: both problems are named.
    let e = fails(&mut match_with("superpoint", &fixture(SUPERPOINT_V1), &d.join("m.json")));
    assert!(e.contains("D = 128") && e.contains("width 256"), "{e}");
    assert!(e.contains("no affine frame") && e.contains("'none'"), "{e}");
    // A D = 256 model that uses scales: only the frame problem.
    let model = random_model(&d, 256, SideInfoMethod::Scale);
    let e = fails(match_with("superpoint", &fixture(SUPERPOINT_V1), &d.join("m.json")).arg("--weights").arg(&model));
    assert!(e.contains("no affine frame") && !e.contains("width 256"), "{e}");
}

fn json(path: &Path) -> Value {
    serde_json::from_slice(&std::fs::read(path).unwrap()).unwrap()
}

#[test]
fn match_runs_end_to_end_on_models_trained_for_the_features() {
    let [a, b] = image_pair();
    let d = tmpdir("e2e");
    let cases: [(&str, PathBuf, PathBuf); 3] = [
        ("superpoint", fixture(SUPERPOINT_V1), random_model(&d, 256, SideInfoMethod::None)),
        ("superpoint", fixture(SUPERPOINT_BN), random_model(&d, 256, SideInfoMethod::None)),
        // AffNet shapes fit a model with affine side information.
        ("dog-affnet-hardnet", fixture(AFFNET_DIR), random_model(&d, 128, SideInfoMethod::Affine)),
    ];
    for (i, (flavour, weights, model)) in cases.iter().enumerate() {
        let out = d.join(format!("m{i}.json"));
        let o = bin()
            .arg("match")
            .args([&a, &b])
            .args(["--features", flavour, "--feature-weights"])
            .arg(weights)
            .arg("--weights")
            .arg(model)
            .args(["--max-keypoints", "300", "--match-threshold", "0.0", "-o"])
            .arg(&out)
            .output()
            .unwrap();
        ok(&o);
        let j = json(&out);
        let k0 = j["keypoints0"].as_array().unwrap().len();
        assert!(k0 > 50 && k0 <= 300, "{flavour}: {k0} keypoints");
        assert!(!j["matches"].as_array().unwrap().is_empty(), "{flavour}: no matches");
        let extract = &j["settings"]["extract"];
        assert_eq!(extract["features"], *flavour);
        assert!(extract["feature_weights_fnv1a64"].as_str().unwrap().len() == 16, "{extract}");
    }
}

fn weights(flavour: Flavour, bn: bool) -> Arc<FeatureWeights> {
    Arc::new(match flavour {
        Flavour::SuperPoint => {
            let p = fixture(if bn { SUPERPOINT_BN } else { SUPERPOINT_V1 });
            FeatureWeights::superpoint(&std::fs::read(&p).unwrap(), &p.display().to_string()).unwrap()
        }
        _ => {
            let dir = fixture(AFFNET_DIR);
            let bytes: Vec<Vec<u8>> =
                DOG_AFFNET_HARDNET_FILES.iter().map(|f| std::fs::read(dir.join(f)).unwrap()).collect();
            FeatureWeights::dog_affnet_hardnet(
                [(&bytes[0], "AffNet.pth"), (&bytes[1], "OriNet.pth"), (&bytes[2], "checkpoint_liberty_with_aug.pth")],
                "weights",
            )
            .unwrap()
        }
    })
}

/// `openglue extract` writes exactly what the library's `Extractor` computes.
#[test]
fn extract_equals_the_library() {
    let image = fixture("match/motorcycle_left.jpg");
    let d = tmpdir("extract");
    for (flavour, path) in
        [(Flavour::SuperPoint, fixture(SUPERPOINT_V1)), (Flavour::DogAffNetHardNet, fixture(AFFNET_DIR))]
    {
        let out = d.join(format!("{}.safetensors", flavour.name()));
        let o = bin()
            .arg("extract")
            .arg(&image)
            .args(["--features", flavour.name(), "--max-keypoints", "500", "--feature-weights"])
            .arg(&path)
            .arg("-o")
            .arg(&out)
            .output()
            .unwrap();
        ok(&o);
        let file = openglue::features::Features::from_safetensors(&std::fs::read(&out).unwrap(), "cli").unwrap();
        let settings = ExtractSettings {
            flavour,
            max_keypoints: 500,
            feature_weights: Some(weights(flavour, false)),
            ..Default::default()
        };
        let lib = Extractor::new(settings).unwrap().extract_encoded(&std::fs::read(&image).unwrap(), "lib").unwrap();
        assert_eq!(file, lib.features, "{}", flavour.name());
        assert!(lib.features.len() > 100 && lib.features.len() <= 500);
        assert_eq!(lib.features.descriptor_dim, if flavour == Flavour::SuperPoint { 256 } else { 128 });
    }
}

/// The feature cache of `match-pairs` is keyed by the weights: other weights re-extract.
#[test]
fn match_pairs_cache_is_keyed_by_the_weights() {
    let d = tmpdir("pairs");
    let img = d.join("img");
    std::fs::create_dir_all(&img).unwrap();
    for (name, src) in [("a.jpg", "match/coffee_a.jpg"), ("b.jpg", "match/coffee_b_warped.jpg")] {
        std::fs::copy(fixture(src), img.join(name)).unwrap();
    }
    std::fs::write(d.join("pairs.txt"), "a.jpg b.jpg\n").unwrap();
    let model = random_model(&d, 256, SideInfoMethod::None);
    let run = |weights: &str, out: &str| -> Value {
        let o = bin()
            .arg("match-pairs")
            .arg(d.join("pairs.txt"))
            .arg("--image-dir")
            .arg(&img)
            .arg("--output")
            .arg(d.join(out))
            .arg("--cache")
            .arg(d.join("cache"))
            .args(["--features", "superpoint", "--max-keypoints", "200", "--feature-weights"])
            .arg(fixture(weights))
            .arg("--weights")
            .arg(&model)
            .output()
            .unwrap();
        ok(&o);
        json(&d.join(out).join("summary.json"))
    };
    let first = run(SUPERPOINT_V1, "out1");
    assert_eq!(first["images_extracted"], 2, "{first}");
    let again = run(SUPERPOINT_V1, "out2");
    assert_eq!(again["images_from_cache"], 2, "{again}");
    let other = run(SUPERPOINT_BN, "out3");
    assert_eq!(other["images_extracted"], 2, "{other}");
    assert_eq!(other["images_from_cache"], 0, "{other}");
}

/// `match-features` reads the flavour a features file was extracted with and refuses a model whose
/// side information SuperPoint keypoints cannot give; a model for them matches.
#[test]
fn match_features_refuses_frames_superpoint_lacks() {
    let d = tmpdir("match-features");
    let f = d.join("sp.safetensors");
    ok(&bin()
        .arg("extract")
        .arg(fixture("match/coffee_a.jpg"))
        .args(["--features", "superpoint", "--max-keypoints", "200", "--feature-weights"])
        .arg(fixture(SUPERPOINT_V1))
        .arg("-o")
        .arg(&f)
        .output()
        .unwrap());
    let run = |model: &Path| {
        bin()
            .arg("match-features")
            .arg("--weights")
            .arg(model)
            .arg("--features0")
            .arg(&f)
            .arg("--features1")
            .arg(&f)
            .arg("-o")
            .arg(d.join("m.json"))
            .output()
            .unwrap()
    };
    let o = run(&random_model(&d, 256, SideInfoMethod::Rotation));
    assert_eq!(o.status.code(), Some(1));
    let e = stderr(&o);
    assert!(e.contains("superpoint features") && e.contains("no affine frame") && e.contains("'rotation'"), "{e}");
    ok(&run(&random_model(&d, 256, SideInfoMethod::None)));
    let m = json(&d.join("m.json"));
    assert_eq!(m["matches0"].as_array().unwrap().len(), 200, "one entry per keypoint of image 0");
}
