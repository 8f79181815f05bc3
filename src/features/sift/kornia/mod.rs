//! The `sift-kornia` flavour: kornia 0.9.2's DoG + SIFT exactly as OpenGlue's
//! models/features/sift.py configures it, with OpenGlue's NMS and top-k.
//!
//! ```text
//! ScaleSpaceDetector(num_features = max_keypoints, mr_size=6.0,
//!     scale_pyr_module=ScalePyramid(3, 1.6, 32, double_image=True), resp_module=BlobDoG(),
//!     subpix_module=ConvQuadInterp3d(10), ori_module=LAFOrienter(19),
//!     minima_are_also_good=True, scale_space_response=True)
//! LAFDescriptor(SIFTDescriptor(41, rootsift=True), patch_size=41, grayscale_descriptor=True)
//! ```
//! and `Features.forward` (models/features/base.py): detector → `run_nms` → descriptor. (OpenGlue
//! passes the refiner as `nms_module=`, the keyword of older kornia releases; in 0.9.2 it is
//! `subpix_module`.)
//!
//! **Input**: a grey image with values in [0, 1], `(H, W)` row-major f32. OpenGlue's datasets make
//! it as `cv2.cvtColor(cv2.imread(path), cv2.COLOR_BGR2GRAY) / 255.` (8-bit grey from OpenCV's
//! fixed-point BT.601 weights, divided in f64, cast to f32); the CLI does the same
//! (`io::image::decode_gray_opencv`, then `/ 255`, as `pipeline::Extractor` does). kornia's own `rgb_to_grayscale` (used by
//! `LAFDescriptor` only for 3-channel input, never here) weighs `0.299 R + 0.587 G + 0.114 B` for
//! float images (`r·w_r`, then two `addcmul`), and for uint8 OpenCV's
//! `(9798 R + 19235 G + 3735 B + 2¹⁴) >> 15`.
//!
//! **Stages** (each module documents its formulas):
//! 1. [`pyramid`]: the scale space (doubled image, 6 levels per octave, σ = 1.6·2^{l/3}) and DoG;
//! 2. [`detect`](mod@detect): 3×3×3 extrema of the DoG (maxima and minima), quadratic refinement
//!    (`ConvQuadInterp3d(10)`), the 5-px border rule, the `max_keypoints` strongest by signed
//!    response, upright LAFs `6σ` in input pixels; then OpenGlue's `run_nms` (strict maxima of the
//!    response in a 9×9 window around the rounded centres, one detection per pixel) and top-k;
//! 3. [`patches`]: kornia's `extract_patches_from_pyramid` (pyrdown pyramid, `grid_sample`);
//! 4. [`orient`]: `LAFOrienter(19)`, the dominant gradient direction (36 bins) of a 19×19 patch;
//! 5. [`describe`]: `SIFTDescriptor(41)`, RootSIFT, kornia's angle-major layout.
//!
//! **Output** (the features file, [`crate::features::Features`]): keypoints = LAF centres (input
//! pixels, centres at integers), the oriented LAFs `[A | c]` (`A = diag(6σf_x, 6σf_y)·R(α)`, so
//! the scale is `6σ` and the orientation `atan2(a01, a00)` in kornia's convention), the signed DoG
//! responses as kornia reports them (OpenGlue feeds them to the matcher unchanged: no `abs`, no
//! log unless `log_response`), and 128-d descriptors; ordered by decreasing response.
//!
//! **Where OpenGlue/kornia leave something open**: ties in the final response ordering keep the
//! detector's order (PyTorch's `topk` leaves it unspecified); with fewer detections than
//! `max_keypoints`, kornia pads with zero frames which OpenGlue's NMS then drops, and they are not
//! output here either. Orientations and descriptors are computed only for the NMS survivors
//! (kornia orients all `max_keypoints` detections; orientation does not affect the NMS).
//!
//! **Determinism**: every parallel loop runs over fixed work units (rows, extremum chunks, keypoint
//! chunks) whose results do not depend on the thread count.

pub mod describe;
pub mod detect;
pub mod orient;
pub mod patches;
pub mod pyramid;
pub mod sort;

use crate::core::image::GrayImage;
use crate::core::parallel::{for_each_unit, SharedMut};
use detect::{candidate_laf, octave_candidates, rank, Detection};
use pyramid::ScaleSpace;

/// kornia's detection (`ScaleSpaceDetector.detect`, before orientation): up to `num_features`
/// detections by decreasing response (0 = all), and the number of output slots kornia fills
/// (`num_features`, or the detection count when 0).
pub fn detect(img: &GrayImage, num_features: usize) -> (Vec<Detection>, usize) {
    let mut ss = ScaleSpace::new(img, false);
    let mut all = Vec::new();
    let mut to_image = Vec::new();
    let mut o = 0;
    while let Some(oct) = ss.next_octave() {
        let mut c = octave_candidates(&oct, o);
        rank(&mut c);
        if num_features > 0 {
            c.truncate(num_features);
        }
        all.extend(c);
        to_image.push(oct.to_image);
        o += 1;
    }
    rank(&mut all);
    if num_features > 0 {
        all.truncate(num_features);
    }
    let dets: Vec<Detection> =
        all.iter().map(|c| Detection { laf: candidate_laf(c, to_image[c.octave]), response: c.response }).collect();
    let slots = if num_features > 0 { num_features } else { dets.len() };
    (dets, slots)
}

/// Oriented LAFs and descriptors of `lafs` (upright detector LAFs) on `img`.
pub fn orient_and_describe(img: &GrayImage, lafs: &[[[f32; 3]; 2]], rootsift: bool) -> (Vec<[[f32; 3]; 2]>, Vec<f32>) {
    let pyr = patches::PatchPyramid::new(img, orient::PATCH.min(describe::PATCH));
    let s19 = patches::PatchSampler::new(&pyr, orient::PATCH);
    let s41 = patches::PatchSampler::new(&pyr, describe::PATCH);
    let orienter = orient::Orienter::default();
    let describer = describe::Describer::new(rootsift);
    let n = lafs.len();
    let mut out_lafs = vec![[[0f32; 3]; 2]; n];
    let mut desc = vec![0f32; n * describe::DIM];
    const CHUNK: usize = 16;
    let (lp, dp) = (SharedMut(out_lafs.as_mut_ptr()), SharedMut(desc.as_mut_ptr()));
    #[allow(clippy::needless_range_loop)]
    for_each_unit(n.div_ceil(CHUNK), |u| {
        let mut p19 = vec![0f32; orient::PATCH * orient::PATCH];
        let mut p41 = vec![0f32; describe::PATCH * describe::PATCH];
        for i in u * CHUNK..((u + 1) * CHUNK).min(n) {
            s19.extract(&lafs[i], &mut p19);
            let laf = orient::rotate_laf(&lafs[i], orienter.angle(&p19));
            s41.extract(&laf, &mut p41);
            // SAFETY: unit u writes keypoints u·CHUNK..(u+1)·CHUNK only.
            unsafe {
                *lp.at(i) = laf;
                let d = std::slice::from_raw_parts_mut(dp.at(i * describe::DIM), describe::DIM);
                describer.describe(&p41, d);
            }
        }
    });
    (out_lafs, desc)
}
