//! Match extraction from a log assignment (OpenGlue's inference.py, as SuperGlue).
//!
//! On the inner `M × N` block: `max0_i = max_j P_ij` (argmax `indices0_i`, first index on ties),
//! `max1_j = max_i P_ij` (argmax `indices1_j`). A pair is mutual when
//! `indices1[indices0_i] = i`. Then
//! `scores0_i = exp(max0_i)` if mutual else 0, `scores1_j = scores0[indices1_j]` if mutual else 0;
//! keypoint `i` is matched when mutual and `scores0_i > threshold`, and `j` when mutual and its
//! partner is matched. Unmatched entries are −1.

use ndarray::ArrayView2;
use serde::{Deserialize, Serialize};

use crate::core::real::Real;

/// Matches in both directions with their confidences.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Matches {
    /// For each keypoint of image 0, the index of its match in image 1 or −1.
    pub matches0: Vec<i64>,
    /// For each keypoint of image 0, `exp(max log-assignment)` if its argmax is mutual, else 0.
    pub matching_scores0: Vec<f64>,
    /// For each keypoint of image 1, the index of its match in image 0 or −1.
    pub matches1: Vec<i64>,
    /// For each keypoint of image 1, its mutual partner's `matching_scores0`, else 0.
    pub matching_scores1: Vec<f64>,
}

impl Matches {
    /// Matched pairs `(i, j)` in increasing `i`.
    pub fn pairs(&self) -> Vec<(usize, usize)> {
        self.matches0.iter().enumerate().filter(|(_, &j)| j >= 0).map(|(i, &j)| (i, j as usize)).collect()
    }
}

/// Extracts matches from a `(M+1, N+1)` log assignment (see the module docs).
pub fn extract_matches<T: Real>(log_assignment: ArrayView2<'_, T>, threshold: f64) -> Matches {
    let (rows, cols) = log_assignment.dim();
    let (m, n) = (rows.saturating_sub(1), cols.saturating_sub(1));
    let inner = log_assignment.slice(ndarray::s![..m, ..n]);
    let mut max0 = vec![T::neg_infinity(); m];
    let mut idx0 = vec![0usize; m];
    let mut max1 = vec![T::neg_infinity(); n];
    let mut idx1 = vec![0usize; n];
    for i in 0..m {
        for j in 0..n {
            let x = inner[(i, j)];
            if j == 0 || x > max0[i] {
                max0[i] = x;
                idx0[i] = j;
            }
            if i == 0 || x > max1[j] {
                max1[j] = x;
                idx1[j] = i;
            }
        }
    }
    let threshold = T::of(threshold);
    let mutual0: Vec<bool> = (0..m).map(|i| n > 0 && idx1[idx0[i]] == i).collect();
    let mutual1: Vec<bool> = (0..n).map(|j| m > 0 && idx0[idx1[j]] == j).collect();
    let scores0: Vec<T> = (0..m).map(|i| if mutual0[i] { max0[i].exp() } else { T::zero() }).collect();
    let scores1: Vec<T> = (0..n).map(|j| if mutual1[j] { scores0[idx1[j]] } else { T::zero() }).collect();
    let valid0: Vec<bool> = (0..m).map(|i| mutual0[i] && scores0[i] > threshold).collect();
    let valid1: Vec<bool> = (0..n).map(|j| mutual1[j] && valid0[idx1[j]]).collect();
    let as_f64 = |v: T| v.to_f64().unwrap_or(f64::NAN);
    Matches {
        matches0: (0..m).map(|i| if valid0[i] { idx0[i] as i64 } else { -1 }).collect(),
        matching_scores0: scores0.into_iter().map(as_f64).collect(),
        matches1: (0..n).map(|j| if valid1[j] { idx1[j] as i64 } else { -1 }).collect(),
        matching_scores1: scores1.into_iter().map(as_f64).collect(),
    }
}
