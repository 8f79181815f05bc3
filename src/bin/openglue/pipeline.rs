//! The image → features → matches → geometry pipeline shared by `openglue match` and
//! `openglue match-pairs`.
//!
//! Frames: features are computed on the *processed* image, `rot90ᵏ(resize(original))` (`k` = the
//! EXIF-style rotation of a MegaDepth pairs line, counter-clockwise quarter turns as `np.rot90`;
//! 0 for `openglue match`). Keypoints reported to the user are mapped back to the *original*
//! image: first the rotation is undone exactly, then the resize through the pixel-centre
//! convention of OpenCV's INTER_LINEAR, `x₀ = (x + ½)·W₀/W − ½` (likewise y). Geometry is
//! estimated on original-frame keypoints, so intrinsics are those of the original image.

use std::time::Instant;

use clap::ValueEnum;
use openglue::features::sift::{sift_kornia, sift_opencv, SiftKorniaConfig, SiftOpencvConfig};
use openglue::features::{Features, SideInfoMethod};
use openglue::geometry::linalg::Mat3;
use openglue::geometry::magsac::{self, MagsacConfig, ModelKind};
use openglue::geometry::solvers::Point;
use openglue::io::image::{decode_gray_opencv, resize_bilinear};
use openglue::nn::{ConfigHints, OpenGlue};
use openglue::Error;
use openglue::GrayImage;
use serde::{Deserialize, Serialize};

/// The default model, embedded in the binary (D = 128, 6 stages, 4 heads, softmax, scale_rotation
/// side info, residual; its configuration is stored in the file's metadata).
pub const DEFAULT_MODEL: &[u8] = include_bytes!("../../../fixtures/models/default.safetensors");
/// How the embedded model is named in messages and outputs.
pub const DEFAULT_MODEL_NAME: &str = "<embedded default model fixtures/models/default.safetensors>";

#[derive(Clone, Copy, ValueEnum, PartialEq, Eq, Debug)]
pub enum Flavour {
    /// OpenGlue's OPENCV_SIFT: cv2 SIFT without contrast/edge rejection, NMS, top-k, RootSIFT.
    SiftOpencv,
    /// kornia 0.9.2 SIFT as OpenGlue's models/features/sift.py configures it (DoG, NMS, top-k, RootSIFT).
    SiftKornia,
}

impl Flavour {
    pub fn name(self) -> &'static str {
        match self {
            Flavour::SiftOpencv => "sift-opencv",
            Flavour::SiftKornia => "sift-kornia",
        }
    }
    /// Errors for flavours this version cannot extract.
    pub fn check_available(self) -> Result<(), Error> {
        match self {
            Flavour::SiftOpencv | Flavour::SiftKornia => Ok(()),
        }
    }
    /// Descriptor width of the flavour.
    pub fn descriptor_dim(self) -> usize {
        128
    }
}

/// `WxH` with W, H ≥ 1.
pub fn parse_size(s: &str) -> Result<(usize, usize), String> {
    let bad = || format!("'{s}' is not a size WxH with W, H ≥ 1 (e.g. 640x480)");
    let (w, h) = s.split_once(['x', 'X']).ok_or_else(bad)?;
    let w: usize = w.trim().parse().map_err(|_| bad())?;
    let h: usize = h.trim().parse().map_err(|_| bad())?;
    if w == 0 || h == 0 {
        return Err(bad());
    }
    Ok((w, h))
}

/// `--resize`: `None` keeps the original size (a newtype, as clap treats `Option` specially).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Resize(pub Option<(usize, usize)>);

/// `original` or `WxH`.
pub fn parse_resize(s: &str) -> Result<Resize, String> {
    if s.eq_ignore_ascii_case("original") {
        return Ok(Resize(None));
    }
    parse_size(s).map(|v| Resize(Some(v))).map_err(|e| format!("{e}, or 'original'"))
}

/// Everything that decides the features of an image.
#[derive(Clone, Debug, PartialEq)]
pub struct ExtractSettings {
    pub flavour: Flavour,
    pub max_keypoints: usize,
    pub nms_diameter: f32,
    /// `None`: the original size.
    pub resize: Option<(usize, usize)>,
    pub max_pixels: u64,
}

impl ExtractSettings {
    /// The settings that change the features, as JSON (the cache key and the outputs' record).
    pub fn to_json(&self) -> serde_json::Value {
        serde_json::json!({
            "features": self.flavour.name(),
            "max_keypoints": self.max_keypoints,
            "nms_diameter": self.nms_diameter,
            "resize": match self.resize { Some((w, h)) => format!("{w}x{h}"), None => "original".into() },
            "rootsift": true,
        })
    }
}

/// One image's features with what is needed to map them back to the original image.
#[derive(Clone, Debug)]
pub struct ImageFeatures {
    /// Features in the processed frame (see the module docs).
    pub features: Features,
    /// `[W, H]` of the original image.
    pub original_size: [u32; 2],
    /// Counter-clockwise quarter turns applied after resizing (0..=3).
    pub rotation: u8,
}

impl ImageFeatures {
    /// Keypoints in original-image pixels (see the module docs).
    pub fn keypoints_original(&self) -> Vec<[f32; 2]> {
        let [pw, ph] = self.features.image_size;
        // Size before the rotation (the resized image).
        let (rw, rh) = if self.rotation % 2 == 1 { (ph as f64, pw as f64) } else { (pw as f64, ph as f64) };
        let (sx, sy) = (self.original_size[0] as f64 / rw, self.original_size[1] as f64 / rh);
        self.features
            .keypoints
            .iter()
            .map(|&[x, y]| {
                let (mut x, mut y) = (x as f64, y as f64);
                // Undo the quarter turns one by one, tracking the width of the image before each.
                // A CCW turn of a w×h image maps (x, y) → (y, w − 1 − x); its inverse is
                // (x', y') → (w − 1 − y', x').
                let (mut w, mut h) = (pw as f64, ph as f64); // current (rotated) size
                for _ in 0..self.rotation % 4 {
                    // Before this turn the image was h×w: its width is the current height.
                    (x, y) = (h - 1.0 - y, x);
                    (w, h) = (h, w);
                }
                [((x + 0.5) * sx - 0.5) as f32, ((y + 0.5) * sy - 0.5) as f32]
            })
            .collect()
    }
}

/// Decodes an image to OpenCV's 8-bit grey (any of PNG, JPEG, PNM, TIFF; grey/RGB/RGBA, 8/16-bit).
pub fn decode(bytes: &[u8], source: &str, settings: &ExtractSettings) -> Result<GrayImage, Error> {
    decode_gray_opencv(bytes, source, settings.max_pixels)
}

/// `np.rot90(img, k)`: `k` counter-clockwise quarter turns.
pub fn rotate_ccw(img: &GrayImage, k: u8) -> GrayImage {
    let mut cur = img.clone();
    for _ in 0..k % 4 {
        let (w, h) = (cur.width, cur.height);
        // New image h' = w, w' = h; B[y'][x'] = A[x'][w − 1 − y'].
        let mut px = Vec::with_capacity(w * h);
        for yp in 0..w {
            for xp in 0..h {
                px.push(cur.pixels[xp * w + (w - 1 - yp)]);
            }
        }
        cur = GrayImage { width: h, height: w, pixels: px };
    }
    cur
}

/// Resizes, rotates and extracts features from a decoded image.
pub fn extract(img: GrayImage, source: &str, settings: &ExtractSettings, rotation: u8) -> Result<ImageFeatures, Error> {
    settings.flavour.check_available()?;
    let original_size = [img.width as u32, img.height as u32];
    let mut img = img;
    if let Some((w, h)) = settings.resize {
        if (w as u64).saturating_mul(h as u64) > settings.max_pixels {
            return Err(Error::Config(format!(
                "--resize {w}x{h} is {} pixels, more than --max-pixels {}",
                w as u128 * h as u128,
                settings.max_pixels
            )));
        }
        img = resize_bilinear(&img, w, h)?;
    }
    if !rotation.is_multiple_of(4) {
        img = rotate_ccw(&img, rotation);
    }
    if img.width < 2 || img.height < 2 {
        // After --resize the size is the user's choice, not the file's: say which one is too small.
        let what = match settings.resize {
            Some((w, h)) => format!("--resize {w}x{h} makes the image {}×{}", img.width, img.height),
            None => format!("image is {}×{}", img.width, img.height),
        };
        return Err(Error::Io { path: source.into(), message: format!("{what}, expected at least 2×2 pixels") });
    }
    let features = match settings.flavour {
        Flavour::SiftOpencv => {
            let config = SiftOpencvConfig {
                max_keypoints: settings.max_keypoints,
                nms_diameter: settings.nms_diameter,
                rootsift: true,
            };
            sift_opencv(&img, &config)?
        }
        Flavour::SiftKornia => {
            // kornia's input as OpenGlue makes it: OpenCV's 8-bit grey / 255 (f64), as f32; the NMS
            // window is an odd or even integer size (≤ 0: no NMS).
            let gray = GrayImage {
                width: img.width,
                height: img.height,
                pixels: img.pixels.iter().map(|&v| (v as f64 / 255.0) as f32).collect(),
            };
            let nms = if settings.nms_diameter > 0.0 { settings.nms_diameter.round() as usize } else { 0 };
            let config = SiftKorniaConfig { max_keypoints: settings.max_keypoints, nms_diameter: nms, rootsift: true };
            sift_kornia(&gray, &config)?
        }
    };
    Ok(ImageFeatures { features, original_size, rotation: rotation % 4 })
}

/// The flags `openglue match` and `openglue match-pairs` share: model, features and the robust fit.
#[derive(clap::Args)]
pub struct PipelineArgs {
    /// Model weights (safetensors, Lightning .ckpt or .pth) [default: the embedded default model].
    #[arg(long)]
    pub weights: Option<std::path::PathBuf>,
    /// Feature flavour.
    #[arg(long, value_enum, default_value = "sift-opencv")]
    pub features: Flavour,
    /// Keep at most N keypoints per image, the strongest by response (0 = all).
    #[arg(long, default_value_t = 2048)]
    pub max_keypoints: usize,
    /// Diameter of the greedy radius NMS in pixels (≤ 0 disables it).
    #[arg(long, default_value_t = 9.0, allow_negative_numbers = true)]
    pub nms_diameter: f32,
    /// Resize the images to W×H before extraction, or keep the original size; keypoints are
    /// always reported in original-image pixels.
    #[arg(long, value_parser = parse_resize, default_value = "original")]
    pub resize: Resize,
    /// Maximum inlier residual in pixels (Sampson distance for E/F, transfer error for H).
    #[arg(long, default_value_t = 1.0)]
    pub threshold: f64,
    /// Seed of the MAGSAC++ sampler (the same for every pair).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Confidence a mutual match must exceed [default: the model's stored config, else 0.2].
    #[arg(long)]
    pub match_threshold: Option<f64>,
    /// Refuse images (and resize targets) with more than P pixels.
    #[arg(long, default_value_t = openglue::io::image::DEFAULT_MAX_PIXELS)]
    pub max_pixels: u64,
}

impl PipelineArgs {
    /// Checks the extraction flags and returns them as settings.
    pub fn extract_settings(&self) -> Result<ExtractSettings, Error> {
        if !self.nms_diameter.is_finite() {
            return Err(Error::invalid("--nms-diameter", format!("{}, expected a finite number", self.nms_diameter)));
        }
        Ok(ExtractSettings {
            flavour: self.features,
            max_keypoints: self.max_keypoints,
            nms_diameter: self.nms_diameter,
            resize: self.resize.0,
            max_pixels: self.max_pixels,
        })
    }

    /// Loads `--weights` (or the embedded model) and checks that it fits the features, so that a
    /// model that does not fit fails before any image work. Returns the model, its name and hash.
    pub fn load_model(&self) -> Result<(OpenGlue<f32>, String, u64), Error> {
        let bytes = self.weights.as_ref().map(|p| crate::common::read(p)).transpose()?;
        let name = self.weights.as_ref().map(|p| p.display().to_string());
        let loaded = load_model(bytes.as_deref().zip(name.as_deref()), self.match_threshold)?;
        check_model_fits(&loaded.0, &loaded.1, self.features)?;
        Ok(loaded)
    }
}

/// Loads the matcher from `bytes` (the embedded default when `None`).
pub fn load_model(
    bytes: Option<(&[u8], &str)>,
    match_threshold: Option<f64>,
) -> Result<(OpenGlue<f32>, String, u64), Error> {
    let (b, name) = bytes.unwrap_or((DEFAULT_MODEL, DEFAULT_MODEL_NAME));
    let hints = ConfigHints { match_threshold, ..Default::default() };
    let model = OpenGlue::<f32>::from_bytes(b, name, &hints)?;
    Ok((model, name.to_string(), fnv1a64(b)))
}

/// Checks that the model was built for features of `flavour` (descriptor width, side information).
pub fn check_model_fits(model: &OpenGlue<f32>, model_name: &str, flavour: Flavour) -> Result<(), Error> {
    let c = &model.config;
    let mut problems = Vec::new();
    let d = flavour.descriptor_dim();
    if c.descriptor_dim != d {
        problems.push(format!(
            "it expects descriptors of width D = {}, but {} descriptors have width {d}",
            c.descriptor_dim,
            flavour.name()
        ));
    }
    if c.side_info == SideInfoMethod::Affine {
        problems.push(format!(
            "its side information is 'affine' (full affine shapes), but {} keypoints have similarity frames \
             (scale and orientation only); expected none, scale, rotation or scale_rotation",
            flavour.name()
        ));
    }
    if problems.is_empty() {
        Ok(())
    } else {
        Err(Error::mismatch(
            format!("model {model_name}"),
            format!("does not fit --features {}: {}", flavour.name(), problems.join("; ")),
        ))
    }
}

/// FNV-1a, 64 bits (stable names for caches and outputs; not cryptographic).
pub fn fnv1a64(bytes: &[u8]) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for &b in bytes {
        h ^= b as u64;
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    h
}

/// Which model to fit to the matches.
#[derive(Clone, Copy, ValueEnum, PartialEq, Eq, Debug)]
pub enum GeometryArg {
    Essential,
    Fundamental,
    Homography,
    None,
}

impl GeometryArg {
    pub fn name(self) -> &'static str {
        match self {
            GeometryArg::Essential => "essential",
            GeometryArg::Fundamental => "fundamental",
            GeometryArg::Homography => "homography",
            GeometryArg::None => "none",
        }
    }
}

/// Geometry settings of one pair.
#[derive(Clone, Debug)]
pub struct GeometrySettings {
    pub kind: GeometryArg,
    /// `(K0, K1)`, required for essential.
    pub k: Option<(Mat3, Mat3)>,
    pub threshold: f64,
    pub seed: u64,
}

/// Wall-clock seconds per stage.
#[derive(Clone, Debug, Default, Serialize, Deserialize, PartialEq)]
pub struct Seconds {
    pub decode: f64,
    pub extract0: f64,
    pub extract1: f64,
    /// Wall time of both extractions (they run in parallel under the `parallel` feature).
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub extract_wall: Option<f64>,
    #[serde(rename = "match")]
    pub match_: f64,
    pub geometry: f64,
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub viz: Option<f64>,
    pub total: f64,
}

/// The JSON output of one pair (`openglue match`, and one file per pair of `openglue match-pairs`).
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct MatchResult {
    pub image0: String,
    pub image1: String,
    /// `[W, H]` of the original images.
    pub image_size0: [u32; 2],
    pub image_size1: [u32; 2],
    /// Keypoints in original-image pixels (x, y; pixel centres at integers).
    pub keypoints0: Vec<[f32; 2]>,
    pub keypoints1: Vec<[f32; 2]>,
    /// `K × 2` index pairs `[i, j]`: keypoints0[i] ↔ keypoints1[j], in increasing i.
    pub matches: Vec<[usize; 2]>,
    /// Matcher confidence per match, `exp(log_assignment)`.
    pub confidence: Vec<f64>,
    /// Per match: within `threshold` px of the estimated model.
    pub inliers: Vec<bool>,
    pub num_matches: usize,
    pub geometry: String,
    pub found: bool,
    /// E (calibrated, `x̃1ᵀ E x̃0 = 0` on `K⁻¹`-normalised points), F or H (pixels); null when not found.
    pub model: Option<Mat3>,
    /// For essential: `X1 = R X0 + t`, |t| = 1.
    #[serde(rename = "R", skip_serializing_if = "Option::is_none", default)]
    pub r: Option<Mat3>,
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub t: Option<[f64; 3]>,
    pub num_inliers: usize,
    /// MAGSAC++ score `1 / loss`; null when not found.
    pub score: Option<f64>,
    /// The settings that produced this result (features, matcher, geometry).
    pub settings: serde_json::Value,
    pub seconds: Seconds,
}

/// Matcher and geometry on two images' features. `seconds.match_` and `seconds.geometry` are set;
/// the caller fills the other stages and `settings`.
pub fn match_and_verify(
    model: &OpenGlue<f32>,
    names: (&str, &str),
    f0: &ImageFeatures,
    f1: &ImageFeatures,
    geom: &GeometrySettings,
) -> Result<MatchResult, Error> {
    let t = Instant::now();
    let out = model.match_features(&f0.features, &f1.features)?;
    let pairs = out.matches.pairs();
    let confidence: Vec<f64> = pairs.iter().map(|&(i, _)| out.matches.matching_scores0[i]).collect();
    let match_s = t.elapsed().as_secs_f64();

    let t = Instant::now();
    let kp0 = f0.keypoints_original();
    let kp1 = f1.keypoints_original();
    let x0: Vec<Point> = pairs.iter().map(|&(i, _)| [kp0[i][0] as f64, kp0[i][1] as f64]).collect();
    let x1: Vec<Point> = pairs.iter().map(|&(_, j)| [kp1[j][0] as f64, kp1[j][1] as f64]).collect();
    let kind = match geom.kind {
        GeometryArg::Essential => Some(ModelKind::Essential),
        GeometryArg::Fundamental => Some(ModelKind::Fundamental),
        GeometryArg::Homography => Some(ModelKind::Homography),
        GeometryArg::None => None,
    };
    let mut est = None;
    if let Some(kind) = kind {
        if x0.len() >= kind.sample_size() {
            // PROSAC order: the matcher's confidence.
            let cfg = MagsacConfig {
                threshold: geom.threshold,
                seed: geom.seed,
                prosac_confidence: Some(confidence.clone()),
                ..Default::default()
            };
            est = magsac::estimate(kind, &x0, &x1, geom.k.as_ref().map(|(a, b)| (a, b)), &cfg)?;
        }
    }
    let geometry_s = t.elapsed().as_secs_f64();
    let k = pairs.len();
    Ok(MatchResult {
        image0: names.0.to_string(),
        image1: names.1.to_string(),
        image_size0: f0.original_size,
        image_size1: f1.original_size,
        keypoints0: kp0,
        keypoints1: kp1,
        matches: pairs.iter().map(|&(i, j)| [i, j]).collect(),
        confidence,
        inliers: est.as_ref().map_or_else(|| vec![false; k], |e| e.inliers.clone()),
        num_matches: k,
        geometry: geom.kind.name().to_string(),
        found: est.is_some(),
        model: est.as_ref().map(|e| e.model),
        r: est.as_ref().and_then(|e| e.pose.map(|p| p.0)),
        t: est.as_ref().and_then(|e| e.pose.map(|p| p.1)),
        num_inliers: est.as_ref().map_or(0, |e| e.num_inliers),
        score: est.as_ref().map(|e| e.score),
        settings: serde_json::Value::Null,
        seconds: Seconds { match_: match_s, geometry: geometry_s, ..Default::default() },
    })
}

/// The matcher and geometry settings recorded in every output.
pub fn settings_json(
    extract: &ExtractSettings,
    model_name: &str,
    model_hash: u64,
    model: &OpenGlue<f32>,
    geom: &GeometrySettings,
) -> serde_json::Value {
    serde_json::json!({
        "extract": extract.to_json(),
        "weights": model_name,
        "weights_fnv1a64": format!("{model_hash:016x}"),
        "match_threshold": model.config.match_threshold,
        "geometry": geom.kind.name(),
        "threshold": geom.threshold,
        "seed": geom.seed,
        "K0": geom.k.map(|k| k.0),
        "K1": geom.k.map(|k| k.1),
    })
}

/// Runs `a` and `b`, in parallel under the `parallel` feature.
pub fn join<A, B, RA, RB>(a: A, b: B) -> (RA, RB)
where
    A: FnOnce() -> RA + Send,
    B: FnOnce() -> RB + Send,
    RA: Send,
    RB: Send,
{
    #[cfg(feature = "parallel")]
    {
        rayon::join(a, b)
    }
    #[cfg(not(feature = "parallel"))]
    {
        (a(), b())
    }
}

/// `items.map(f)` in order, in parallel under the `parallel` feature.
pub fn par_map<T: Sync, R: Send>(items: &[T], f: impl Fn(&T) -> R + Sync + Send) -> Vec<R> {
    #[cfg(feature = "parallel")]
    {
        use rayon::prelude::*;
        items.par_iter().map(f).collect()
    }
    #[cfg(not(feature = "parallel"))]
    {
        items.iter().map(f).collect()
    }
}

/// `fx,fy,cx,cy` → K.
pub fn parse_k(s: &str, flag: &str) -> Result<Mat3, Error> {
    let v: Vec<&str> = s.split(',').map(str::trim).collect();
    let nums: Option<Vec<f64>> = v.iter().map(|x| x.parse::<f64>().ok().filter(|f| f.is_finite())).collect();
    match nums {
        Some(n) if n.len() == 4 && n[0] > 0.0 && n[1] > 0.0 => Ok(magsac::intrinsics(n[0], n[1], n[2], n[3])),
        _ => Err(Error::invalid(flag, format!("'{s}', expected fx,fy,cx,cy (four finite numbers, fx, fy > 0)"))),
    }
}
