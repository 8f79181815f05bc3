//! `openglue extract`: Extract local features from an image.
//!
//! ```text
//! openglue extract IMAGE --features sift-opencv [--max-keypoints N] [--nms-diameter D]
//!     [--resize WxH] [--max-pixels P] --output F.safetensors
//! ```
//!
//! The image (PNG, JPEG, PNM/PGM, TIFF; grey, RGB or RGBA, 8 or 16 bits) is converted to OpenCV's
//! 8-bit grey (`Y = 0.299 R + 0.587 G + 0.114 B` in OpenCV 5's 15-bit fixed point, 16-bit samples by
//! their high byte; see `openglue::image_io`), optionally resized (`--resize`, bilinear with
//! OpenCV's INTER_LINEAR sample positions), and described with the chosen flavour. The features
//! file (keypoints, lafs, responses, descriptors, image_size = the size features were computed
//! at) is written atomically; its metadata holds the flavour and parameters as JSON under
//! `openglue_extract`.

use std::collections::HashMap;
use std::path::PathBuf;

use clap::{Args, ValueEnum};
use openglue::features::sift::{sift_opencv, SiftOpencvConfig};
use openglue::image_io::{decode_gray_opencv, resize_bilinear, DEFAULT_MAX_PIXELS};
use openglue::Error;

use crate::common::{check_outputs, read, write_atomic};

#[derive(Clone, Copy, ValueEnum, PartialEq, Debug)]
pub enum Flavour {
    /// OpenGlue's OPENCV_SIFT: cv2 SIFT without contrast/edge rejection, NMS, top-k, RootSIFT.
    SiftOpencv,
    /// kornia 0.9.2 SIFT as OpenGlue's models/features/sift.py configures it (not available yet).
    SiftKornia,
}

#[derive(Args)]
pub struct ExtractArgs {
    /// The image (PNG, JPEG, PNM/PGM or TIFF).
    image: PathBuf,
    /// Feature flavour.
    #[arg(long, value_enum)]
    features: Flavour,
    /// Keep at most N keypoints, the strongest by response (0 = all).
    #[arg(long, default_value_t = 2048)]
    max_keypoints: usize,
    /// Diameter of the greedy radius NMS in pixels (≤ 0 disables it).
    #[arg(long, default_value_t = 9.0, allow_negative_numbers = true)]
    nms_diameter: f32,
    /// Resize the image to W×H pixels before extraction, e.g. 640x480.
    #[arg(long, value_parser = parse_size)]
    resize: Option<(usize, usize)>,
    /// Refuse images (and resize targets) with more than P pixels.
    #[arg(long, default_value_t = DEFAULT_MAX_PIXELS)]
    max_pixels: u64,
    /// Output features file (safetensors).
    #[arg(long, short)]
    output: PathBuf,
}

fn parse_size(s: &str) -> Result<(usize, usize), String> {
    let bad = || format!("'{s}' is not a size WxH with W, H ≥ 1 (e.g. 640x480)");
    let (w, h) = s.split_once(['x', 'X']).ok_or_else(bad)?;
    let w: usize = w.trim().parse().map_err(|_| bad())?;
    let h: usize = h.trim().parse().map_err(|_| bad())?;
    if w == 0 || h == 0 {
        return Err(bad());
    }
    Ok((w, h))
}

pub fn run(a: ExtractArgs) -> Result<(), Error> {
    if a.features == Flavour::SiftKornia {
        return Err(Error::Config(
            "--features sift-kornia is not available in this version; use --features sift-opencv".into(),
        ));
    }
    check_outputs(&[&a.image], &[&a.output])?;
    let source = a.image.display().to_string();
    let bytes = read(&a.image)?;
    let mut img = decode_gray_opencv(&bytes, &source, a.max_pixels)?;
    if let Some((w, h)) = a.resize {
        if (w as u64).saturating_mul(h as u64) > a.max_pixels {
            return Err(Error::Config(format!(
                "--resize {w}x{h} is {} pixels, more than --max-pixels {}",
                w as u128 * h as u128,
                a.max_pixels
            )));
        }
        img = resize_bilinear(&img, w, h)?;
    }
    if img.width < 2 || img.height < 2 {
        return Err(Error::Io {
            path: source,
            message: format!("image is {}×{}, expected at least 2×2 pixels", img.width, img.height),
        });
    }
    let config = SiftOpencvConfig { max_keypoints: a.max_keypoints, nms_diameter: a.nms_diameter, rootsift: true };
    let features = sift_opencv(&img, &config)?;
    let meta = serde_json::json!({
        "features": "sift-opencv",
        "image": source,
        "max_keypoints": a.max_keypoints,
        "nms_diameter": a.nms_diameter,
        "rootsift": true,
        "image_size": [img.width, img.height],
    });
    let mut m = HashMap::new();
    m.insert("openglue_extract".to_string(), meta.to_string());
    let out = features.to_safetensors(Some(m))?;
    write_atomic(&a.output, &out)
}
