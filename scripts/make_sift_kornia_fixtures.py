#!/usr/bin/env python3
"""Golden fixtures for the `sift-kornia` flavour (tests/features_sift_kornia.rs).

What is reproduced: OpenGlue's models/features/sift.py `SIFT` (max_keypoints 2048, nms_diameter 9,
rootsift) on kornia 0.9.2, i.e.

    ScaleSpaceDetector(2048, mr_size=6.0, scale_pyr_module=ScalePyramid(3, 1.6, 32, double_image=True),
                       resp_module=BlobDoG(), subpix_module=ConvQuadInterp3d(10), ori_module=LAFOrienter(19),
                       minima_are_also_good=True, scale_space_response=True)
    LAFDescriptor(SIFTDescriptor(41, rootsift=True), patch_size=41, grayscale_descriptor=True)

with OpenGlue's `Features.forward` (detector, `run_nms`, descriptor). OpenGlue passes the refiner as
`nms_module=`, the keyword of older kornia; kornia 0.9.2 calls it `subpix_module`. `run_nms` is taken
from the upstream source (models/features/base.py of an extracted OpenGlue checkout, $OPENGLUE_SRC,
default: openglue-src in the temporary directory).

The input is what OpenGlue's datasets feed it: cv2.imread + COLOR_BGR2GRAY (8-bit), then / 255. in
float64, cast to float32. Images (fixtures/sift/): `camera` 512x512 and `coffee` 600x400 (already
written by make_sift_fixtures.py) and a synthetic 200x160 `synthetic_kornia.png` (Gaussian blobs of
both polarities, a checkerboard, mild noise; written here).

Per image, fixtures/sift/<name>_kornia.safetensors holds (CPU, float32, 1 thread):
- `oct{o}_level{l}_crops`, `oct{o}_dog{l}_crops`: (3, 16, 16) crops (top-left, centre, bottom-right)
  of every pyramid level and DoG level of octave o; `oct{o}_stats` (2, 11) f64: sum and sum of
  absolute values of levels 0..5 then DoG 0..4 over the whole plane; `oct{o}_shape` (2,) = (H, W);
- `det_lafs` (2048, 2, 3), `det_resp` (2048,): ScaleSpaceDetector.detect (before orientation);
  `det_angle` (2048,): the LAFOrienter angle in degrees (get_laf_orientation of the oriented LAFs);
- `lafs` (N, 2, 3), `resp` (N,), `desc` (N, 128) f16: the final output after run_nms;
- `patch19` (8, 19, 19): extract_patches_from_pyramid(img, det_lafs[:8], 19);
  `patch41` (8, 41, 41): extract_patches_from_pyramid(img, lafs[:8], 41);
- kernels: `pyr_kernels` (6, 25) (init blur then the 5 level-to-level kernels, zero-padded, with
  `pyr_kernel_sizes`), `ang_smooth` (5,), `ori_weighting` (19, 19), `sift_gk` (41, 41), `sift_pk`.

Usage: $REFENV/bin/python scripts/make_sift_kornia_fixtures.py   (byte-identical on rerun)
"""
import importlib.util
import os
import tempfile
import sys
import types
from pathlib import Path

import cv2
import numpy as np
import torch
import kornia
from kornia.feature import LAFDescriptor, LAFOrienter, ScaleSpaceDetector, SIFTDescriptor
from kornia.feature.laf import extract_patches_from_pyramid, get_laf_orientation
from kornia.feature.responses import BlobDoG
from kornia.filters import get_gaussian_discrete_kernel1d, get_gaussian_kernel2d
from kornia.geometry.subpix import ConvQuadInterp3d
from kornia.geometry.transform import ScalePyramid
from safetensors.numpy import save_file

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "fixtures" / "sift"
OPENGLUE_SRC = Path(os.environ.get("OPENGLUE_SRC", os.path.join(tempfile.gettempdir(), "openglue-src")))
MAX_KEYPOINTS = 2048
NMS_DIAMETER = 9


def upstream_features_class():
    """OpenGlue's models/features/base.py `Features` (run_nms and forward), loaded from the checkout."""
    path = OPENGLUE_SRC / "models" / "features" / "base.py"
    spec = importlib.util.spec_from_file_location("openglue_features_base", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.Features


def build(num_features=MAX_KEYPOINTS):
    detector = ScaleSpaceDetector(
        num_features,
        mr_size=6.0,
        scale_pyr_module=ScalePyramid(3, 1.6, 32, double_image=True),
        resp_module=BlobDoG(),
        subpix_module=ConvQuadInterp3d(10),
        ori_module=LAFOrienter(19),
        minima_are_also_good=True,
        scale_space_response=True,
    )
    descriptor = LAFDescriptor(SIFTDescriptor(41, rootsift=True), patch_size=41, grayscale_descriptor=True)
    return detector.eval(), descriptor.eval()


def openglue_sift(img, detector, descriptor, Features):
    """OpenGlue's Features.forward with perform_nms=True."""
    this = types.SimpleNamespace(nms_diameter=NMS_DIAMETER, max_keypoints=MAX_KEYPOINTS)
    lafs, scores = detector(img)
    lafs, scores = Features.run_nms(this, lafs, scores, img.size())
    desc = descriptor(img, lafs)
    return lafs, scores, desc


def synthetic():
    rng = np.random.default_rng(3)
    h, w = 160, 200
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    img = np.full((h, w), 120.0)
    for _ in range(40):
        cx, cy = rng.uniform(10, w - 10), rng.uniform(10, h - 10)
        s = rng.uniform(1.5, 9.0)
        a = rng.uniform(40, 110) * rng.choice([-1, 1])
        img += a * np.exp(-((xx - cx) ** 2 + (yy - cy) ** 2) / (2 * s * s))
    # a checkerboard of 8 px squares in one corner
    cb = ((xx // 8 + yy // 8) % 2 == 0) & (xx > 130) & (yy > 100)
    img[cb] += 50
    img += rng.normal(0, 2.0, img.shape)
    return np.clip(np.round(img), 0, 255).astype(np.uint8)


def load_gray(name):
    path = OUT / f"{name}.png"
    gray = cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2GRAY)
    return torch.FloatTensor(gray / 255.0)[None, None]


def crops(plane):
    h, w = plane.shape
    c = 16
    y0, x0 = (h - c) // 2, (w - c) // 2
    return np.stack([plane[:c, :c], plane[y0 : y0 + c, x0 : x0 + c], plane[h - c :, w - c :]]).astype(np.float32)


def pyramid_tensors(img, detector):
    out = {}
    sp, sigmas, _ = detector.scale_pyr(img)
    for o, octave in enumerate(sp):
        levels = octave[0, 0].double().numpy()
        dog = BlobDoG()(octave)[0, 0].double().numpy()
        stats = []
        for l in range(levels.shape[0]):
            out[f"oct{o}_level{l}_crops"] = crops(levels[l].astype(np.float32))
            stats.append((levels[l].sum(), np.abs(levels[l]).sum()))
        for l in range(dog.shape[0]):
            out[f"oct{o}_dog{l}_crops"] = crops(dog[l].astype(np.float32))
            stats.append((dog[l].sum(), np.abs(dog[l]).sum()))
        out[f"oct{o}_stats"] = np.array(stats, dtype=np.float64).T.copy()
        out[f"oct{o}_shape"] = np.array(levels.shape[1:], dtype=np.int64)
        assert np.allclose(sigmas[o][0].numpy(), 1.6 * 2 ** (np.arange(6) / 3.0))
    out["num_octaves"] = np.array([len(sp)], dtype=np.int64)
    return out


def kernel_tensors(detector, descriptor):
    sp = detector.scale_pyr
    ks = [sp._gk_init] + [getattr(sp, f"_gk_{i}") for i in range(5)]
    pad = np.zeros((6, 25), np.float32)
    for i, k in enumerate(ks):
        pad[i, : k.shape[0]] = k.numpy()
    ori = detector.ori.angle_detector
    sift = descriptor.descriptor
    return {
        "pyr_kernels": pad,
        "pyr_kernel_sizes": np.array([k.shape[0] for k in ks], dtype=np.int64),
        "ang_smooth": ori.angular_smooth.weight.detach().reshape(-1).numpy().astype(np.float32),
        "ang_smooth_api": get_gaussian_discrete_kernel1d(5, 1.6).reshape(-1).numpy().astype(np.float32),
        "ori_weighting": ori.weighting.reshape(19, 19).numpy().astype(np.float32),
        "sift_gk": sift.gk.reshape(41, 41).numpy().astype(np.float32),
        "sift_gk_api": get_gaussian_kernel2d((41, 41), (41 / 2**0.5, 41 / 2**0.5), True).reshape(41, 41).numpy(),
        "sift_pk": sift.pk.weight.detach().reshape(sift.bin_ksize, sift.bin_ksize).numpy().astype(np.float32),
    }


def main():
    torch.set_num_threads(1)
    torch.manual_seed(0)
    Features = upstream_features_class()
    cv2.imwrite(str(OUT / "synthetic_kornia.png"), synthetic())
    detector, descriptor = build()
    for name in ["camera", "coffee", "synthetic_kornia"]:
        img = load_gray(name)
        with torch.no_grad():
            t = pyramid_tensors(img, detector)
            t.update(kernel_tensors(detector, descriptor))
            det_resp, det_lafs = detector.detect(img, MAX_KEYPOINTS)
            det_oriented, _ = detector(img)
            lafs, resp, desc = openglue_sift(img, detector, descriptor, Features)
            p19 = extract_patches_from_pyramid(img, det_lafs[:, :8], 19)
            p41 = extract_patches_from_pyramid(img, lafs[:, :8], 41)
        t["det_lafs"] = det_lafs[0].numpy().astype(np.float32)
        t["det_resp"] = det_resp[0].numpy().astype(np.float32)
        t["det_angle"] = get_laf_orientation(det_oriented)[0, :, 0].numpy().astype(np.float32)
        t["lafs"] = lafs[0].numpy().astype(np.float32)
        t["resp"] = resp[0].numpy().astype(np.float32)
        t["desc"] = desc[0].numpy().astype(np.float16)
        t["patch19"] = p19[0, :, 0].numpy().astype(np.float32)
        t["patch41"] = p41[0, :, 0].numpy().astype(np.float32)
        t["image_size"] = np.array([img.shape[3], img.shape[2]], dtype=np.int64)
        save_file(t, str(OUT / f"{name}_kornia.safetensors"), metadata={"kornia": kornia.__version__})
        print(name, tuple(img.shape[2:]), "octaves", int(t["num_octaves"][0]), "filled",
              int((det_lafs[0].abs().sum((-1, -2)) > 0).sum()), "after nms", lafs.shape[1])


if __name__ == "__main__":
    sys.exit(main())
