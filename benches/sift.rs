//! Stage timings of the `sift-opencv` extractor (`cargo bench --bench sift [-- IMAGE]`): scale
//! space with extremum detection and refinement (one octave at a time), NMS with deferred
//! orientations (2048 keypoints, diameter 9), descriptors. Default image: scikit-image's coffee
//! (fixtures/sift/coffee.png, 600×400); `scripts/bench_sift.py` times whole processes at 960×720
//! against cv2. Prints the minimum of 10 repetitions per stage in milliseconds, at the thread count
//! rayon picks (set `RAYON_NUM_THREADS`).

use std::time::Instant;

use openglue::features::sift::opencv;

fn main() {
    let path = std::env::args()
        .skip(1)
        .find(|a| !a.starts_with('-'))
        .unwrap_or_else(|| concat!(env!("CARGO_MANIFEST_DIR"), "/fixtures/sift/coffee.png").to_string());
    let bytes = std::fs::read(&path).unwrap_or_else(|e| panic!("{path}: {e}"));
    let img = openglue::io::image::decode_gray_opencv(&bytes, &path, u64::MAX).unwrap();
    let mut best = [f64::MAX; 3];
    for rep in 0..11 {
        let t0 = Instant::now();
        let pyr = opencv::build_pyramid(&img.pixels, img.width, img.height);
        let t1 = Instant::now();
        let kps = opencv::detect_nms(&pyr, 4.5, 2048).unwrap();
        let t2 = Instant::now();
        let desc = opencv::describe_all(&pyr, &kps);
        let t3 = Instant::now();
        let stages = [t1 - t0, t2 - t1, t3 - t2];
        if rep > 0 {
            for (b, s) in best.iter_mut().zip(stages) {
                *b = b.min(s.as_secs_f64() * 1e3);
            }
        }
        std::hint::black_box(desc.len());
    }
    println!("{path} ({}×{}), min of 10 runs, ms", img.width, img.height);
    for (name, v) in ["pyramid + detection", "nms + orientation", "descriptors"].iter().zip(best) {
        println!("  {name:<20} {v:8.2}");
    }
    println!("  {:<20} {:8.2}", "sum", best.iter().sum::<f64>());
}
