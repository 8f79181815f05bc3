//! `--viz`: both images side by side (the lower one padded with black at the bottom), a line per
//! match from its keypoint in image 0 to its keypoint in image 1 (shifted right by W0).
//!
//! Lines are antialiased (Xiaolin Wu) and alpha-blended: inliers green with opacity
//! `0.35 + 0.65·confidence`, outliers red at opacity 0.6, matched keypoints as small white crosses.
//! With `--geometry none` every match is drawn in the inlier style; when a geometry was asked for
//! but no model was found, every match is an outlier. Unmatched keypoints are not drawn.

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

/// Renders the side-by-side image of `r` over `img0`, `img1` (see the module docs).
pub fn render(img0: &RgbImage, img1: &RgbImage, r: &PairResult) -> RgbImage {
    let (w0, h0) = img0.dimensions();
    let (w1, h1) = img1.dimensions();
    let mut out = RgbImage::new(w0 + w1, h0.max(h1));
    image::imageops::replace(&mut out, img0, 0, 0);
    image::imageops::replace(&mut out, img1, w0 as i64, 0);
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
            draw_line(&mut out, (p[0], p[1]), (q[0] + w0 as f32, q[1]), colour, alpha);
        }
    }
    // Mark the matched keypoints.
    for &[i, j] in &r.matches {
        for (x, y) in [(r.keypoints0[i][0], r.keypoints0[i][1]), (r.keypoints1[j][0] + w0 as f32, r.keypoints1[j][1])] {
            let (xi, yi) = (x.round() as i64, y.round() as i64);
            for (dx, dy) in [(0, 0), (1, 0), (-1, 0), (0, 1), (0, -1)] {
                blend(&mut out, xi + dx, yi + dy, [255.0, 255.0, 255.0], 0.8);
            }
        }
    }
    out
}

/// PNG bytes of `img`.
pub fn encode_png(img: &RgbImage, target: &str) -> Result<Vec<u8>, Error> {
    let mut buf = std::io::Cursor::new(Vec::new());
    img.write_to(&mut buf, image::ImageFormat::Png)
        .map_err(|e| Error::Io { path: target.into(), message: format!("cannot encode PNG: {e}") })?;
    Ok(buf.into_inner())
}
