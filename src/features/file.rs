//! The features file: one image's local features as a safetensors file.
//!
//! | tensor        | shape   | dtype | meaning                                             |
//! |---------------|---------|-------|-----------------------------------------------------|
//! | `keypoints`   | (N, 2)  | f32   | keypoint centres, pixel `x, y` (pixel centres at integers) |
//! | `lafs`        | (N,2,3) | f32   | local affine frames `[A | c]` in pixels (kornia)     |
//! | `responses`   | (N,)    | f32   | detector responses (as the detector reports them)   |
//! | `descriptors` | (N, D)  | f32   | local descriptors                                   |
//! | `image_size`  | (2,)    | int   | `[W, H]` in pixels                                  |
//!
//! Readers accept any float dtype for the float tensors and any integer dtype for `image_size`;
//! writers use f32 and int64.

use std::collections::HashMap;

use crate::core::error::{Error, Result};
use crate::core::tensor::Tensor;
use crate::features::laf::Laf;
use crate::io::safetensors::{read_safetensors, write_safetensors, OwnedTensor};

/// The largest response or descriptor value accepted. OpenCV's SIFT descriptors are at most 512
/// before normalisation, learned ones are unit vectors and responses are below 1; values far
/// beyond these overflow the matcher's f32 dot products into NaN.
pub const MAX_FEATURE_VALUE: f32 = 1e4;

/// One image's local features (see the module docs for the file layout).
#[derive(Debug, Clone, PartialEq)]
pub struct Features {
    /// `(x, y)` pixel coordinates, one per keypoint.
    pub keypoints: Vec<[f32; 2]>,
    /// One LAF per keypoint.
    pub lafs: Vec<Laf<f32>>,
    /// One response per keypoint.
    pub responses: Vec<f32>,
    /// Row-major `(N, D)` descriptors.
    pub descriptors: Vec<f32>,
    /// Descriptor width `D`.
    pub descriptor_dim: usize,
    /// `[W, H]` in pixels.
    pub image_size: [u32; 2],
}

impl Features {
    /// Number of keypoints `N`.
    pub fn len(&self) -> usize {
        self.keypoints.len()
    }

    /// True when there are no keypoints.
    pub fn is_empty(&self) -> bool {
        self.keypoints.is_empty()
    }

    /// Descriptor of keypoint `i`.
    pub fn descriptor(&self, i: usize) -> &[f32] {
        &self.descriptors[i * self.descriptor_dim..(i + 1) * self.descriptor_dim]
    }

    /// Checks that all per-keypoint arrays agree in length, values are finite and the image size
    /// is usable (OpenGlue divides by `W − 1` and `H − 1`); keypoints and LAF centres lie within
    /// the image extended by its own size on every side (`x ∈ [−W, 2W]`, `y ∈ [−H, 2H]`), LAF shape
    /// entries within 4 × the longer side, responses and descriptor values within
    /// ±[`MAX_FEATURE_VALUE`].
    pub fn validate(&self, source: &str) -> Result<()> {
        let n = self.keypoints.len();
        let what = |m: String| Error::invalid(format!("features '{source}'"), m);
        if self.lafs.len() != n || self.responses.len() != n {
            return Err(what(format!(
                "keypoints has {n} rows but lafs has {} and responses {}",
                self.lafs.len(),
                self.responses.len()
            )));
        }
        if self.descriptors.len() != n * self.descriptor_dim {
            return Err(what(format!(
                "descriptors hold {} values, expected {n} × {}",
                self.descriptors.len(),
                self.descriptor_dim
            )));
        }
        if self.image_size[0] < 2 || self.image_size[1] < 2 {
            return Err(what(format!("image_size is {:?}, expected [W, H] with W ≥ 2 and H ≥ 2", self.image_size)));
        }
        let first_bad = |name: &str, vals: &mut dyn Iterator<Item = f32>| -> Result<()> {
            if let Some((i, v)) = vals.enumerate().find(|(_, v)| !v.is_finite()) {
                return Err(what(format!("{name} value #{i} is {v}, expected a finite number")));
            }
            Ok(())
        };
        first_bad("keypoints", &mut self.keypoints.iter().flatten().copied())?;
        first_bad("lafs", &mut self.lafs.iter().flatten().flatten().copied())?;
        first_bad("responses", &mut self.responses.iter().copied())?;
        first_bad("descriptors", &mut self.descriptors.iter().copied())?;
        let (w, h) = (self.image_size[0] as f32, self.image_size[1] as f32);
        let inside = |x: f32, y: f32| (-w..=2.0 * w).contains(&x) && (-h..=2.0 * h).contains(&y);
        let extent = 4.0 * w.max(h);
        for (i, (&[x, y], laf)) in self.keypoints.iter().zip(&self.lafs).enumerate() {
            if !inside(x, y) || !inside(laf[0][2], laf[1][2]) {
                return Err(what(format!(
                    "keypoint {i} is at ({x}, {y}) with LAF centre ({}, {}), far outside the {}×{} image; expected \
                     x in [−W, 2W] and y in [−H, 2H]",
                    laf[0][2], laf[1][2], self.image_size[0], self.image_size[1]
                )));
            }
            if let Some(a) = [laf[0][0], laf[0][1], laf[1][0], laf[1][1]].into_iter().find(|a| a.abs() > extent) {
                return Err(what(format!(
                    "LAF {i} has the shape entry {a}, larger than 4 × the image's longer side ({extent})"
                )));
            }
        }
        for (name, values, per) in
            [("responses", &self.responses, 1), ("descriptors", &self.descriptors, self.descriptor_dim.max(1))]
        {
            if let Some((i, v)) = values.iter().enumerate().find(|(_, v)| v.abs() > MAX_FEATURE_VALUE) {
                return Err(what(format!(
                    "{name} value #{i} (keypoint {}) is {v}; expected a magnitude of at most {MAX_FEATURE_VALUE:e}",
                    i / per
                )));
            }
        }
        Ok(())
    }

    /// Parses and validates a features file held in memory.
    pub fn from_safetensors(bytes: &[u8], source: &str) -> Result<Features> {
        let c = read_safetensors(bytes, source)?;
        let get = |key: &str| -> Result<&Tensor> {
            c.tensors.get(key).ok_or_else(|| Error::MissingTensor { source: source.into(), key: key.into() })
        };
        let shape_err = |key: &str, expected: &str, t: &Tensor| Error::Shape {
            source: source.into(),
            key: key.into(),
            expected: expected.into(),
            found: t.shape.clone(),
        };
        let kp = get("keypoints")?;
        if kp.shape.len() != 2 || kp.shape[1] != 2 {
            return Err(shape_err("keypoints", "(N, 2)", kp));
        }
        let n = kp.shape[0];
        let lafs = get("lafs")?;
        if lafs.shape != [n, 2, 3] {
            return Err(shape_err("lafs", &format!("({n}, 2, 3)"), lafs));
        }
        let resp = get("responses")?;
        if resp.shape != [n] {
            return Err(shape_err("responses", &format!("({n},)"), resp));
        }
        let desc = get("descriptors")?;
        if desc.shape.len() != 2 || desc.shape[0] != n {
            return Err(shape_err("descriptors", &format!("({n}, D)"), desc));
        }
        let size = get("image_size")?;
        if size.shape != [2] {
            return Err(shape_err("image_size", "(2,) = [W, H]", size));
        }
        let to_u32 = |v: f64| -> Result<u32> {
            if v.fract() != 0.0 || !(0.0..=u32::MAX as f64).contains(&v) {
                return Err(Error::invalid(
                    format!("features '{source}'"),
                    format!("image_size value {v} is not a non-negative integer"),
                ));
            }
            Ok(v as u32)
        };
        let f = Features {
            keypoints: kp.data.chunks_exact(2).map(|c| [c[0] as f32, c[1] as f32]).collect(),
            lafs: lafs
                .data
                .chunks_exact(6)
                .map(|c| [[c[0] as f32, c[1] as f32, c[2] as f32], [c[3] as f32, c[4] as f32, c[5] as f32]])
                .collect(),
            responses: resp.data.iter().map(|&v| v as f32).collect(),
            descriptors: desc.data.iter().map(|&v| v as f32).collect(),
            descriptor_dim: desc.shape[1],
            image_size: [to_u32(size.data[0])?, to_u32(size.data[1])?],
        };
        f.validate(source)?;
        Ok(f)
    }

    /// Serialises to the features file format (f32 tensors, int64 image size).
    pub fn to_safetensors(&self, metadata: Option<HashMap<String, String>>) -> Result<Vec<u8>> {
        let n = self.len();
        write_safetensors(
            vec![
                ("keypoints".into(), OwnedTensor::f32(vec![n, 2], self.keypoints.iter().flatten().copied())),
                ("lafs".into(), OwnedTensor::f32(vec![n, 2, 3], self.lafs.iter().flatten().flatten().copied())),
                ("responses".into(), OwnedTensor::f32(vec![n], self.responses.iter().copied())),
                (
                    "descriptors".into(),
                    OwnedTensor::f32(vec![n, self.descriptor_dim], self.descriptors.iter().copied()),
                ),
                ("image_size".into(), OwnedTensor::i64(vec![2], self.image_size.iter().map(|&v| v as i64))),
            ],
            metadata,
        )
    }
}
