//! `nn.MaxPool2d(kernel_size, stride)` without padding or dilation (`ceil_mode=False`).

use crate::core::error::{Error, Result};
use crate::core::real::Real;

use super::maps::Maps;

/// `(N, C, H, W)` → `(N, C, ⌊(H − k)/s⌋ + 1, ⌊(W − k)/s⌋ + 1)`, each output the maximum of its
/// `k × k` window whose top-left input pixel is `(s·i, s·j)`. NaN propagates (a window holding NaN
/// gives NaN), as in PyTorch. Errors when the window is larger than the input or `k` or `s` is 0.
pub fn max_pool2d<T: Real>(x: &Maps<T>, kernel: usize, stride: usize) -> Result<Maps<T>> {
    if kernel == 0 || stride == 0 || x.height < kernel || x.width < kernel {
        return Err(Error::invalid(
            "max pooling",
            format!(
                "window {kernel}, stride {stride} on {}×{} maps; expected 1 ≤ window ≤ the map size and stride ≥ 1",
                x.height, x.width
            ),
        ));
    }
    let (ho, wo) = ((x.height - kernel) / stride + 1, (x.width - kernel) / stride + 1);
    let mut y = Maps::zeros(x.batch, x.channels, ho, wo);
    let (w, p) = (x.width, x.plane_len());
    for (src, dst) in x.data.chunks(p).zip(y.data.chunks_mut(ho * wo)) {
        for i in 0..ho {
            for j in 0..wo {
                let mut m = T::neg_infinity();
                for u in 0..kernel {
                    let row = &src[(i * stride + u) * w + j * stride..][..kernel];
                    for &v in row {
                        if v > m || v.is_nan() {
                            m = v;
                        }
                    }
                }
                dst[i * wo + j] = m;
            }
        }
    }
    Ok(y)
}
