//! `--viz`: both images side by side (the lower one padded with black at the bottom), a line per
//! match from its keypoint in image 0 to its keypoint in image 1 (shifted right by W0).
//!
//! Lines are antialiased (Xiaolin Wu) and alpha-blended: inliers green with opacity
//! `0.35 + 0.65·confidence`, outliers red at opacity 0.6, matched keypoints as small white crosses.
//! With `--geometry none` every match is drawn in the inlier style; when a geometry was asked for
//! but no model was found, every match is an outlier. Unmatched keypoints are not drawn.
//!
//! A canvas over [`MAX_CANVAS_PIXELS`] (one very wide and one very tall image, each within
//! `--max-pixels`, would need W0 + W1 by max(H0, H1)) is drawn with both images scaled down by one
//! common factor, so that drawing never exhausts memory.

use image::imageops::FilterType;
use image::RgbImage;
use openglue::Error;

use openglue::PairResult;

/// Decodes an image for display (any colour type, 8 or 16 bits, becomes 8-bit RGB).
pub fn decode_rgb(bytes: &[u8], source: &str) -> Result<RgbImage, Error> {
    let img = image::load_from_memory(bytes)
        .map_err(|e| Error::Io { path: source.into(), message: format!("cannot decode image for --viz: {e}") })?;
    Ok(img.to_rgb8())
}

fn blend(img: &mut RgbImage, x: i64, y: i64, colour: [f32; 3], alpha: f32) {
    if x < 0 || y < 0 || x >= img.width() as i64 || y >= img.height() as i64 || alpha <= 0.0 {
        return;
    }
    let a = alpha.min(1.0);
    let p = img.get_pixel_mut(x as u32, y as u32);
    for (v, c) in p.0.iter_mut().zip(colour) {
        *v = (*v as f32 * (1.0 - a) + c * a).round().clamp(0.0, 255.0) as u8;
    }
}

/// Xiaolin Wu's antialiased line from `(x0, y0)` to `(x1, y1)` (pixel centres at integers).
pub fn draw_line(img: &mut RgbImage, (mut x0, mut y0): (f32, f32), (mut x1, mut y1): (f32, f32), c: [f32; 3], a: f32) {
    if !(x0.is_finite() && y0.is_finite() && x1.is_finite() && y1.is_finite()) {
        return;
    }
    let steep = (y1 - y0).abs() > (x1 - x0).abs();
    if steep {
        std::mem::swap(&mut x0, &mut y0);
        std::mem::swap(&mut x1, &mut y1);
    }
    if x0 > x1 {
        std::mem::swap(&mut x0, &mut x1);
        std::mem::swap(&mut y0, &mut y1);
    }
    let dx = x1 - x0;
    let grad = if dx == 0.0 { 1.0 } else { (y1 - y0) / dx };
    // Clip the iteration range to the image extent along the major axis.
    let major = if steep { img.height() } else { img.width() } as f32;
    let xs = x0.round().max(0.0) as i64;
    let xe = x1.round().min(major - 1.0) as i64;
    let mut plot = |x: i64, y: i64, w: f32| {
        if steep {
            blend(img, y, x, c, a * w)
        } else {
            blend(img, x, y, c, a * w)
        }
    };
    for x in xs..=xe {
        let y = y0 + grad * (x as f32 - x0);
        let yf = y.floor();
        let f = y - yf;
        plot(x, yf as i64, 1.0 - f);
        plot(x, yf as i64 + 1, f);
    }
}

/// The largest side-by-side canvas drawn at full size, in pixels (192 MB of RGB). Two images of the
/// same shape within the default `--max-pixels` (25 000 000 each) always fit.
pub const MAX_CANVAS_PIXELS: u64 = 64_000_000;

/// The drawn sizes of two images `(w, h)`: unchanged when the side-by-side canvas fits in
/// [`MAX_CANVAS_PIXELS`], else both scaled by the largest common factor that fits (no side below 1).
/// Returns the sizes and the factor.
pub fn drawn_sizes(a: (u32, u32), b: (u32, u32)) -> ((u32, u32), (u32, u32), f64) {
    let scaled = |(w, h): (u32, u32), s: f64| {
        if s >= 1.0 {
            (w, h)
        } else {
            (((w as f64 * s) as u32).max(1), ((h as f64 * s) as u32).max(1))
        }
    };
    let area = |a: (u32, u32), b: (u32, u32)| (a.0 as u64 + b.0 as u64) * a.1.max(b.1) as u64;
    let mut s = 1.0;
    loop {
        let (sa, sb) = (scaled(a, s), scaled(b, s));
        let n = area(sa, sb);
        // Ends: at worst every side is 1 and the canvas 2 pixels.
        if n <= MAX_CANVAS_PIXELS {
            return (sa, sb, s);
        }
        s *= (MAX_CANVAS_PIXELS as f64 / n as f64).sqrt().min(0.999);
    }
}

/// `img` resized to `size` (itself when the size is unchanged).
fn fit(img: &RgbImage, size: (u32, u32)) -> std::borrow::Cow<'_, RgbImage> {
    if img.dimensions() == size {
        std::borrow::Cow::Borrowed(img)
    } else {
        std::borrow::Cow::Owned(image::imageops::resize(img, size.0, size.1, FilterType::Triangle))
    }
}

/// A black canvas, or an error (not an abort) when its memory cannot be had.
fn canvas(w: u32, h: u32, target: &str) -> Result<RgbImage, Error> {
    let too_big = || Error::Io {
        path: target.into(),
        message: format!("cannot draw --viz: no memory for the {w}×{h} side-by-side canvas"),
    };
    let bytes = (w as usize).checked_mul(h as usize).and_then(|n| n.checked_mul(3)).ok_or_else(too_big)?;
    let mut buf = Vec::new();
    buf.try_reserve_exact(bytes).map_err(|_| too_big())?;
    buf.resize(bytes, 0);
    Ok(RgbImage::from_raw(w, h, buf).expect("the buffer holds w·h RGB pixels"))
}

/// A side-by-side picture and the factor its images were scaled by (1 at full size).
pub struct Rendered {
    pub image: RgbImage,
    pub scale: f64,
}

/// Renders the side-by-side image of `r` over `img0`, `img1` (see the module docs); `target`
/// names the output in errors.
pub fn render(img0: &RgbImage, img1: &RgbImage, r: &PairResult, target: &str) -> Result<Rendered, Error> {
    let (size0, size1, scale) = drawn_sizes(img0.dimensions(), img1.dimensions());
    // Per axis and image, as rounding makes the factors differ slightly; exactly 1 at full size.
    let factor =
        |img: &RgbImage, size: (u32, u32)| (size.0 as f32 / img.width() as f32, size.1 as f32 / img.height() as f32);
    let (f0, f1) = (factor(img0, size0), factor(img1, size1));
    let (img0, img1) = (fit(img0, size0), fit(img1, size1));
    let (w0, h0) = size0;
    let (w1, h1) = size1;
    let mut out = canvas(w0 + w1, h0.max(h1), target)?;
    image::imageops::replace(&mut out, &*img0, 0, 0);
    image::imageops::replace(&mut out, &*img1, w0 as i64, 0);
    let at0 = |p: [f32; 2]| (p[0] * f0.0, p[1] * f0.1);
    let at1 = |q: [f32; 2]| (q[0] * f1.0 + w0 as f32, q[1] * f1.1);
    let unverified = r.geometry == "none";
    // Outliers first so that inliers are drawn on top.
    for pass in [false, true] {
        for (k, &[i, j]) in r.matches.iter().enumerate() {
            let inlier = unverified || r.inliers.get(k).copied().unwrap_or(false);
            if inlier != pass {
                continue;
            }
            let (p, q) = (r.keypoints0[i], r.keypoints1[j]);
            let conf = r.confidence.get(k).copied().unwrap_or(0.0).clamp(0.0, 1.0) as f32;
            let (colour, alpha) =
                if inlier { ([40.0, 230.0, 80.0], 0.35 + 0.65 * conf) } else { ([235.0, 40.0, 40.0], 0.6) };
            draw_line(&mut out, at0(p), at1(q), colour, alpha);
        }
    }
    // Mark the matched keypoints.
    for &[i, j] in &r.matches {
        for (x, y) in [at0(r.keypoints0[i]), at1(r.keypoints1[j])] {
            let (xi, yi) = (x.round() as i64, y.round() as i64);
            for (dx, dy) in [(0, 0), (1, 0), (-1, 0), (0, 1), (0, -1)] {
                blend(&mut out, xi + dx, yi + dy, [255.0, 255.0, 255.0], 0.8);
            }
        }
    }
    Ok(Rendered { image: out, scale })
}

/// PNG bytes of `img`.
pub fn encode_png(img: &RgbImage, target: &str) -> Result<Vec<u8>, Error> {
    let mut buf = std::io::Cursor::new(Vec::new());
    img.write_to(&mut buf, image::ImageFormat::Png)
        .map_err(|e| Error::Io { path: target.into(), message: format!("cannot encode PNG: {e}") })?;
    Ok(buf.into_inner())
}
