//! Metrics against kornia 0.9.2 (fixtures/geometry/kornia_golden.json, made by
//! scripts/make_geometry_fixtures.py), within 1e-9 (relative for large values).

use openglue::geometry::linalg::Mat3;
use openglue::geometry::metrics;
use openglue::geometry::solvers::Point;
use serde_json::Value;

fn m3(v: &Value) -> Mat3 {
    let mut m = [[0.0; 3]; 3];
    for i in 0..3 {
        for j in 0..3 {
            m[i][j] = v[i][j].as_f64().unwrap();
        }
    }
    m
}
fn v3(v: &Value) -> [f64; 3] {
    [v[0].as_f64().unwrap(), v[1].as_f64().unwrap(), v[2].as_f64().unwrap()]
}
fn pts(v: &Value) -> Vec<Point> {
    v.as_array().unwrap().iter().map(|p| [p[0].as_f64().unwrap(), p[1].as_f64().unwrap()]).collect()
}
fn vecf(v: &Value) -> Vec<f64> {
    v.as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).collect()
}
fn close(a: f64, b: f64, what: &str) {
    assert!((a - b).abs() <= 1e-9 * b.abs().max(1.0), "{what}: {a} vs {b}");
}
fn close_m(a: &Mat3, b: &Mat3, what: &str) {
    for i in 0..3 {
        for j in 0..3 {
            close(a[i][j], b[i][j], what);
        }
    }
}

fn doc() -> Value {
    let p = concat!(env!("CARGO_MANIFEST_DIR"), "/fixtures/geometry/kornia_golden.json");
    serde_json::from_slice(&std::fs::read(p).unwrap()).unwrap()
}

#[test]
fn kornia_conversions_and_distances() {
    let d = doc();
    let cases = d["cases"].as_array().unwrap();
    assert_eq!(cases.len(), 12);
    let mut worst = 0.0f64;
    for c in cases {
        let e = metrics::essential_from_rt_pair(&m3(&c["R1"]), &v3(&c["t1"]), &m3(&c["R2"]), &v3(&c["t2"]));
        close_m(&e, &m3(&c["E"]), "essential_from_Rt");
        let (k0, k1) = (m3(&c["K0"]), m3(&c["K1"]));
        let f = metrics::fundamental_from_essential(&m3(&c["E"]), &k0, &k1).unwrap();
        close_m(&f, &m3(&c["F"]), "fundamental_from_essential");
        let e2 = metrics::essential_from_fundamental(&m3(&c["F"]), &k0, &k1);
        close_m(&e2, &m3(&c["E_from_F"]), "essential_from_fundamental");
        let (x0, x1, fm) = (pts(&c["x0"]), pts(&c["x1"]), m3(&c["F"]));
        for (key, got) in [
            ("sym_sq", metrics::symmetric_epipolar_distance(&x0, &x1, &fm, true).unwrap()),
            ("sym", metrics::symmetric_epipolar_distance(&x0, &x1, &fm, false).unwrap()),
            ("sampson_sq", metrics::sampson_epipolar_distance(&x0, &x1, &fm, true).unwrap()),
            ("sampson", metrics::sampson_epipolar_distance(&x0, &x1, &fm, false).unwrap()),
        ] {
            let want = vecf(&c[key]);
            assert_eq!(got.len(), want.len());
            for (g, w) in got.iter().zip(&want) {
                close(*g, *w, key);
                worst = worst.max((g - w).abs() / w.abs().max(1.0));
            }
        }
    }
    eprintln!("worst relative deviation from kornia: {worst:e}");
}

#[test]
fn pose_auc_and_maa() {
    let d = doc();
    let a = &d["auc"];
    let errors = vecf(&a["errors"]);
    let th = vecf(&a["thresholds"]);
    let got = metrics::pose_auc(&errors, &th);
    for (g, w) in got.iter().zip(vecf(&a["auc"])) {
        close(*g, w, "pose_auc");
    }
    close(metrics::mean_average_accuracy(&errors, 10), a["maa10"].as_f64().unwrap(), "mAA@10");
    // IMC's histogram over np.arange(11): an error of exactly 10° counts at τ = 10 (closed last bin),
    // one of exactly 3° only from τ = 4 on; ∞ and NaN never count.
    close(metrics::mean_average_accuracy(&[10.0], 10), 0.1, "mAA@10 at the closed edge");
    close(metrics::mean_average_accuracy(&[3.0, f64::INFINITY], 10), 7.0 / 20.0, "mAA@10 at 3°");
    close(metrics::mean_average_accuracy(&[f64::NAN, 0.5], 10), 0.5, "mAA@10 NaN");
    close(metrics::mean_average_accuracy(&[5.0, 4.0], 5), 0.1, "mAA@5 strict at 5");
    // hand-computed: errors [0, 10] at threshold 10 → recall 0.5 on [0, 10) (10 is cut) → 0.5
    let g = metrics::pose_auc(&[0.0, 10.0], &[10.0]);
    close(g[0], 0.5, "pose_auc simple");
    let g = metrics::pose_auc(&[5.0, f64::INFINITY], &[10.0]);
    close(g[0], (5.0 * 0.25 + 5.0 * 0.5) / 10.0, "pose_auc inf");
}

#[test]
fn pose_errors_and_precision() {
    let id = openglue::geometry::linalg::IDENTITY;
    let r = openglue::geometry::pose::rotation_exp(&[0.0, 0.0, 10f64.to_radians()]);
    close(metrics::rotation_error_deg(&id, &r), 10.0, "rotation error");
    close(
        metrics::translation_error_deg(&[1.0, 0.0, 0.0], &[-1.0, 0.1, 0.0]),
        0.1f64.atan().to_degrees(),
        "t error flip",
    );
    close(metrics::pose_error_deg(&id, &[1.0, 0.0, 0.0], &r, &[1.0, 0.0, 0.0]), 10.0, "pose error");
    // precision: matches consistent with (R, t) are correct, a shifted one is not.
    let k = openglue::geometry::magsac::intrinsics(500.0, 500.0, 320.0, 240.0);
    let t = [1.0, 0.0, 0.0];
    let mut m0 = vec![];
    let mut m1 = vec![];
    for (x, y, z) in [(0.1, 0.2, 4.0), (-0.5, 0.3, 5.0), (0.7, -0.4, 6.0), (0.0, 0.0, 3.0)] {
        m0.push([500.0 * x / z + 320.0, 500.0 * y / z + 240.0]);
        m1.push([500.0 * (x + 1.0) / z + 320.0, 500.0 * y / z + 240.0]);
    }
    m1[3][1] += 30.0;
    let (p, ms) = metrics::precision_matching_score(&m0, &m1, &k, &k, &id, &t, 8, 5e-4).unwrap();
    close(p, 0.75, "precision");
    close(ms, 3.0 / 8.0, "matching score");
    assert_eq!(metrics::precision_matching_score(&[], &[], &k, &k, &id, &t, 8, 5e-4).unwrap(), (0.0, 0.0));
}
