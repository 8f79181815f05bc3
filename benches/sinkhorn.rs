//! Optimal-transport benchmark (`cargo bench --bench sinkhorn`): the scaling-domain evaluation
//! that the matcher uses (`log_optimal_transport`) side by side with the log-domain formulation it
//! rearranges (`log_optimal_transport_log_domain`, PyTorch's sequence of operations), on the same
//! random `N × N` f32 scores (normal, σ = 3, dustbin 1, 20 iterations, reg 1), interleaved, median of
//! 5 after a warm-up, for N ∈ {512, 1024, 2048}. Prints one JSON line per size with both times,
//! their ratio and the largest difference between the two log assignments.

use std::time::Instant;

use ndarray::Array2;
use openglue::core::SplitMix64;
use openglue::nn::sinkhorn::{log_optimal_transport, log_optimal_transport_log_domain};

fn median(mut t: Vec<f64>) -> f64 {
    t.sort_by(|a, b| a.partial_cmp(b).unwrap());
    t[t.len() / 2]
}

fn main() {
    for n in [512usize, 1024, 2048] {
        let mut rng = SplitMix64(5);
        let scores = Array2::from_shape_fn((n, n), |_| (rng.normal() * 3.0) as f32);
        let (mut scaling, mut log_domain) = (Vec::new(), Vec::new());
        let mut worst = 0f32;
        for rep in 0..6 {
            let t = Instant::now();
            let a = log_optimal_transport(scores.view(), 1.0, 20, 1.0);
            let ta = t.elapsed().as_secs_f64();
            let t = Instant::now();
            let b = log_optimal_transport_log_domain(scores.view(), 1.0, 20, 1.0);
            let tb = t.elapsed().as_secs_f64();
            if rep > 0 {
                scaling.push(ta);
                log_domain.push(tb);
            }
            worst = a.iter().zip(&b).map(|(x, y)| (x - y).abs()).fold(worst, f32::max);
        }
        let (s, l) = (median(scaling), median(log_domain));
        let threads = std::env::var("RAYON_NUM_THREADS").unwrap_or_else(|_| "default".into());
        println!(
            "{{\"N\":{n},\"scaling_s\":{s:.4},\"log_domain_s\":{l:.4},\"speed_up\":{:.2},\"max_abs_diff\":{worst:.2e},\"threads\":\"{threads}\"}}",
            l / s
        );
    }
}
