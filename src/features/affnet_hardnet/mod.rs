//! Flavour `dog-affnet-hardnet`: OpenGlue's `DoGOpenCVAffNetHardNet`
//! (models/features/opencv/dog_affnet_harnet.py; config/features/dog_opencv_affnet_hardnet.yaml:
//! `max_keypoints` 2048, `nms_diameter` 9) on kornia 0.9.2: OpenCV's DoG keypoints, AffNet affine
//! shapes, OriNet orientations and HardNet descriptors.
//!
//! # Input
//! A [`GrayImage`] of 8-bit grey levels `0..=255` (as f32), `W × H`. OpenGlue feeds the module
//! `torch.FloatTensor(grey) / 255.` and converts it back for OpenCV with
//! `(tensor_to_image(t) · 255).astype(uint8)`; in f32 that round trip returns every one of the 256
//! levels unchanged, so OpenCV sees the grey levels themselves and the networks see `v / 255`
//! (f32 division). Pixel centres are at integer coordinates (OpenCV's and kornia's convention).
//!
//! # Stages (N keypoints; LAFs `[A | c]` in pixels, see [`crate::features::laf`])
//! 1. **Detection** ([`detect`]): `cv2.SIFT_create(contrastThreshold=-10000,
//!    edgeThreshold=-10000).detect` ([`crate::features::sift::opencv`]), OpenGlue's greedy radius
//!    NMS by response (radius `nms_diameter / 2`; `≤ 0` skips it) and the `max_keypoints`
//!    strongest (0 = all), ordered by decreasing response (OpenGlue's `np.argpartition` leaves the
//!    order unspecified; the set is the same). LAFs as kornia_moons' `laf_from_opencv_SIFT_kpts`:
//!    `c = kp.pt`, `A = s·R(θ)`, `s = 6·kp.size`, `θ = −kp.angle` degrees,
//!    `R(θ) = [[cos θ, sin θ], [−sin θ, cos θ]]` (`θ` converted with `f32(π/180)`). Responses:
//!    `kp.response`, OpenGlue's scores.
//! 2. **Patches** ([`PatchImage`]): kornia's `extract_patches_from_pyramid(img, laf, PS=32)` on
//!    `img = grey / 255` ([`crate::features::sift::kornia::patches`]): cell `(i, j)` samples
//!    `c + A·(u_j, u_i)`, `u_k = (2k + 1)/32 − 1`, bilinearly from the `pyrdown` level
//!    `⌊log₂(2·scale(A)/32)⌋`. Each network gets `(N, 1, 32, 32)` patches.
//! 3. **AffNet** ([`affnet`], `LAFAffNetShapeEstimator(preserve_orientation=True)`): on the patch
//!    of the upright frame `make_upright(L)`, AffNet predicts `(x₀, x₁, x₂)`; the LAF takes the
//!    shape `[[1 + x₀, 0], [x₁, 1 + x₂]]` composed with the frame, rescaled to `L`'s scale
//!    `sqrt(|det A|)` and turned back to `L`'s orientation `atan2(a01, a00)`: centre, scale and
//!    orientation are kept.
//! 4. **OriNet** ([`orinet`], `LAFOrienter(32, angle_detector=OriNet)`): on the patch of the
//!    AffNet LAF, OriNet predicts an angle `φ = atan2(x, y)` (radians) and the LAF turns by `φ`:
//!    `A ← A·R(rad2deg(φ))`.
//! 5. **HardNet** ([`hardnet`]): on the patch of the final LAF, a unit-norm 128-D descriptor.
//!
//! Each network standardises its patch first (`(x − μ)/(σ + 1e-6)`, unbiased `σ` over the 1024
//! values); dropout is the identity (eval mode); batch normalisations use the running statistics
//! (`eps = 1e-5`).
//!
//! # Output
//! [`Features`] with the keypoints `c` (the SIFT positions, unchanged by AffNet and OriNet), the
//! final LAFs of stage 4 (the matcher's side information), the SIFT responses, the `(N, 128)`
//! HardNet descriptors and `image_size = [W, H]`, keypoints by decreasing response.
//!
//! # Weights
//! Three torch checkpoints (`{'state_dict': …}`, legacy pre-1.6 torch format as published), read
//! from memory by [`DogAffNetHardNet::from_checkpoints`] (the library has no file system). kornia
//! 0.9.2 downloads them from (first choice, then fallback):
//!
//! | network | file | URLs |
//! |---------|------|------|
//! | AffNet  | `AffNet.pth` | `https://huggingface.co/kornia/affnet/resolve/main/AffNet.pth`, `https://github.com/ducha-aiki/affnet/raw/master/pretrained/AffNet.pth` |
//! | OriNet  | `OriNet.pth` | `https://huggingface.co/kornia/orinet/resolve/main/OriNet.pth`, `https://github.com/ducha-aiki/affnet/raw/master/pretrained/OriNet.pth` |
//! | HardNet | `checkpoint_liberty_with_aug.pth` | `https://huggingface.co/kornia/hardnet/resolve/main/checkpoint_liberty_with_aug.pth`, `https://github.com/DagnyT/hardnet/raw/master/pretrained/train_liberty_with_aug/checkpoint_liberty_with_aug.pth` |
//!
//! and caches them under those names in torch hub's `checkpoints` folder
//! (`$TORCH_HOME/hub/checkpoints`, by default `~/.cache/torch/hub/checkpoints`), so a machine that
//! has run the reference already holds them there.
//!
//! # Work and determinism
//! The networks run on groups of [`GROUP`] patches, one group per work unit, each group as
//! channel-major matrix products (im2col panels and packed AVX-512 or AVX2 + FMA kernels, which
//! give the same bits; the crate's generic gemm without AVX2 and FMA); the units are fixed by `N`
//! alone, so the result is bit-identical for every thread count. HardNet dominates: about 39 M
//! multiply-adds per patch, 80 G for 2048 keypoints (AffNet and OriNet about 10 M each). Speed is
//! measured with scripts/bench_extractors.py, which times the whole `openglue extract` against
//! the reference: with 2 threads on an AMD EPYC, `dog-affnet-hardnet` takes 0.864 s where
//! OpenGlue's PyTorch module takes 2.302 s (0.38×).

pub mod affnet;
mod frames;
mod gemm;
pub mod hardnet;
pub mod orinet;
mod patchnet;
mod stack;

pub use affnet::{AffNet, AFFNET_FILE};
pub use hardnet::{HardNet, HARDNET_DIM, HARDNET_FILE};
pub use orinet::{OriNet, ORINET_FILE};
pub use patchnet::{GROUP, PATCH_LEN, PATCH_SIZE};

use crate::core::error::{Error, Result};
use crate::core::image::GrayImage;
use crate::features::file::Features;
use crate::features::laf::Laf;
use crate::features::sift::kornia::patches::{PatchPyramid, PatchSampler};
use crate::features::sift::{opencv, opencv_strongest};

/// Parameters of OpenGlue's `DoGOpenCVAffNetHardNet` (config/features/dog_opencv_affnet_hardnet.yaml).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DogAffNetHardNetConfig {
    /// Keep at most this many keypoints, the strongest (0 = all). Default 2048.
    pub max_keypoints: usize,
    /// NMS diameter in pixels (≤ 0 disables NMS). Default 9.
    pub nms_diameter: f32,
}

impl Default for DogAffNetHardNetConfig {
    fn default() -> Self {
        DogAffNetHardNetConfig { max_keypoints: 2048, nms_diameter: 9.0 }
    }
}

/// The three networks of the flavour.
#[derive(Debug, Clone)]
pub struct DogAffNetHardNet {
    /// Affine shape estimator.
    pub affnet: AffNet,
    /// Orientation estimator.
    pub orinet: OriNet,
    /// Descriptor.
    pub hardnet: HardNet,
}

impl DogAffNetHardNet {
    /// Reads the three published checkpoints from memory, each given as `(bytes, source)` where
    /// `source` names the file in errors (e.g. `"AffNet.pth"`): [`AFFNET_FILE`], [`ORINET_FILE`]
    /// and [`HARDNET_FILE`] (see the module docs for where they come from). A missing,
    /// mis-shaped or non-finite tensor is an error naming the key and the file.
    pub fn from_checkpoints(affnet: (&[u8], &str), orinet: (&[u8], &str), hardnet: (&[u8], &str)) -> Result<Self> {
        Ok(DogAffNetHardNet {
            affnet: AffNet::from_checkpoint(affnet.0, affnet.1)?,
            orinet: OriNet::from_checkpoint(orinet.0, orinet.1)?,
            hardnet: HardNet::from_checkpoint(hardnet.0, hardnet.1)?,
        })
    }

    /// Stage 3 (AffNet): the LAFs with AffNet's shapes, each keeping its centre, scale and
    /// orientation (see [`affnet`]). Patches from `image`.
    pub fn adapt_shapes(&self, image: &PatchImage, lafs: &[Laf<f32>]) -> Result<Vec<Laf<f32>>> {
        self.affnet.adapt(&image.sampler(), lafs)
    }

    /// Stage 4 (OriNet): the LAFs turned by OriNet's angles (see [`orinet`]).
    pub fn orient(&self, image: &PatchImage, lafs: &[Laf<f32>]) -> Result<Vec<Laf<f32>>> {
        self.orinet.orient(&image.sampler(), lafs)
    }

    /// Stage 5 (HardNet): row-major `(N, 128)` unit descriptors of the LAFs' patches.
    pub fn describe(&self, image: &PatchImage, lafs: &[Laf<f32>]) -> Result<Vec<f32>> {
        self.hardnet.describe(&image.sampler(), lafs)
    }
}

/// The image the networks sample their patches from: `grey / 255` and its `pyrdown` levels.
pub struct PatchImage {
    pyramid: PatchPyramid,
}

impl PatchImage {
    /// From 8-bit grey levels (as f32), divided by 255 as OpenGlue does.
    pub fn new(image: &GrayImage) -> Result<PatchImage> {
        image.validate("dog-affnet-hardnet input image")?;
        let scaled = GrayImage {
            width: image.width,
            height: image.height,
            pixels: image.pixels.iter().map(|v| v / 255.0).collect(),
        };
        Ok(PatchImage { pyramid: PatchPyramid::new(&scaled, PATCH_SIZE) })
    }

    fn sampler(&self) -> PatchSampler<'_> {
        PatchSampler::new(&self.pyramid, PATCH_SIZE)
    }

    /// kornia's `extract_patches_from_pyramid(img, lafs, 32)`: `N` row-major `32 × 32` patches.
    pub fn patches(&self, lafs: &[Laf<f32>]) -> Vec<f32> {
        let sampler = self.sampler();
        let mut out = vec![0.0; lafs.len() * PATCH_LEN];
        for (l, p) in lafs.iter().zip(out.chunks_exact_mut(PATCH_LEN)) {
            sampler.extract(l, p);
        }
        out
    }

    /// The patches AffNet sees: those of `make_upright(L)` (see [`affnet`]).
    pub fn upright_patches(&self, lafs: &[Laf<f32>]) -> Vec<f32> {
        let frames: Vec<Laf<f32>> = lafs.iter().map(|l| frames::make_upright(&affnet::sanitized(l))).collect();
        self.patches(&frames)
    }
}

/// Stage 1: SIFT keypoints after NMS and top-k, as LAFs.
#[derive(Debug, Clone, PartialEq)]
pub struct Detections {
    /// kornia_moons' LAF of each keypoint (see the module docs).
    pub lafs: Vec<Laf<f32>>,
    /// OpenCV's response of each keypoint.
    pub responses: Vec<f32>,
}

/// Stage 1 (see the module docs): `image` holds 8-bit grey levels as f32.
pub fn detect(image: &GrayImage, config: &DogAffNetHardNetConfig) -> Result<Detections> {
    if !config.nms_diameter.is_finite() {
        return Err(Error::invalid(
            "dog-affnet-hardnet nms_diameter",
            format!("{}, expected a finite number", config.nms_diameter),
        ));
    }
    image.validate("dog-affnet-hardnet input image")?;
    let pyr = opencv::build_pyramid(&image.pixels, image.width, image.height);
    let kps = opencv_strongest(&pyr, config.nms_diameter, config.max_keypoints)?;
    Ok(Detections {
        // kornia_moons: an angle < 0 (OpenCV's "not computed") gives an upright LAF.
        lafs: kps
            .iter()
            .map(|k| frames::from_center_scale_ori(k.pt, 6.0 * k.size, if k.angle >= 0.0 { -k.angle } else { 0.0 }))
            .collect(),
        responses: kps.iter().map(|k| k.response).collect(),
    })
}

/// The `dog-affnet-hardnet` flavour (see the module docs): `image` holds 8-bit grey levels as
/// f32; returns keypoints, final LAFs, responses and `(N, 128)` HardNet descriptors, by
/// decreasing response.
pub fn dog_affnet_hardnet(
    image: &GrayImage,
    model: &DogAffNetHardNet,
    config: &DogAffNetHardNetConfig,
) -> Result<Features> {
    let det = detect(image, config)?;
    let patches = PatchImage::new(image)?;
    let shaped = model.adapt_shapes(&patches, &det.lafs)?;
    let lafs = model.orient(&patches, &shaped)?;
    let descriptors = model.describe(&patches, &lafs)?;
    Ok(Features {
        keypoints: lafs.iter().map(|l| [l[0][2], l[1][2]]).collect(),
        lafs,
        responses: det.responses,
        descriptors,
        descriptor_dim: HARDNET_DIM,
        image_size: [image.width as u32, image.height as u32],
    })
}
