//! Bilinear sampling of a map at arbitrary points: `F.grid_sample(mode="bilinear",
//! padding_mode="zeros", align_corners=False)` with a `(1, 1, P, 2)` grid.

use crate::core::real::Real;

use super::maps::Maps;

/// Samples every channel of image `n` of `x` at `points` given in grid coordinates `(g_x, g_y)`,
/// `−1` and `+1` being the outer edges of the first and last pixel (`align_corners=False`), and
/// returns the `(P, C)` samples row-major (one row per point).
///
/// Pixel coordinates `ix = ((g_x + 1)·W − 1)/2`, `iy = ((g_y + 1)·H − 1)/2` (pixel centres at
/// integers); with `x₀ = ⌊ix⌋`, `y₀ = ⌊iy⌋`, `w = ix − x₀`, `n = iy − y₀`, the sample is
/// `p₀₀(1−n)(1−w) + p₀₁(1−n)w + p₁₀n(1−w) + p₁₁nw`, summed in that order, a neighbour outside the
/// map counting as 0 (PyTorch's CPU kernel computes the same weights in the same order).
pub fn sample_bilinear<T: Real>(x: &Maps<T>, n: usize, points: &[[T; 2]]) -> Vec<T> {
    let (c, h, w) = (x.channels, x.height, x.width);
    let two = T::one() + T::one();
    let mut out = vec![T::zero(); points.len() * c];
    let img = x.image(n);
    for (p, &[gx, gy]) in points.iter().enumerate() {
        let ix = ((gx + T::one()) * T::of(w as f64) - T::one()) / two;
        let iy = ((gy + T::one()) * T::of(h as f64) - T::one()) / two;
        let (x0, y0) = (ix.floor(), iy.floor());
        let (we, ns) = (ix - x0, iy - y0);
        let (ww, nn) = (T::one() - we, T::one() - ns);
        let corners = [
            (y0, x0, nn * ww),
            (y0, x0 + T::one(), nn * we),
            (y0 + T::one(), x0, ns * ww),
            (y0 + T::one(), x0 + T::one(), ns * we),
        ];
        let row = &mut out[p * c..(p + 1) * c];
        for (cy, cx, weight) in corners {
            let inside = cx >= T::zero() && cy >= T::zero() && cx < T::of(w as f64) && cy < T::of(h as f64);
            if !inside {
                continue;
            }
            let offset = cy.to_usize().unwrap_or(0) * w + cx.to_usize().unwrap_or(0);
            for (ch, r) in row.iter_mut().enumerate() {
                *r += img[ch * h * w + offset] * weight;
            }
        }
    }
    out
}
