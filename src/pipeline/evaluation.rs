//! The paper's metrics over a batch of pairs with ground truth (MegaDepth-format pairs files).
//!
//! Per pair ([`evaluate_pair`]): precision and matching score, a match being correct when the
//! squared symmetric epipolar distance of its normalised points to the true `E = [t]ₓR` is below
//! [`EPIPOLAR_THRESHOLD`] (OpenGlue's `AccuracyUsingEpipolarDist`), and the angular pose error of
//! the estimated essential matrix's pose (∞ when none was found). Over the batch
//! ([`BatchMetrics::aggregate`]): means, pose AUC at 5°/10°/20° and mAA@10°.

use crate::core::error::Result;
use crate::geometry::metrics;
use crate::geometry::solvers::Point;
use crate::pipeline::matching::PairResult;
use crate::pipeline::pairs::GroundTruth;

/// Squared symmetric epipolar distance (normalised coordinates) below which a match is correct.
pub const EPIPOLAR_THRESHOLD: f64 = 5e-4;

/// One pair's metrics.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PairMetrics {
    /// Correct matches / matches (0 without matches).
    pub precision: f64,
    /// Correct matches / keypoints of image 0.
    pub matching_score: f64,
    /// Maximum of the rotation and translation-direction errors in degrees; ∞ without a pose.
    pub pose_error_deg: f64,
}

/// Precision, matching score and pose error of `result` against its ground truth.
pub fn evaluate_pair(result: &PairResult, gt: &GroundTruth) -> Result<PairMetrics> {
    let r = result;
    let m0: Vec<Point> =
        r.matches.iter().map(|&[i, _]| [r.keypoints0[i][0] as f64, r.keypoints0[i][1] as f64]).collect();
    let m1: Vec<Point> =
        r.matches.iter().map(|&[_, j]| [r.keypoints1[j][0] as f64, r.keypoints1[j][1] as f64]).collect();
    let (precision, matching_score) = metrics::precision_matching_score(
        &m0,
        &m1,
        &gt.k0,
        &gt.k1,
        &gt.r,
        &gt.t,
        r.keypoints0.len(),
        EPIPOLAR_THRESHOLD,
    )?;
    let pose_error_deg = match (r.found, r.r, r.t) {
        (true, Some(rr), Some(tt)) => metrics::pose_error_deg(&gt.r, &gt.t, &rr, &tt),
        _ => f64::INFINITY,
    };
    Ok(PairMetrics { precision, matching_score, pose_error_deg })
}

/// Metrics over the evaluated pairs of a batch.
#[derive(Clone, Debug, PartialEq)]
pub struct BatchMetrics {
    /// Pairs in the batch with ground truth (evaluated or not).
    pub pairs_with_ground_truth: usize,
    /// Pairs with ground truth that have a result.
    pub pairs_evaluated: usize,
    /// Mean precision.
    pub precision: f64,
    /// Mean matching score.
    pub matching_score: f64,
    /// Pose AUC at 5°, 10° and 20°; `None` unless every evaluated pair was verified with the
    /// essential matrix (only it has a pose).
    pub pose_auc: Option<[f64; 3]>,
    /// mean Average Accuracy up to 10°, with the pose AUC.
    pub mean_average_accuracy_10: Option<f64>,
    /// Evaluated pairs without a pose, with the pose AUC.
    pub pose_failures: Option<usize>,
}

impl BatchMetrics {
    /// Aggregates per-pair metrics; `essential_only` says whether every pair's geometry was the
    /// essential matrix.
    pub fn aggregate(pairs_with_ground_truth: usize, pairs: &[PairMetrics], essential_only: bool) -> BatchMetrics {
        let mean = |v: &mut dyn Iterator<Item = f64>| {
            let (n, s) = v.fold((0usize, 0.0), |(n, s), x| (n + 1, s + x));
            if n == 0 {
                0.0
            } else {
                s / n as f64
            }
        };
        let errors: Vec<f64> = pairs.iter().map(|p| p.pose_error_deg).collect();
        let (pose_auc, maa, failures) = if essential_only {
            let auc = metrics::pose_auc(&errors, &[5.0, 10.0, 20.0]);
            let failures = errors.iter().filter(|e| !e.is_finite()).count();
            (Some([auc[0], auc[1], auc[2]]), Some(metrics::mean_average_accuracy(&errors, 10)), Some(failures))
        } else {
            (None, None, None)
        };
        BatchMetrics {
            pairs_with_ground_truth,
            pairs_evaluated: pairs.len(),
            precision: mean(&mut pairs.iter().map(|p| p.precision)),
            matching_score: mean(&mut pairs.iter().map(|p| p.matching_score)),
            pose_auc,
            mean_average_accuracy_10: maa,
            pose_failures: failures,
        }
    }

    /// The `metrics` block of `openglue match-pairs`'s `summary.json`.
    pub fn to_json(&self) -> serde_json::Value {
        let mut m = serde_json::json!({
            "pairs_with_ground_truth": self.pairs_with_ground_truth,
            "pairs_evaluated": self.pairs_evaluated,
            "epipolar_threshold": EPIPOLAR_THRESHOLD,
            "precision": self.precision,
            "matching_score": self.matching_score,
        });
        match (self.pose_auc, self.mean_average_accuracy_10, self.pose_failures) {
            (Some(auc), Some(maa), Some(failures)) => {
                m["pose_auc"] = serde_json::json!({ "5": auc[0], "10": auc[1], "20": auc[2] });
                m["mAA@10"] = serde_json::json!(maa);
                m["pose_failures"] = serde_json::json!(failures);
            }
            _ => {
                m["pose_auc"] = serde_json::Value::Null;
                m["pose_auc_note"] = "pose AUC needs --geometry essential".into();
            }
        }
        m
    }
}
