//! Radius NMS and max-pool NMS: properties (proptest) and small worked examples.

use openglue::features::nms::{maxpool_nms, radius_nms, radius_nms_filtered};
use proptest::prelude::*;

fn d2(a: [f32; 2], b: [f32; 2]) -> f64 {
    let (dx, dy) = (a[0] as f64 - b[0] as f64, a[1] as f64 - b[1] as f64);
    dx * dx + dy * dy
}

/// Brute-force greedy NMS: the definition, O(N²).
fn brute(points: &[[f32; 2]], resp: &[f32], r: f32) -> Vec<usize> {
    let mut order: Vec<usize> = (0..points.len()).collect();
    order.sort_by(|&a, &b| resp[b].total_cmp(&resp[a]).then(a.cmp(&b)));
    let mut removed = vec![false; points.len()];
    let mut kept = vec![];
    for i in order {
        if removed[i] {
            continue;
        }
        kept.push(i);
        for j in 0..points.len() {
            if d2(points[i], points[j]) <= (r as f64) * (r as f64) {
                removed[j] = true;
            }
        }
    }
    kept
}

fn cloud() -> impl Strategy<Value = (Vec<[f32; 2]>, Vec<f32>, f32)> {
    (1usize..300, 0.5f32..20.0).prop_flat_map(|(n, r)| {
        (
            prop::collection::vec((0f32..100.0, 0f32..100.0).prop_map(|(x, y)| [x, y]), n),
            // Coarse responses so that ties occur.
            prop::collection::vec((0u8..20).prop_map(|v| v as f32), n),
            Just(r),
        )
    })
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(200))]

    #[test]
    fn kept_points_are_separated_and_dropped_points_covered((pts, resp, r) in cloud()) {
        let kept = radius_nms(&pts, &resp, r).unwrap();
        let r2 = (r as f64) * (r as f64);
        for (a, &i) in kept.iter().enumerate() {
            for &j in &kept[a + 1..] {
                prop_assert!(d2(pts[i], pts[j]) > r2, "kept {i} and {j} are within {r}");
            }
        }
        let mut is_kept = vec![false; pts.len()];
        for &i in &kept { is_kept[i] = true; }
        for j in 0..pts.len() {
            if !is_kept[j] {
                prop_assert!(
                    kept.iter().any(|&i| d2(pts[i], pts[j]) <= r2 && resp[i] >= resp[j]),
                    "dropped {j} has no kept neighbour with ≥ response"
                );
            }
        }
        // Ordered by decreasing response, ties by index; equal to the O(N²) definition.
        for w in kept.windows(2) {
            prop_assert!(resp[w[0]] > resp[w[1]] || (resp[w[0]] == resp[w[1]] && w[0] < w[1]));
        }
        prop_assert_eq!(kept, brute(&pts, &resp, r));
    }

    #[test]
    fn independent_of_input_order_for_distinct_responses(
        (pts, _, r) in cloud(),
        seed in any::<u64>(),
    ) {
        let n = pts.len();
        // Distinct responses.
        let resp: Vec<f32> = (0..n).map(|i| ((i as u64 * 2654435761 + seed) % 1_000_003) as f32 + i as f32 * 1e-3).collect();
        let mut uniq = resp.clone();
        uniq.sort_by(f32::total_cmp);
        uniq.dedup();
        prop_assume!(uniq.len() == n);
        // A permutation from the seed.
        let mut perm: Vec<usize> = (0..n).collect();
        let mut s = seed | 1;
        for i in (1..n).rev() {
            s ^= s << 13; s ^= s >> 7; s ^= s << 17;
            perm.swap(i, (s % (i as u64 + 1)) as usize);
        }
        let p2: Vec<[f32; 2]> = perm.iter().map(|&i| pts[i]).collect();
        let r2: Vec<f32> = perm.iter().map(|&i| resp[i]).collect();
        let a = radius_nms(&pts, &resp, r).unwrap();
        let b: Vec<usize> = radius_nms(&p2, &r2, r).unwrap().into_iter().map(|i| perm[i]).collect();
        prop_assert_eq!(a, b);
    }
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(200))]

    /// The lazily filtered NMS equals NMS on the existing subset, truncated, and asks about each
    /// point at most once, only about points it would keep.
    #[test]
    fn filtered_equals_nms_of_the_subset((pts, resp, r) in cloud(), mask_seed in any::<u64>(), limit in 0usize..40) {
        let exists = |i: usize| !(mask_seed.rotate_left(i as u32 % 64) ^ (i as u64 * 0x9E37_79B9)).is_multiple_of(3);
        let subset: Vec<usize> = (0..pts.len()).filter(|&i| exists(i)).collect();
        let sp: Vec<[f32; 2]> = subset.iter().map(|&i| pts[i]).collect();
        let sr: Vec<f32> = subset.iter().map(|&i| resp[i]).collect();
        let mut want: Vec<usize> = radius_nms(&sp, &sr, r).unwrap().into_iter().map(|k| subset[k]).collect();
        if limit > 0 { want.truncate(limit); }
        let mut asked = vec![0u32; pts.len()];
        let got = radius_nms_filtered(&pts, &resp, r, limit, |i| { asked[i] += 1; exists(i) }).unwrap();
        prop_assert_eq!(&got, &want);
        prop_assert!(asked.iter().all(|&c| c <= 1));
        // Every point asked about either was kept or does not exist.
        for (i, &c) in asked.iter().enumerate() {
            if c == 1 { prop_assert!(got.contains(&i) || !exists(i)); }
        }
    }
}

#[test]
fn radius_nms_examples_and_errors() {
    // Boundary distance is suppressed (≤ r), as scipy's query_ball_point.
    let pts = [[0.0, 0.0], [4.5, 0.0], [9.1, 0.0]];
    assert_eq!(radius_nms(&pts, &[3.0, 2.0, 1.0], 4.5).unwrap(), vec![0, 2]);
    // Ties broken by index.
    assert_eq!(radius_nms(&[[0.0, 0.0], [1.0, 0.0]], &[1.0, 1.0], 2.0).unwrap(), vec![0]);
    // r ≤ 0 keeps all, ordered by response.
    assert_eq!(radius_nms(&pts, &[1.0, 3.0, 2.0], 0.0).unwrap(), vec![1, 2, 0]);
    assert_eq!(radius_nms(&[], &[], 4.5).unwrap(), Vec::<usize>::new());
    assert!(radius_nms(&pts, &[1.0], 4.5).is_err());
    assert!(radius_nms(&[[f32::NAN, 0.0]], &[1.0], 4.5).is_err());
    assert!(radius_nms(&[[0.0, 0.0]], &[f32::INFINITY], 4.5).is_err());
    // Far-apart huge coordinates with a tiny radius still work.
    assert_eq!(radius_nms(&[[-1e30, 0.0], [1e30, 0.0]], &[1.0, 2.0], 1e-20).unwrap(), vec![1, 0]);
}

/// SuperPoint's simple_nms written directly from its definition (window maxima by brute force).
fn brute_maxpool(s: &[f32], w: usize, h: usize, k: usize) -> Vec<f32> {
    let r = k as isize / 2;
    let pool = |m: &[f32]| -> Vec<f32> {
        (0..h * w)
            .map(|i| {
                let (x, y) = ((i % w) as isize, (i / w) as isize);
                let mut best = f32::NEG_INFINITY;
                for yy in (y - r).max(0)..=(y + r).min(h as isize - 1) {
                    for xx in (x - r).max(0)..=(x + r).min(w as isize - 1) {
                        best = best.max(m[yy as usize * w + xx as usize]);
                    }
                }
                best
            })
            .collect()
    };
    let p = pool(s);
    let mut keep: Vec<bool> = s.iter().zip(&p).map(|(a, b)| a == b).collect();
    for _ in 0..2 {
        let kf: Vec<f32> = keep.iter().map(|&b| b as u8 as f32).collect();
        let supp: Vec<bool> = pool(&kf).iter().map(|&v| v > 0.0).collect();
        let ss: Vec<f32> = s.iter().zip(&supp).map(|(&v, &b)| if b { 0.0 } else { v }).collect();
        let ps = pool(&ss);
        for i in 0..s.len() {
            keep[i] |= ss[i] == ps[i] && !supp[i];
        }
    }
    s.iter().zip(&keep).map(|(&v, &k)| if k { v } else { 0.0 }).collect()
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(100))]

    #[test]
    fn maxpool_nms_matches_definition_and_keeps_local_maxima(
        (w, h, s) in (1usize..20, 1usize..20).prop_flat_map(|(w, h)| (Just(w), Just(h), prop::collection::vec(0f32..1.0, w * h))),
        r in 0usize..4,
    ) {
        let k = 2 * r + 1;
        let out = maxpool_nms(&s, w, h, k).unwrap();
        prop_assert_eq!(&out, &brute_maxpool(&s, w, h, k));
        // Every non-zero output is its input value; the global maximum always survives.
        for (o, v) in out.iter().zip(&s) {
            prop_assert!(*o == 0.0 || o == v);
        }
        let (imax, _) = s.iter().enumerate().fold((0, f32::MIN), |a, (i, &v)| if v > a.1 { (i, v) } else { a });
        prop_assert_eq!(out[imax], s[imax]);
    }
}

#[test]
fn maxpool_nms_examples_and_errors() {
    // 1×5 map, kernel 3: the local maxima 1 and 3 are kept; every other cell lies within the
    // window of a kept one and is zeroed.
    let s = [0.1, 0.9, 0.5, 0.8, 0.2];
    assert_eq!(maxpool_nms(&s, 5, 1, 3).unwrap(), vec![0.0, 0.9, 0.0, 0.8, 0.0]);
    // Kernel 1 keeps everything.
    assert_eq!(maxpool_nms(&s, 5, 1, 1).unwrap(), s.to_vec());
    assert!(maxpool_nms(&s, 4, 1, 3).is_err());
    assert!(maxpool_nms(&s, 5, 1, 2).is_err());
    assert!(maxpool_nms(&[f32::NAN], 1, 1, 3).is_err());
}
