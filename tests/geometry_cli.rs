//! `openglue estimate` through the built binary.

use std::path::{Path, PathBuf};
use std::process::Command;

use openglue::core::SplitMix64;

fn bin() -> &'static str {
    env!("CARGO_BIN_EXE_openglue")
}

fn tmpdir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("openglue-geometry-cli-{name}-{}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// Two views of random 3D points (K = 800, 800, 320, 240; pure x translation, small rotation about y),
/// 20% outliers, 0.5 px noise. Returns the CSV text.
fn scene_csv(n: usize, seed: u64) -> String {
    let mut rng = SplitMix64(seed);
    let (c, s) = (0.05f64.cos(), 0.05f64.sin());
    let mut out = String::from("x0,y0,x1,y1\n\n");
    for i in 0..n {
        let p = [rng.range(-2.0, 2.0), rng.range(-1.5, 1.5), rng.range(4.0, 12.0)];
        let q = [c * p[0] + s * p[2] + 1.0, p[1], -s * p[0] + c * p[2]];
        let a = [800.0 * p[0] / p[2] + 320.0 + 0.5 * rng.normal(), 800.0 * p[1] / p[2] + 240.0 + 0.5 * rng.normal()];
        let mut b =
            [800.0 * q[0] / q[2] + 320.0 + 0.5 * rng.normal(), 800.0 * q[1] / q[2] + 240.0 + 0.5 * rng.normal()];
        if i % 5 == 0 {
            b = [rng.range(0.0, 640.0), rng.range(0.0, 480.0)];
        }
        out.push_str(&format!("{},{},{},{}\n", a[0], a[1], b[0], b[1]));
        if i == 10 {
            out.push_str("   \n");
        }
    }
    out
}

fn run(args: &[&str]) -> (bool, String) {
    let o = Command::new(bin()).args(args).output().unwrap();
    (o.status.success(), String::from_utf8_lossy(&o.stderr).into_owned())
}

fn json(p: &Path) -> serde_json::Value {
    serde_json::from_slice(&std::fs::read(p).unwrap()).unwrap()
}

#[test]
fn estimate_essential_fundamental_homography() {
    let d = tmpdir("ok");
    let csv = d.join("corr.csv");
    std::fs::write(&csv, scene_csv(200, 1)).unwrap();
    let out = d.join("E.json");
    let k = "800,800,320,240";
    let essential = |out: &Path| {
        let args = ["estimate", "essential", "--input", csv.to_str().unwrap(), "--k0", k, "--k1", k];
        run(&[&args[..], &["--threshold", "2", "--seed", "3", "--output", out.to_str().unwrap()]].concat())
    };
    let (ok, err) = essential(&out);
    assert!(ok, "{err}");
    let j = json(&out);
    assert_eq!(j["found"], true);
    assert_eq!(j["inliers"].as_array().unwrap().len(), 200);
    let t: Vec<f64> = j["t"].as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).collect();
    assert!(t[0].abs() > 0.99, "t = {t:?}");
    let r = &j["R"];
    let (rc, rs) = (r[0][0].as_f64().unwrap(), r[0][2].as_f64().unwrap());
    assert!((rc - 0.05f64.cos()).abs() < 0.01 && (rs - 0.05f64.sin()).abs() < 0.01, "R = {r}");
    assert!(j["num_inliers"].as_u64().unwrap() >= 150);
    // deterministic: same seed, same bytes
    let out2 = d.join("E2.json");
    let (ok, _) = essential(&out2);
    assert!(ok);
    assert_eq!(std::fs::read(&out).unwrap(), std::fs::read(&out2).unwrap());
    for kind in ["fundamental", "homography"] {
        let o = d.join(format!("{kind}.json"));
        let (ok, err) = run(&["estimate", kind, "--input", csv.to_str().unwrap(), "--output", o.to_str().unwrap()]);
        assert!(ok, "{kind}: {err}");
        let j = json(&o);
        assert_eq!(j["model"], kind);
        assert!(j.get("R").is_none());
    }
    std::fs::remove_dir_all(&d).ok();
}

#[test]
fn estimate_bad_input() {
    let d = tmpdir("bad");
    let good = d.join("good.csv");
    std::fs::write(&good, scene_csv(40, 2)).unwrap();
    let out = d.join("out.json");
    let o = out.to_str().unwrap();
    // missing K for essential
    let (ok, err) = run(&["estimate", "essential", "--input", good.to_str().unwrap(), "--output", o]);
    assert!(!ok && err.contains("--k0"), "{err}");
    let (ok, err) = run(&[
        "estimate",
        "essential",
        "--input",
        good.to_str().unwrap(),
        "--k0",
        "800,800,320",
        "--k1",
        "1,1,1,1",
        "--output",
        o,
    ]);
    assert!(!ok && err.contains("--k0"), "{err}");
    // malformed lines name their line number
    let bad = d.join("bad.csv");
    std::fs::write(&bad, "x0,y0,x1,y1\n1,2,3,4\n1,2,three,4\n").unwrap();
    let (ok, err) = run(&["estimate", "fundamental", "--input", bad.to_str().unwrap(), "--output", o]);
    assert!(!ok && err.contains("line 3"), "{err}");
    std::fs::write(&bad, "1,2,3,4\n\n1,2,3\n").unwrap();
    let (ok, err) = run(&["estimate", "homography", "--input", bad.to_str().unwrap(), "--output", o]);
    assert!(!ok && err.contains("line 3"), "{err}");
    std::fs::write(&bad, "1,2,3,4\nnan,2,3,4\n").unwrap();
    let (ok, err) = run(&["estimate", "homography", "--input", bad.to_str().unwrap(), "--output", o]);
    assert!(!ok && err.contains("line 2") && err.contains("not finite"), "{err}");
    // too few points
    std::fs::write(&bad, "x0,y0,x1,y1\n1,2,3,4\n5,6,7,8\n9,1,2,3\n").unwrap();
    let (ok, err) = run(&["estimate", "homography", "--input", bad.to_str().unwrap(), "--output", o]);
    assert!(!ok && err.contains("at least 4"), "{err}");
    // missing input file, bad threshold, output = input
    let (ok, _) = run(&["estimate", "homography", "--input", d.join("nope.csv").to_str().unwrap(), "--output", o]);
    assert!(!ok);
    let (ok, err) =
        run(&["estimate", "homography", "--input", good.to_str().unwrap(), "--threshold", "0", "--output", o]);
    assert!(!ok && err.contains("threshold"), "{err}");
    let (ok, _) =
        run(&["estimate", "homography", "--input", good.to_str().unwrap(), "--output", good.to_str().unwrap()]);
    assert!(!ok);
    assert!(!out.exists());
    // degenerate (all points identical): explicit "no model"
    std::fs::write(&bad, "5,5,6,6\n".repeat(20)).unwrap();
    let (ok, err) = run(&["estimate", "fundamental", "--input", bad.to_str().unwrap(), "--output", o]);
    assert!(ok, "{err}");
    let j = json(&out);
    assert_eq!(j["found"], false);
    assert!(j["matrix"].is_null());
    std::fs::remove_dir_all(&d).ok();
}

#[test]
fn estimate_batch() {
    let d = tmpdir("batch");
    let mut lines = String::new();
    for seed in [1u64, 2] {
        let csv = scene_csv(150, seed);
        let (x0, x1): (Vec<[f64; 2]>, Vec<[f64; 2]>) = csv
            .lines()
            .filter_map(|l| {
                let v: Vec<f64> = l.split(',').filter_map(|x| x.trim().parse().ok()).collect();
                (v.len() == 4).then(|| ([v[0], v[1]], [v[2], v[3]]))
            })
            .unzip();
        let p = serde_json::json!({"x0": x0, "x1": x1, "k0": [800.0, 800.0, 320.0, 240.0], "k1": [800.0, 800.0, 320.0, 240.0], "seed": seed});
        lines.push_str(&format!("{p}\n\n"));
    }
    let src = d.join("p.jsonl");
    std::fs::write(&src, lines).unwrap();
    let out = d.join("r.jsonl");
    let (ok, err) = run(&[
        "estimate",
        "essential",
        "--batch",
        src.to_str().unwrap(),
        "--threshold",
        "2",
        "--output",
        out.to_str().unwrap(),
    ]);
    assert!(ok, "{err}");
    let text = std::fs::read_to_string(&out).unwrap();
    let rows: Vec<serde_json::Value> = text.lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    assert_eq!(rows.len(), 2);
    for r in &rows {
        assert_eq!(r["found"], true);
        assert!(r["estimate_ms"].as_f64().unwrap() > 0.0);
        assert!(r["t"][0].as_f64().unwrap().abs() > 0.95, "{r}");
    }
    // missing intrinsics is an error naming the line
    std::fs::write(&src, "{\"x0\": [[0, 0]], \"x1\": [[0, 0]]}\n").unwrap();
    let (ok, err) =
        run(&["estimate", "essential", "--batch", src.to_str().unwrap(), "--output", out.to_str().unwrap()]);
    assert!(!ok && err.contains("line 1"), "{err}");
    // --input and --batch together are a usage error
    let (ok, _) = run(&["estimate", "essential", "--batch", "a", "--input", "b", "--output", "c"]);
    assert!(!ok);
}
