//! The SuperPoint network: weights, variant recognition and the dense forward pass.
//!
//! # Architecture (OpenGlue's `SuperPointNet` / `SuperPointNetBn`)
//! Every convolution is 3×3 with stride 1 and padding 1 unless marked 1×1; `BN` is present in the
//! batch-norm variant only (eval mode, ε = 1e-5); `pool` is `MaxPool2d(2, 2)` (floors odd sizes).
//!
//! | stage | layers | maps |
//! |---|---|---|
//! | 1 | conv1a 1→64, BN, ReLU; conv1b 64→64, BN, ReLU; pool | `H × W` → `⌊H/2⌋ × ⌊W/2⌋` |
//! | 2 | conv2a 64→64, BN, ReLU; conv2b 64→64, BN, ReLU; pool | → `⌊H/4⌋ × ⌊W/4⌋` |
//! | 3 | conv3a 64→128, BN, ReLU; conv3b 128→128, BN, ReLU; pool | → `Hc × Wc = ⌊H/8⌋ × ⌊W/8⌋` |
//! | 4 | conv4a 128→128, BN, ReLU; conv4b 128→128, BN, ReLU | `Hc × Wc` |
//! | detector | convPa 128→256, BN, ReLU; convPb 1×1 256→65, BN | 65 logits per cell |
//! | descriptor | convDa 128→256, BN, ReLU; convDb 1×1 256→D, BN | `D` values per cell |
//!
//! The dense outputs ([`SuperPoint::forward`]):
//! - scores: `softmax` over the 65 logits of each cell, the last ("dustbin") dropped, and the 64
//!   others laid out as the cell's 8×8 pixels, channel `c` at row `c / 8`, column `c mod 8`
//!   (OpenGlue's `permute(0, 2, 3, 1).reshape(b, h, w, 8, 8).permute(0, 1, 3, 2, 4)`): an
//!   `8·Hc × 8·Wc` map, so up to 7 rows and columns of an image whose sides are not multiples of
//!   8 have no score;
//! - descriptors: each cell's `D` values divided by their L2 norm (a zero vector gives NaN, as
//!   PyTorch's `desc.div(norm)` does).
//!
//! The input is the 8-bit grey image divided by 255 in f32 (`torch.FloatTensor(image) / 255.`).
//!
//! # Weight files
//! [`SuperPoint::from_checkpoint`] reads a `torch.save` file (through
//! [`read_torch_checkpoint`]) and recognises the variant from its tensor names:
//! - MagicLeap's `superpoint_v1.pth`: a plain state dict, `conv1a.weight`, …, `convDb.bias`, no
//!   batch norm;
//! - pytorch-superpoint's `.pth.tar` checkpoints: the state dict (`model_state_dict`) under that
//!   project's module names (`inc.conv.conv.0.weight`, `down1.mpconv.1.conv.4.running_var`, …),
//!   renamed to OpenGlue's as `SuperPointNetBn.rename_weights_keys` does (the same sixteen
//!   substring replacements in the same order);
//! - a state dict already under OpenGlue's batch-norm names (`bn1a.running_mean`, …).
//!
//! Loading is strict, as OpenGlue's `load_state_dict(strict=True)`: a missing or unexpected
//! tensor, a wrong shape or a non-finite value is an error naming the tensor (by its name in the
//! file) and the file. `num_batches_tracked` may be present or absent (PyTorch fills it in). The
//! descriptor width `D` is read from `convDb.weight` (`(D, 256, 1, 1)`).

use std::collections::BTreeSet;

use crate::cnn::conv::ConvShape;
use crate::cnn::{BatchNorm2d, Conv2d, Maps};
use crate::core::error::{quoted_name, Error, Result};
use crate::core::image::GrayImage;
use crate::core::parallel::{for_each_unit, SharedMut};
use crate::core::real::Real;
use crate::core::tensor::StateDict;
use crate::io::torch::read_torch_checkpoint;

use super::conv::{first_stage, PackedConv, Padded};

/// Which network a weights file holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum SuperPointVariant {
    /// MagicLeap's SuperPoint (OpenGlue's `SuperPointNet`): no batch normalisation.
    MagicLeap,
    /// pytorch-superpoint's network (OpenGlue's `SuperPointNetBn`): batch normalisation after
    /// every convolution.
    BatchNorm,
}

/// OpenGlue's `SuperPointNetBn.rename_weights_keys`: pytorch-superpoint's module names → OpenGlue's,
/// applied as substring replacements in this order.
pub const PYTORCH_SUPERPOINT_RENAMES: [(&str, &str); 16] = [
    ("inc.conv.conv.0", "conv1a"),
    ("inc.conv.conv.1", "bn1a"),
    ("inc.conv.conv.3", "conv1b"),
    ("inc.conv.conv.4", "bn1b"),
    ("down1.mpconv.1.conv.0", "conv2a"),
    ("down1.mpconv.1.conv.1", "bn2a"),
    ("down1.mpconv.1.conv.3", "conv2b"),
    ("down1.mpconv.1.conv.4", "bn2b"),
    ("down2.mpconv.1.conv.0", "conv3a"),
    ("down2.mpconv.1.conv.1", "bn3a"),
    ("down2.mpconv.1.conv.3", "conv3b"),
    ("down2.mpconv.1.conv.4", "bn3b"),
    ("down3.mpconv.1.conv.0", "conv4a"),
    ("down3.mpconv.1.conv.1", "bn4a"),
    ("down3.mpconv.1.conv.3", "conv4b"),
    ("down3.mpconv.1.conv.4", "bn4b"),
];

/// The encoder's convolutions: name, input and output channels.
const ENCODER: [(&str, usize, usize); 8] = [
    ("1a", 1, 64),
    ("1b", 64, 64),
    ("2a", 64, 64),
    ("2b", 64, 64),
    ("3a", 64, 128),
    ("3b", 128, 128),
    ("4a", 128, 128),
    ("4b", 128, 128),
];

/// Channels of the heads' hidden layer (convPa and convDa outputs, convPb and convDb inputs).
const HIDDEN: usize = 256;
/// Detector logits per cell: 64 pixels and the dustbin.
const CELL_LOGITS: usize = 65;
/// Cell side in pixels.
pub const CELL: usize = 8;

/// A loaded SuperPoint network (see the module docs), generic over the scalar type (`f32` as
/// PyTorch computes, `f64` for auditing).
#[derive(Debug, Clone)]
pub struct SuperPoint<T = f32> {
    variant: SuperPointVariant,
    descriptor_dim: usize,
    /// conv1a … conv4b, each with its batch norm and ReLU.
    encoder: Vec<PackedConv<T>>,
    /// convPa and convDa stacked (256 + 256 outputs), with batch norm and ReLU.
    heads: PackedConv<T>,
    /// convPb (+ bnPb): 65 logits.
    detector: PackedConv<T>,
    /// convDb (+ bnDb): `D` values.
    descriptor: PackedConv<T>,
}

/// The dense outputs of [`SuperPoint::forward`] for an `H × W` image, `Hc = ⌊H/8⌋`, `Wc = ⌊W/8⌋`.
#[derive(Debug, Clone, PartialEq)]
pub struct DenseOutput<T> {
    /// `(1, 1, 8·Hc, 8·Wc)`: the keypoint probability of every pixel (before NMS).
    pub scores: Maps<T>,
    /// `(1, D, Hc, Wc)`: the L2-normalised coarse descriptors.
    pub descriptors: Maps<T>,
}

impl<T: Real> SuperPoint<T> {
    /// Reads a `torch.save` file's bytes (`source` names it in errors) and loads the network it
    /// holds, recognising the variant from the tensor names (see the module docs).
    pub fn from_checkpoint(bytes: &[u8], source: &str) -> Result<SuperPoint<T>> {
        SuperPoint::from_state_dict(&read_torch_checkpoint(bytes, source)?)
    }

    /// Loads the network from a state dict under MagicLeap's, pytorch-superpoint's or OpenGlue's
    /// batch-norm names (see the module docs).
    pub fn from_state_dict(sd: &StateDict) -> Result<SuperPoint<T>> {
        let mut names = FileNames::default();
        let sd = if sd.contains("inc.conv.conv.0.weight") {
            let mut out = StateDict::new(sd.source.clone());
            for (k, v) in &sd.tensors {
                let name = openglue_name(k);
                if let Some(other) = names.original.insert(name.clone(), k.clone()) {
                    return Err(Error::format(
                        &sd.source,
                        format!(
                            "tensors {} and {} are both OpenGlue's {} after renaming",
                            quoted_name(&other),
                            quoted_name(k),
                            quoted_name(&name)
                        ),
                    ));
                }
                out.tensors.insert(name, v.clone());
            }
            names.renamed = true;
            out
        } else if sd.contains("conv1a.weight") {
            sd.clone()
        } else {
            let first: Vec<String> = sd.tensors.keys().take(3).map(|k| quoted_name(k)).collect();
            return Err(Error::format(
                &sd.source,
                format!(
                    "not a SuperPoint state dict: neither 'conv1a.weight' (MagicLeap, OpenGlue) nor \
                     'inc.conv.conv.0.weight' (pytorch-superpoint) is present ({} tensors{}{})",
                    sd.tensors.len(),
                    if first.is_empty() { "" } else { ", first: " },
                    first.join(", ")
                ),
            ));
        };
        let variant = if names.renamed || sd.tensors.keys().any(|k| k.starts_with("bn")) {
            SuperPointVariant::BatchNorm
        } else {
            SuperPointVariant::MagicLeap
        };
        load(&sd, variant, &names).map_err(|e| names.in_errors(e))
    }

    /// The variant the weights were recognised as.
    pub fn variant(&self) -> SuperPointVariant {
        self.variant
    }

    /// Descriptor width `D` (convDb's output channels).
    pub fn descriptor_dim(&self) -> usize {
        self.descriptor_dim
    }

    /// The dense forward pass on an image of 8-bit grey levels (0..=255 as f32; see the module
    /// docs). Errors when the image is smaller than 8×8, holds non-finite values or values outside
    /// 0..=255.
    pub fn forward(&self, image: &GrayImage) -> Result<DenseOutput<T>> {
        check_image(image)?;
        let (h, w) = (image.height, image.width);
        let mut x = Padded::<T>::zeros(1, h, w);
        for y in 0..h {
            let start = x.index(0, y, 0);
            for (d, &v) in x.data[start..start + w].iter_mut().zip(image.row(y)) {
                // The f32 quotient, as PyTorch divides the float32 tensor.
                *d = T::of(f64::from(v / 255.0f32));
            }
        }
        // Stage 1 never stores its full-resolution maps; stages 2 and 3 pool as conv_b stores.
        x = first_stage(&self.encoder[0], &self.encoder[1], &x)?;
        for (i, pair) in self.encoder.chunks(2).enumerate().skip(1) {
            let mut a = Padded::zeros(pair[0].outputs, x.height, x.width);
            pair[0].forward(&x, 0, &mut a)?;
            drop(x);
            x = if i < 3 {
                pair[1].forward_pooled(&a)?
            } else {
                let mut b = Padded::zeros(pair[1].outputs, a.height, a.width);
                pair[1].forward(&a, 0, &mut b)?;
                b
            };
        }
        let (hc, wc) = (x.height, x.width);
        let mut hidden = Padded::zeros(2 * HIDDEN, hc, wc);
        self.heads.forward(&x, 0, &mut hidden)?;
        drop(x);
        let mut logits = Padded::zeros(CELL_LOGITS, hc, wc);
        self.detector.forward(&hidden, 0, &mut logits)?;
        let mut desc = Padded::zeros(self.descriptor_dim, hc, wc);
        self.descriptor.forward(&hidden, HIDDEN, &mut desc)?;
        drop(hidden);
        Ok(DenseOutput { scores: cell_softmax(&logits), descriptors: normalized(&desc) })
    }
}

/// A pytorch-superpoint tensor name under OpenGlue's names.
fn openglue_name(key: &str) -> String {
    PYTORCH_SUPERPOINT_RENAMES.iter().fold(key.to_string(), |k, (from, to)| k.replace(from, to))
}

/// How the file names the tensors, for error messages.
#[derive(Default)]
struct FileNames {
    /// Whether the file's names were renamed to OpenGlue's.
    renamed: bool,
    /// The file's name of each renamed tensor, by OpenGlue's name.
    original: std::collections::BTreeMap<String, String>,
}

impl FileNames {
    /// The file's name of the tensor OpenGlue calls `key` (for a tensor the file lacks: the name
    /// pytorch-superpoint gives it).
    fn file_key(&self, key: &str) -> String {
        if !self.renamed {
            return key.to_string();
        }
        self.original.get(key).cloned().unwrap_or_else(|| {
            PYTORCH_SUPERPOINT_RENAMES.iter().rev().fold(key.to_string(), |k, (from, to)| k.replace(to, from))
        })
    }

    /// `e` with the tensors named as the file names them.
    fn in_errors(&self, e: Error) -> Error {
        if !self.renamed {
            return e;
        }
        match e {
            Error::MissingTensor { source, key } => Error::MissingTensor { source, key: self.file_key(&key) },
            Error::Shape { source, key, expected, found } => {
                Error::Shape { source, key: self.file_key(&key), expected, found }
            }
            // The layers' loaders start their messages with "tensor '<name>'".
            Error::Format { source, message } => {
                match message.strip_prefix("tensor '").and_then(|r| r.split_once('\'')) {
                    Some((key, rest)) => {
                        Error::Format { source, message: format!("tensor '{}'{rest}", self.file_key(key)) }
                    }
                    None => Error::Format { source, message },
                }
            }
            other => other,
        }
    }
}

fn load<T: Real>(sd: &StateDict, variant: SuperPointVariant, names: &FileNames) -> Result<SuperPoint<T>> {
    let bn = variant == SuperPointVariant::BatchNorm;
    let db = sd.require("convDb.weight")?;
    let d = match db.shape.as_slice() {
        &[d, HIDDEN, 1, 1] if d > 0 => d,
        _ => {
            return Err(Error::Shape {
                source: sd.source.clone(),
                key: "convDb.weight".into(),
                expected: format!("(D, {HIDDEN}, 1, 1) with D ≥ 1"),
                found: db.shape.clone(),
            })
        }
    };
    let conv = |name: &str, inputs: usize, outputs: usize, k: usize| -> Result<Conv2d<T>> {
        Conv2d::load(sd, name, inputs, outputs, ConvShape::square(k, 1, k / 2), true)
    };
    let norm = |name: &str, channels: usize| -> Result<Option<BatchNorm2d<T>>> {
        if bn {
            BatchNorm2d::load(sd, name, channels, true).map(Some)
        } else {
            Ok(None)
        }
    };
    let mut encoder = Vec::with_capacity(ENCODER.len());
    for (name, inputs, outputs) in ENCODER {
        let c = conv(&format!("conv{name}"), inputs, outputs, 3)?;
        let n = norm(&format!("bn{name}"), outputs)?;
        encoder.push(PackedConv::new(&[(&c, n.as_ref())], true)?);
    }
    let (pa, npa) = (conv("convPa", 128, HIDDEN, 3)?, norm("bnPa", HIDDEN)?);
    let (pb, npb) = (conv("convPb", HIDDEN, CELL_LOGITS, 1)?, norm("bnPb", CELL_LOGITS)?);
    let (da, nda) = (conv("convDa", 128, HIDDEN, 3)?, norm("bnDa", HIDDEN)?);
    let (db, ndb) = (conv("convDb", HIDDEN, d, 1)?, norm("bnDb", d)?);
    let expected = expected_keys(bn);
    if let Some(extra) = sd.tensors.keys().find(|k| !expected.contains(k.as_str())) {
        // Named here as the file names it (and quoted: it comes from the file), so that
        // `FileNames::in_errors` leaves it alone.
        return Err(Error::format(
            &sd.source,
            format!(
                "unexpected tensor {} for a {} SuperPoint (OpenGlue loads the weights strictly)",
                quoted_name(&names.file_key(extra)),
                if bn { "batch-norm" } else { "MagicLeap" }
            ),
        ));
    }
    for (key, t) in sd.tensors.iter().filter(|(k, _)| k.ends_with(".num_batches_tracked")) {
        if t.numel() != 1 {
            return Err(Error::Shape {
                source: sd.source.clone(),
                key: key.clone(),
                expected: "() (a counter)".into(),
                found: t.shape.clone(),
            });
        }
    }
    Ok(SuperPoint {
        variant,
        descriptor_dim: d,
        encoder,
        heads: PackedConv::new(&[(&pa, npa.as_ref()), (&da, nda.as_ref())], true)?,
        detector: PackedConv::new(&[(&pb, npb.as_ref())], false)?,
        descriptor: PackedConv::new(&[(&db, ndb.as_ref())], false)?,
    })
}

/// Every tensor name of the variant's state dict (OpenGlue's names).
fn expected_keys(bn: bool) -> BTreeSet<String> {
    let mut keys = BTreeSet::new();
    let heads = ["Pa", "Pb", "Da", "Db"];
    let layers = ENCODER.iter().map(|e| e.0).chain(heads);
    for name in layers {
        keys.insert(format!("conv{name}.weight"));
        keys.insert(format!("conv{name}.bias"));
        if bn {
            for t in ["weight", "bias", "running_mean", "running_var", "num_batches_tracked"] {
                keys.insert(format!("bn{name}.{t}"));
            }
        }
    }
    keys
}

/// Checks the input image: well formed, at least 8×8, values finite and within 0..=255.
fn check_image(image: &GrayImage) -> Result<()> {
    image.validate("SuperPoint input image")?;
    if image.width < CELL || image.height < CELL {
        return Err(Error::invalid(
            "SuperPoint input image",
            format!("{}×{} pixels, expected at least 8×8 (the network works on 8×8 cells)", image.width, image.height),
        ));
    }
    if let Some(i) = image.pixels.iter().position(|&v| !(0.0..=255.0).contains(&v)) {
        return Err(Error::invalid(
            "SuperPoint input image",
            format!("pixel #{i} is {}, expected an 8-bit grey level in 0..=255", image.pixels[i]),
        ));
    }
    Ok(())
}

/// Per cell: softmax over the 65 logits (max subtracted, exponentials summed in channel order,
/// each divided by the sum), the dustbin dropped, channel `c` to pixel `(8i + c/8, 8j + c mod 8)`.
fn cell_softmax<T: Real>(logits: &Padded<T>) -> Maps<T> {
    let (hc, wc) = (logits.height, logits.width);
    let (hs, ws) = (CELL * hc, CELL * wc);
    let mut scores = Maps::zeros(1, 1, hs, ws);
    let out = SharedMut(scores.data.as_mut_ptr());
    for_each_unit(hc, |i| {
        let mut z = [T::zero(); CELL_LOGITS];
        for j in 0..wc {
            let mut max = T::neg_infinity();
            for (c, zc) in z.iter_mut().enumerate() {
                *zc = logits.data[logits.index(c, i, j)];
                if *zc > max || zc.is_nan() {
                    max = *zc;
                }
            }
            let mut sum = T::zero();
            for zc in z.iter_mut() {
                *zc = (*zc - max).exp();
                sum += *zc;
            }
            for (c, &e) in z[..CELL * CELL].iter().enumerate() {
                let (y, x) = (CELL * i + c / CELL, CELL * j + c % CELL);
                // SAFETY: cell row i writes score rows 8i .. 8i + 8, which no other unit writes.
                unsafe { *out.at(y * ws + x) = e / sum };
            }
        }
    });
    scores
}

/// Each cell's descriptor divided by its L2 norm (squares summed in channel order), unpadded.
fn normalized<T: Real>(desc: &Padded<T>) -> Maps<T> {
    let mut maps = desc.to_maps();
    maps.l2_normalize_channels(T::zero());
    maps
}
