//! The `openglue` command line: `match-features` and `convert` on the golden fixtures, and clear
//! errors (non-zero exit, message naming the file) for bad input.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use openglue::io::safetensors::read_safetensors;

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_openglue"))
}

fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures")
}

fn tmpdir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("openglue-cli-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn run(cmd: &mut Command) -> Output {
    let out = cmd.output().expect("binary runs");
    if !out.status.success() {
        eprintln!("stderr: {}", String::from_utf8_lossy(&out.stderr));
    }
    out
}

fn expected_matches(case: &Path) -> Vec<i64> {
    let e = read_safetensors(&std::fs::read(case.join("expected.safetensors")).unwrap(), "e").unwrap();
    e.tensors["matches0"].data.iter().map(|&v| v as i64).collect()
}

fn json_matches(path: &Path) -> (Vec<i64>, serde_json::Value) {
    let j: serde_json::Value = serde_json::from_slice(&std::fs::read(path).unwrap()).unwrap();
    let m = j["matches0"].as_array().unwrap().iter().map(|v| v.as_i64().unwrap()).collect();
    (m, j)
}

/// `openglue match-features` on a fixture case's features with `weights`, extra flags and output.
fn match_case(case: &Path, weights: &Path, extra: &[&str], output: &Path) -> Output {
    run(bin()
        .arg("match-features")
        .arg("--weights")
        .arg(weights)
        .arg("--features0")
        .arg(case.join("features0.safetensors"))
        .arg("--features1")
        .arg(case.join("features1.safetensors"))
        .args(extra)
        .arg("--output")
        .arg(output))
}

#[test]
fn match_features_reproduces_the_pytorch_fixture() {
    let case = fixtures().join("matcher/paper_d128_h4_scale_rotation");
    let dir = tmpdir("match");
    let out_json = dir.join("m.json");
    let scores = dir.join("s.safetensors");
    let scores_arg = scores.to_str().unwrap();
    let flags = ["--attention", "softmax", "--heads", "4", "--match-threshold", "0.2", "--dump-scores", scores_arg];
    let o = match_case(&case, &case.join("model.safetensors"), &flags, &out_json);
    assert!(o.status.success());
    let (m, j) = json_matches(&out_json);
    assert_eq!(m, expected_matches(&case));
    assert_eq!(j["num_matches"].as_u64().unwrap() as usize, m.iter().filter(|&&v| v >= 0).count());
    assert_eq!(j["matching_scores0"].as_array().unwrap().len(), 200);
    assert_eq!(j["matches1"].as_array().unwrap().len(), 250);

    let dumped = read_safetensors(&std::fs::read(&scores).unwrap(), "dump").unwrap();
    let want = read_safetensors(&std::fs::read(case.join("expected.safetensors")).unwrap(), "e").unwrap();
    let (a, b) = (&dumped.tensors["log_assignment"], &want.tensors["log_assignment"]);
    assert_eq!(a.shape, vec![201, 251]);
    let worst = a.data.iter().zip(&b.data).map(|(x, y)| (x - y).abs()).fold(0.0, f64::max);
    assert!(worst <= 1e-4, "dumped log assignment differs by {worst}");

    // f64 arithmetic gives the same matches.
    let out64 = dir.join("m64.json");
    let o = match_case(&case, &case.join("model.safetensors"), &["--precision", "f64"], &out64);
    assert!(o.status.success());
    assert_eq!(json_matches(&out64).0, expected_matches(&case));
}

#[test]
fn converted_checkpoint_needs_no_flags() {
    let dir = tmpdir("convert");
    let converted = dir.join("model.safetensors");
    // The Lightning checkpoint's model has 2 heads, which its shapes cannot tell.
    let o = run(bin()
        .arg("convert")
        .arg(fixtures().join("weights/lightning.ckpt"))
        .args(["--heads", "2", "-o"])
        .arg(&converted));
    assert!(o.status.success());
    let meta = read_safetensors(&std::fs::read(&converted).unwrap(), "c").unwrap().metadata;
    let cfg: serde_json::Value = serde_json::from_str(&meta["openglue_config"]).unwrap();
    assert_eq!(cfg["num_heads"], 2);
    assert_eq!(cfg["side_info"], "scale_rotation");
    assert_eq!(cfg["residual"], true);

    let case = fixtures().join("weights/lightning_case");
    for weights in [converted.clone(), fixtures().join("weights/lightning.ckpt")] {
        let out = dir.join("m.json");
        let flags: &[&str] = if weights.extension().unwrap() == "ckpt" { &["--heads", "2"] } else { &[] };
        let o = match_case(&case, &weights, flags, &out);
        assert!(o.status.success(), "{}", weights.display());
        assert_eq!(json_matches(&out).0, expected_matches(&case), "{}", weights.display());
    }
}

#[test]
fn favor_heads_are_inferred_from_the_projection_matrix() {
    let case = fixtures().join("matcher/favor_relu_h4_perhead_scale_rotation");
    let dir = tmpdir("favor");
    let out = dir.join("m.json");
    let o = match_case(&case, &case.join("model.safetensors"), &["--use-offset"], &out);
    assert!(o.status.success());
    let (m, j) = json_matches(&out);
    assert_eq!(j["config"]["num_heads"], 4);
    assert_eq!(j["config"]["attention"], "favor_relu");
    assert_eq!(m, expected_matches(&case));
}

#[test]
fn attention_accepts_openglue_and_kebab_spellings() {
    // OpenGlue's configs say favor_relu / favor_softmax; the CLI's own names are kebab-case.
    let dir = tmpdir("spellings");
    for (case, names) in [
        ("favor_relu_h4_perhead_scale_rotation", ["favor_relu", "favor-relu"]),
        ("favor_softmax_h2_perhead_scale", ["favor_softmax", "favor-softmax"]),
    ] {
        let case = fixtures().join("matcher").join(case);
        let json: serde_json::Value = serde_json::from_slice(&std::fs::read(case.join("case.json")).unwrap()).unwrap();
        let mut flags = vec!["--heads".to_string(), json["heads"].to_string()];
        if json["use_offset"] == true {
            flags.push("--use-offset".into());
        }
        if json["log_response"] == true {
            flags.push("--log-response".into());
        }
        for name in names {
            let out = dir.join(format!("{name}.json"));
            let mut args: Vec<&str> = flags.iter().map(String::as_str).collect();
            args.extend(["--attention", name]);
            let o = match_case(&case, &case.join("model.safetensors"), &args, &out);
            assert!(o.status.success(), "--attention {name}: {}", String::from_utf8_lossy(&o.stderr));
            let (m, j) = json_matches(&out);
            assert_eq!(j["config"]["attention"], names[0], "--attention {name}");
            assert_eq!(m, expected_matches(&case), "--attention {name}");
        }
    }
    let o = bin().args(["match-features", "--attention", "favor-rel"]).output().unwrap();
    assert_eq!(o.status.code(), Some(2), "an unknown spelling is a usage error");
}

fn refs(v: &[std::ffi::OsString]) -> Vec<&std::ffi::OsStr> {
    v.iter().map(|s| s.as_os_str()).collect()
}

fn expect_failure(args: &[&std::ffi::OsStr], needles: &[&str]) {
    let o = bin().args(args).output().unwrap();
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success(), "succeeded: {args:?}");
    assert_eq!(o.status.code(), Some(1), "exit code for {args:?}: {stderr}");
    assert!(!stderr.contains("panicked"), "{stderr}");
    for n in needles {
        assert!(stderr.contains(n), "stderr lacks '{n}': {stderr}");
    }
}

#[test]
fn bad_inputs_are_clear_errors() {
    let dir = tmpdir("errors");
    let case = fixtures().join("matcher/softmax_h2_residual_scale_rotation");
    let w = case.join("model.safetensors");
    let f0 = case.join("features0.safetensors");
    let f1 = case.join("features1.safetensors");
    let out = dir.join("m.json");
    let os = |p: &Path| p.as_os_str().to_owned();
    let mf = |w: &Path, f0: &Path, f1: &Path, extra: &[&str]| -> Vec<std::ffi::OsString> {
        let mut v: Vec<std::ffi::OsString> = ["match-features", "--weights"].iter().map(Into::into).collect();
        v.push(os(w));
        v.push("--features0".into());
        v.push(os(f0));
        v.push("--features1".into());
        v.push(os(f1));
        v.extend(extra.iter().map(Into::into));
        v.push("--output".into());
        v.push(os(&out));
        v
    };

    // Missing weights file.
    let missing = dir.join("nope.safetensors");
    let a = mf(&missing, &f0, &f1, &[]);
    expect_failure(&refs(&a), &["nope.safetensors", "cannot read"]);

    // Garbage weights.
    let garbage = dir.join("garbage.bin");
    std::fs::write(&garbage, b"this is not a model").unwrap();
    let a = mf(&garbage, &f0, &f1, &[]);
    expect_failure(&refs(&a), &["garbage.bin", "unrecognised weights format"]);

    // Truncated Lightning checkpoint.
    let ckpt = std::fs::read(fixtures().join("weights/lightning.ckpt")).unwrap();
    let truncated = dir.join("truncated.ckpt");
    std::fs::write(&truncated, &ckpt[..ckpt.len() / 2]).unwrap();
    let a = mf(&truncated, &f0, &f1, &[]);
    expect_failure(&refs(&a), &["truncated.ckpt"]);

    // Features whose descriptor width does not fit the model (the D=128 case's features).
    let wide = fixtures().join("matcher/paper_d128_h4_scale_rotation/features0.safetensors");
    let a = mf(&w, &wide, &f1, &[]);
    expect_failure(&refs(&a), &["width 128", "D = 32"]);

    // A features file that is a weights file.
    let a = mf(&w, &w, &f1, &[]);
    expect_failure(&refs(&a), &["model.safetensors", "keypoints"]);

    // Softmax attention asked of FAVOR weights.
    let fw = fixtures().join("matcher/favor_relu_h1_rotation/model.safetensors");
    let a = mf(&fw, &f0, &f1, &["--attention", "softmax"]);
    expect_failure(&refs(&a), &["projection", "favor"]);

    // Heads that do not divide D.
    let a = mf(&w, &f0, &f1, &["--heads", "3"]);
    expect_failure(&refs(&a), &["3 attention heads"]);

    // An output that names an input is refused and the input is left intact.
    let copy = dir.join("features0.safetensors");
    std::fs::copy(&f0, &copy).unwrap();
    let before = std::fs::read(&copy).unwrap();
    let mut a = mf(&w, &copy, &f1, &[]);
    let n = a.len();
    a[n - 1] = os(&copy);
    expect_failure(&refs(&a), &["also an input"]);
    assert_eq!(std::fs::read(&copy).unwrap(), before);

    // Convert: a state dict with an unexpected key.
    let a: Vec<std::ffi::OsString> = vec!["convert".into(), os(&garbage), "-o".into(), os(&dir.join("x.safetensors"))];
    expect_failure(&refs(&a), &["garbage.bin"]);
}
