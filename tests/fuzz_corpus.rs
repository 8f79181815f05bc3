//! The fuzz targets' committed seed corpora (fuzz/corpus/<target>/), run through the very checks the fuzz targets run
//! (fuzz/src/checks.rs), so that `cargo test` catches a parser regression on them without a
//! fuzzer. Every seed is a valid input and must be accepted; every truncation of a seed must be
//! handled without a panic (accepted or rejected with a short error).
#![cfg(feature = "images")]

#[path = "../fuzz/src/checks.rs"]
#[allow(dead_code)]
mod checks;

use std::path::{Path, PathBuf};

type Check = fn(&[u8]) -> bool;

const TARGETS: [(&str, Check); 8] = [
    ("torch_checkpoint", checks::torch_checkpoint),
    ("safetensors_weights", checks::safetensors_weights),
    ("features_file", checks::features_file),
    ("image_decode", checks::image_decode),
    ("correspondences_csv", checks::correspondences_csv),
    ("batch_jsonl", checks::batch_jsonl),
    ("pairs_file", checks::pairs_file),
    ("model_config", checks::model_config),
];

fn files(dir: &Path) -> Vec<(PathBuf, Vec<u8>)> {
    let Ok(entries) = std::fs::read_dir(dir) else { return Vec::new() };
    let mut out: Vec<_> = entries
        .map(|e| e.unwrap().path())
        .filter(|p| p.is_file())
        .map(|p| {
            let data = std::fs::read(&p).unwrap();
            (p, data)
        })
        .collect();
    out.sort();
    out
}

fn fuzz_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("fuzz")
}

#[test]
fn every_target_has_seeds_and_accepts_each_of_them() {
    for (target, check) in TARGETS {
        let seeds = files(&fuzz_dir().join("corpus").join(target));
        assert!(!seeds.is_empty(), "no seeds for {target}");
        for (path, data) in seeds {
            assert!(check(&data), "{target}: seed {} was rejected", path.display());
        }
    }
}

#[test]
fn truncated_seeds_are_handled_without_a_panic() {
    for (target, check) in TARGETS {
        for (_, data) in files(&fuzz_dir().join("corpus").join(target)) {
            for k in 0..16 {
                check(&data[..data.len() * k / 16]);
            }
        }
    }
}

#[test]
fn the_fuzz_script_and_the_fuzz_crate_list_every_target() {
    let script = std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("scripts/fuzz.sh")).unwrap();
    let manifest = std::fs::read_to_string(fuzz_dir().join("Cargo.toml")).unwrap();
    for (target, _) in TARGETS {
        assert!(script.contains(target), "scripts/fuzz.sh does not run {target}");
        assert!(manifest.contains(&format!("name = \"{target}\"")), "fuzz/Cargo.toml has no target {target}");
        assert!(fuzz_dir().join(format!("fuzz_targets/{target}.rs")).is_file(), "no fuzz_targets/{target}.rs");
    }
}
