//! `openglue match-pairs`: a batch of image pairs, features cached on disk, pairs in parallel,
//! resumable, with the paper's metrics when the pairs file carries ground truth.
//!
//! ```text
//! openglue match-pairs PAIRS.txt --image-dir DIR --output DIR [--cache DIR] [--weights W]
//!     [--features …] [--max-keypoints N] [--resize WxH|original] [--geometry …] [--threshold PX]
//! ```
//!
//! # Pairs file
//! One pair per line, paths relative to `--image-dir`, tokens separated by white space; blank
//! lines and lines starting with `#` are ignored. Either
//! - `path_A path_B`, or
//! - the MegaDepth / SuperGlue format `path_A path_B rot_A rot_B K_A[9] K_B[9] T_AB[16]` (38
//!   tokens; further tokens, such as OpenGlue's trailing overlap score, are ignored). `K` are the
//!   row-major 3×3 intrinsics of the original images; `T_AB` the row-major 4×4 relative pose,
//!   `X_B = R X_A + t` with `R = T[:3, :3]`, `t = T[:3, 3]` (OpenGlue `parse_pairs_line`); `rot`
//!   are EXIF-style counter-clockwise quarter turns (0–3) applied to the image before extraction,
//!   as SuperGlue's `match_pairs.py` does (OpenGlue's loader ignores them; its pairs have 0).
//!   Keypoints are reported in the original (unrotated) image, so K and T_AB are used unchanged.
//!
//! Any other token count, a non-number, a rotation outside 0–3 or a singular K is an error naming
//! the line; nothing runs then.
//!
//! # Outputs
//! `<output>/<stemA>_<stemB>_<hash>.json` per pair (the schema of `openglue match`; hash: FNV-1a
//! of the two paths; `_rot<a><b>` and the rotations in the hash for rotated pairs), written through
//! a rename. A line that repeats an earlier pair is counted under `duplicates` and not rerun. A pair whose output exists, parses and records the
//! same settings is skipped (resume). `<output>/summary.json`: counts, `failures` (line, images,
//! error), and with ground truth `metrics`: mean precision and matching score (squared symmetric
//! epipolar distance of the normalised matches to the true `E = [t]ₓR` below 5e-4; OpenGlue's
//! `AccuracyUsingEpipolarDist`), pose AUC at 5°/10°/20° of the essential-matrix pose (failures
//! count as ∞) and mAA@10°. A failing pair is reported and the batch goes on; the exit status is
//! non-zero when any pair failed.
//!
//! # Feature cache
//! `<cache>/<stem>_<hash>.safetensors` (the features file format), `hash` = FNV-1a of the image
//! path, the rotation and the extraction settings, so other settings never reuse stale features.
//! Its metadata (`openglue_cache`) repeats the key with the image's original size, byte length and
//! modification time; an entry that does not match or does not parse is recomputed.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::{Instant, UNIX_EPOCH};

use clap::Args;
use openglue::features::Features;
use openglue::geometry::linalg::{self, Mat3};
use openglue::geometry::metrics;
use openglue::geometry::solvers::Point;
use openglue::io::safetensors::read_safetensors;
use openglue::Error;
use serde::Serialize;

use crate::common::{check_outputs, read, write_atomic};
use crate::match_cmd::geometry_settings;
use crate::pipeline::{
    self, fnv1a64, par_map, ExtractSettings, GeometryArg, GeometrySettings, ImageFeatures, MatchResult, PipelineArgs,
};
use crate::progress::Progress;

#[derive(Args)]
pub struct MatchPairsArgs {
    /// Pairs file: `path_A path_B` per line, or the 38-token MegaDepth format with K and T_AB.
    pairs: PathBuf,
    /// Directory the paths in the pairs file are relative to.
    #[arg(long)]
    image_dir: PathBuf,
    /// Output directory (one JSON per pair, summary.json).
    #[arg(long, short)]
    output: PathBuf,
    /// Feature cache directory [default: <output>/features].
    #[arg(long)]
    cache: Option<PathBuf>,
    #[command(flatten)]
    pipeline: PipelineArgs,
    /// Geometry [default: essential for pairs with intrinsics, else fundamental].
    #[arg(long, value_enum)]
    geometry: Option<GeometryArg>,
}

/// Ground truth of a MegaDepth-format line.
#[derive(Clone, Debug, PartialEq)]
pub struct GroundTruth {
    pub rot0: u8,
    pub rot1: u8,
    pub k0: Mat3,
    pub k1: Mat3,
    pub r: Mat3,
    pub t: [f64; 3],
}

#[derive(Clone, Debug, PartialEq)]
pub struct Pair {
    /// 1-based line number.
    pub line: usize,
    pub image0: String,
    pub image1: String,
    pub gt: Option<GroundTruth>,
}

/// Parses a pairs file (see the module docs).
pub fn parse_pairs(text: &str, src: &str) -> Result<Vec<Pair>, Error> {
    let mut pairs = Vec::new();
    for (i, raw) in text.lines().enumerate() {
        let line = raw.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let bad = |why: String| Error::format(src, format!("line {}: {why}", i + 1));
        let tok: Vec<&str> = line.split_whitespace().collect();
        let gt = match tok.len() {
            2 => None,
            n if n >= 38 => {
                let num = |k: usize| -> Result<f64, Error> {
                    tok[k]
                        .parse::<f64>()
                        .ok()
                        .filter(|v| v.is_finite())
                        .ok_or_else(|| bad(format!("token {} is '{}', expected a finite number", k + 1, tok[k])))
                };
                let rot = |k: usize| -> Result<u8, Error> {
                    match tok[k].parse::<i64>() {
                        Ok(v) if (0..=3).contains(&v) => Ok(v as u8),
                        _ => Err(bad(format!(
                            "token {} (rotation of image {}) is '{}', expected 0, 1, 2 or 3 quarter turns",
                            k + 1,
                            k - 2,
                            tok[k]
                        ))),
                    }
                };
                let mut v = [0.0; 34];
                for (j, x) in v.iter_mut().enumerate() {
                    *x = num(4 + j)?;
                }
                let k0 = linalg::from_row_major(&v[0..9]);
                let k1 = linalg::from_row_major(&v[9..18]);
                for (name, k) in [("K_A", &k0), ("K_B", &k1)] {
                    if linalg::inverse(k).is_none() || k[0][0] == 0.0 || k[1][1] == 0.0 {
                        return Err(bad(format!("{name} {k:?} is singular (or has a zero focal length)")));
                    }
                }
                let m = &v[18..34];
                let r = [[m[0], m[1], m[2]], [m[4], m[5], m[6]], [m[8], m[9], m[10]]];
                let t = [m[3], m[7], m[11]];
                Some(GroundTruth { rot0: rot(2)?, rot1: rot(3)?, k0, k1, r, t })
            }
            n => {
                return Err(bad(format!(
                    "{n} tokens, expected 2 (path_A path_B) or at least 38 (path_A path_B rot_A rot_B K_A[9] K_B[9] \
                     T_AB[16], MegaDepth format)"
                )))
            }
        };
        pairs.push(Pair { line: i + 1, image0: tok[0].into(), image1: tok[1].into(), gt });
    }
    Ok(pairs)
}

fn stem(path: &str, max: usize) -> String {
    let s = Path::new(path).file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
    let s: String =
        s.chars().map(|c| if c.is_ascii_alphanumeric() || c == '-' || c == '.' { c } else { '_' }).take(max).collect();
    if s.is_empty() {
        "image".into()
    } else {
        s
    }
}

/// The output file name of a pair (see the module docs); rotated pairs are other pairs.
pub fn output_name(a: &str, b: &str, rot: (u8, u8)) -> String {
    if rot == (0, 0) {
        let h = fnv1a64(format!("{a}\n{b}").as_bytes());
        format!("{}_{}_{h:016x}.json", stem(a, 40), stem(b, 40))
    } else {
        let h = fnv1a64(format!("{a}\n{b}\nrot{}{}", rot.0, rot.1).as_bytes());
        format!("{}_{}_rot{}{}_{h:016x}.json", stem(a, 40), stem(b, 40), rot.0, rot.1)
    }
}

#[derive(Serialize)]
struct Failure {
    line: usize,
    image0: String,
    image1: String,
    error: String,
}

#[derive(Serialize)]
struct Summary {
    pairs_file: String,
    pairs: usize,
    matched: usize,
    skipped: usize,
    duplicates: usize,
    failed: usize,
    failures: Vec<Failure>,
    images_extracted: usize,
    images_from_cache: usize,
    images_failed: usize,
    metrics: Option<serde_json::Value>,
    settings: serde_json::Value,
    seconds: f64,
}

/// Image identity for extraction: path relative to the image dir and rotation.
type ImageKey = (String, u8);

struct Loaded {
    features: Arc<ImageFeatures>,
    from_cache: bool,
    seconds: f64,
}

fn file_stamp(path: &Path) -> (u64, u128) {
    let meta = std::fs::metadata(path).ok();
    let len = meta.as_ref().map_or(0, |m| m.len());
    let mtime = meta
        .and_then(|m| m.modified().ok())
        .and_then(|t| t.duration_since(UNIX_EPOCH).ok())
        .map_or(0, |d| d.as_nanos());
    (len, mtime)
}

/// Loads the features of one image from the cache, or extracts and caches them.
fn features_for(
    key: &ImageKey,
    image_dir: &Path,
    cache_dir: &Path,
    settings: &ExtractSettings,
) -> Result<Loaded, Error> {
    let t = Instant::now();
    let path = image_dir.join(&key.0);
    let source = path.display().to_string();
    let cache_key = serde_json::json!({ "image": source, "rotation": key.1, "extract": settings.to_json() });
    let h = fnv1a64(cache_key.to_string().as_bytes());
    let cache_path = cache_dir.join(format!("{}_{h:016x}.safetensors", stem(&key.0, 60)));
    let (len, mtime) = file_stamp(&path);
    if let Ok(bytes) = std::fs::read(&cache_path) {
        let csrc = cache_path.display().to_string();
        let hit = (|| {
            let c = read_safetensors(&bytes, &csrc).ok()?;
            let meta: serde_json::Value = serde_json::from_str(c.metadata.get("openglue_cache")?).ok()?;
            if meta.get("key")? != &cache_key
                || meta.get("file_len")?.as_u64()? != len
                || meta.get("file_mtime_ns")?.as_str()? != mtime.to_string()
            {
                return None;
            }
            let size = meta.get("original_size")?.as_array()?;
            let original_size = [size.first()?.as_u64()? as u32, size.get(1)?.as_u64()? as u32];
            let features = Features::from_safetensors(&bytes, &csrc).ok()?;
            Some(ImageFeatures { features, original_size, rotation: key.1 })
        })();
        if let Some(f) = hit {
            return Ok(Loaded { features: Arc::new(f), from_cache: true, seconds: t.elapsed().as_secs_f64() });
        }
    }
    let bytes = read(&path)?;
    let img = pipeline::decode(&bytes, &source, settings)?;
    let f = pipeline::extract(img, &source, settings, key.1)?;
    let meta = serde_json::json!({
        "key": cache_key,
        "original_size": f.original_size,
        "file_len": len,
        "file_mtime_ns": mtime.to_string(),
    });
    let mut m = HashMap::new();
    m.insert("openglue_cache".to_string(), meta.to_string());
    write_atomic(&cache_path, &f.features.to_safetensors(Some(m))?)?;
    Ok(Loaded { features: Arc::new(f), from_cache: false, seconds: t.elapsed().as_secs_f64() })
}

/// Precision, matching score and pose error of one result against its ground truth.
fn evaluate(r: &MatchResult, gt: &GroundTruth) -> Result<(f64, f64, f64), Error> {
    let m0: Vec<Point> =
        r.matches.iter().map(|&[i, _]| [r.keypoints0[i][0] as f64, r.keypoints0[i][1] as f64]).collect();
    let m1: Vec<Point> =
        r.matches.iter().map(|&[_, j]| [r.keypoints1[j][0] as f64, r.keypoints1[j][1] as f64]).collect();
    let (p, ms) = metrics::precision_matching_score(&m0, &m1, &gt.k0, &gt.k1, &gt.r, &gt.t, r.keypoints0.len(), 5e-4)?;
    let err = match (r.found, r.r, r.t) {
        (true, Some(rr), Some(tt)) => metrics::pose_error_deg(&gt.r, &gt.t, &rr, &tt),
        _ => f64::INFINITY,
    };
    Ok((p, ms, err))
}

fn check_in_range(r: &MatchResult) -> bool {
    let k = r.matches.len();
    r.confidence.len() == k
        && r.inliers.len() == k
        && r.matches.iter().all(|&[i, j]| i < r.keypoints0.len() && j < r.keypoints1.len())
}

pub fn run(a: MatchPairsArgs) -> Result<(), Error> {
    let start = Instant::now();
    let pl = &a.pipeline;
    pl.features.check_available()?;
    let settings = pl.extract_settings()?;
    let src = a.pairs.display().to_string();
    let bytes = read(&a.pairs)?;
    let text = std::str::from_utf8(&bytes).map_err(|e| Error::format(&src, format!("not UTF-8 text: {e}")))?;
    let pairs = parse_pairs(text, &src)?;
    if !(pl.threshold > 0.0 && pl.threshold.is_finite()) {
        return Err(Error::invalid("--threshold", format!("{} px, expected a finite value > 0", pl.threshold)));
    }
    // The geometry of every pair is decided (and checked) before any work.
    let mut geoms = Vec::with_capacity(pairs.len());
    for p in &pairs {
        let g = match (&p.gt, a.geometry) {
            (Some(gt), g) => GeometrySettings {
                kind: g.unwrap_or(GeometryArg::Essential),
                k: Some((gt.k0, gt.k1)),
                threshold: pl.threshold,
                seed: pl.seed,
            },
            (None, Some(GeometryArg::Essential)) => {
                return Err(Error::format(
                    &src,
                    format!("line {}: --geometry essential needs intrinsics, but the line has none", p.line),
                ))
            }
            (None, g) => geometry_settings(g.or(Some(GeometryArg::Fundamental)), None, None, pl.threshold, pl.seed)?,
        };
        geoms.push(g);
    }
    let (model, model_name, model_hash) = pl.load_model()?;
    let cache_dir = a.cache.clone().unwrap_or_else(|| a.output.join("features"));
    for d in [&a.output, &cache_dir] {
        std::fs::create_dir_all(d).map_err(|e| Error::Io {
            path: d.display().to_string(),
            message: format!("cannot create directory: {e}"),
        })?;
    }
    let summary_path = a.output.join("summary.json");
    check_outputs(&[&a.pairs], &[&summary_path])?;

    // Which pairs are new: outputs that exist, parse and record the same settings are kept.
    let mut seen = BTreeMap::new();
    let mut duplicates = 0;
    let mut is_duplicate = vec![false; pairs.len()];
    let mut results: Vec<Option<MatchResult>> = vec![None; pairs.len()];
    let mut todo = Vec::new();
    for (idx, p) in pairs.iter().enumerate() {
        let rot = p.gt.as_ref().map_or((0, 0), |g| (g.rot0, g.rot1));
        let name = output_name(&p.image0, &p.image1, rot);
        if seen.insert(name.clone(), idx).is_some() {
            duplicates += 1;
            is_duplicate[idx] = true;
            continue;
        }
        let expected = pipeline::settings_json(&settings, &model_name, model_hash, &model, &geoms[idx]);
        let mut expected = serde_json::json!({ "pipeline": expected, "rotation0": rot.0, "rotation1": rot.1 });
        // Resume compares this hash of the settings as serialised from memory (never a float parsed
        // back from JSON, which need not round-trip exactly).
        let key = format!("{:016x}", fnv1a64(expected.to_string().as_bytes()));
        expected["key"] = key.clone().into();
        let existing = std::fs::read(a.output.join(&name))
            .ok()
            .and_then(|b| serde_json::from_slice::<MatchResult>(&b).ok())
            .filter(|r| r.settings.get("key").and_then(|k| k.as_str()) == Some(key.as_str()) && check_in_range(r));
        match existing {
            Some(r) => results[idx] = Some(r),
            None => todo.push((idx, name, expected)),
        }
    }
    let skipped = pairs.len() - duplicates - todo.len();

    // Features of every image the new pairs need, once each.
    let mut keys: Vec<ImageKey> = Vec::new();
    for (idx, _, _) in &todo {
        let p = &pairs[*idx];
        let rot = p.gt.as_ref().map_or((0, 0), |g| (g.rot0, g.rot1));
        keys.push((p.image0.clone(), rot.0));
        keys.push((p.image1.clone(), rot.1));
    }
    keys.sort();
    keys.dedup();
    let bar = Progress::new("features", keys.len());
    let loaded = par_map(&keys, |k| {
        let r = features_for(k, &a.image_dir, &cache_dir, &settings);
        bar.inc();
        r
    });
    bar.finish();
    let (mut extracted, mut from_cache, mut images_failed) = (0, 0, 0);
    for l in &loaded {
        match l {
            Ok(l) if l.from_cache => from_cache += 1,
            Ok(_) => extracted += 1,
            Err(_) => images_failed += 1,
        }
    }
    let features: HashMap<&ImageKey, &Result<Loaded, Error>> = keys.iter().zip(&loaded).collect();

    // The new pairs, in parallel.
    let bar = Progress::new("pairs", todo.len());
    let outcomes = par_map(&todo, |(idx, name, expected)| {
        let p = &pairs[*idx];
        let rot = p.gt.as_ref().map_or((0, 0), |g| (g.rot0, g.rot1));
        let r = (|| {
            let get = |k: ImageKey| match features[&k] {
                Ok(l) => Ok(l),
                Err(e) => Err(e.clone()),
            };
            let l0 = get((p.image0.clone(), rot.0))?;
            let l1 = get((p.image1.clone(), rot.1))?;
            let t = Instant::now();
            let mut r =
                pipeline::match_and_verify(&model, (&p.image0, &p.image1), &l0.features, &l1.features, &geoms[*idx])?;
            r.settings = expected.clone();
            r.seconds.extract0 = l0.seconds;
            r.seconds.extract1 = l1.seconds;
            r.seconds.total = t.elapsed().as_secs_f64() + l0.seconds + l1.seconds;
            let mut json = serde_json::to_vec(&r).map_err(|e| Error::format("<json>", e.to_string()))?;
            json.push(b'\n');
            write_atomic(&a.output.join(name), &json)?;
            Ok::<MatchResult, Error>(r)
        })();
        bar.inc();
        r
    });
    bar.finish();
    let mut failures = Vec::new();
    let mut matched = 0;
    for ((idx, _, _), o) in todo.iter().zip(outcomes) {
        let p = &pairs[*idx];
        match o {
            Ok(r) => {
                matched += 1;
                results[*idx] = Some(r);
            }
            Err(e) => {
                eprintln!("error: pair on line {} ({} {}): {e}", p.line, p.image0, p.image1);
                failures.push(Failure {
                    line: p.line,
                    image0: p.image0.clone(),
                    image1: p.image1.clone(),
                    error: e.to_string(),
                })
            }
        }
    }

    // Metrics over the pairs with ground truth that have a result.
    let mut prec = Vec::new();
    let mut mscore = Vec::new();
    let mut errors = Vec::new();
    let mut essential_only = true;
    let mut with_gt = 0;
    for ((p, r), _) in pairs.iter().zip(&results).zip(&is_duplicate).filter(|(_, d)| !**d) {
        let Some(gt) = &p.gt else { continue };
        with_gt += 1;
        let Some(r) = r else { continue };
        let (pr, ms, err) = evaluate(r, gt)?;
        prec.push(pr);
        mscore.push(ms);
        errors.push(err);
        essential_only &= r.geometry == "essential";
    }
    let mean = |v: &[f64]| if v.is_empty() { 0.0 } else { v.iter().sum::<f64>() / v.len() as f64 };
    let metrics = (with_gt > 0).then(|| {
        let auc = metrics::pose_auc(&errors, &[5.0, 10.0, 20.0]);
        let mut m = serde_json::json!({
            "pairs_with_ground_truth": with_gt,
            "pairs_evaluated": prec.len(),
            "epipolar_threshold": 5e-4,
            "precision": mean(&prec),
            "matching_score": mean(&mscore),
        });
        if essential_only {
            m["pose_auc"] = serde_json::json!({ "5": auc[0], "10": auc[1], "20": auc[2] });
            m["mAA@10"] = serde_json::json!(metrics::mean_average_accuracy(&errors, 10));
            let finite: Vec<f64> = errors.iter().copied().filter(|e| e.is_finite()).collect();
            m["pose_failures"] = serde_json::json!(errors.len() - finite.len());
        } else {
            m["pose_auc"] = serde_json::Value::Null;
            m["pose_auc_note"] = "pose AUC needs --geometry essential".into();
        }
        m
    });
    let failed = failures.len();
    let summary = Summary {
        pairs_file: src.clone(),
        pairs: pairs.len(),
        matched,
        skipped,
        duplicates,
        failed,
        failures,
        images_extracted: extracted,
        images_from_cache: from_cache,
        images_failed,
        metrics: metrics.clone(),
        settings: serde_json::json!({
            "extract": settings.to_json(),
            "weights": model_name,
            "weights_fnv1a64": format!("{model_hash:016x}"),
            "match_threshold": model.config.match_threshold,
            "threshold": pl.threshold,
            "seed": pl.seed,
            "cache": cache_dir.display().to_string(),
        }),
        seconds: start.elapsed().as_secs_f64(),
    };
    let json = serde_json::to_vec_pretty(&summary).map_err(|e| Error::format("<json>", e.to_string()))?;
    write_atomic(&summary_path, &json)?;
    let mut report = String::new();
    use std::fmt::Write as _;
    let _ = writeln!(
        report,
        "{} pairs: {matched} matched, {skipped} already done, {duplicates} duplicates, {failed} failed \
         ({} images extracted, {} from cache) in {:.1} s; summary: {}",
        pairs.len(),
        extracted,
        from_cache,
        summary.seconds,
        summary_path.display()
    );
    if let Some(m) = &metrics {
        let _ = writeln!(report, "metrics over {} of {} pairs with ground truth:", prec.len(), with_gt);
        let _ = writeln!(report, "  precision      {:.4}", mean(&prec));
        let _ = writeln!(report, "  matching score {:.4}", mean(&mscore));
        if essential_only {
            let _ = writeln!(
                report,
                "  pose AUC@5/10/20 {:.4} / {:.4} / {:.4}",
                m["pose_auc"]["5"].as_f64().unwrap_or(0.0),
                m["pose_auc"]["10"].as_f64().unwrap_or(0.0),
                m["pose_auc"]["20"].as_f64().unwrap_or(0.0)
            );
        }
    }
    {
        use std::io::Write as _;
        let mut out = std::io::stdout().lock();
        let _ = out.write_all(report.as_bytes()).and_then(|_| out.flush());
    }
    if failed > 0 {
        return Err(Error::Io {
            path: summary_path.display().to_string(),
            message: format!(
                "{failed} of {} pairs failed (listed there under \"failures\"); the others are done",
                pairs.len()
            ),
        });
    }
    Ok(())
}
