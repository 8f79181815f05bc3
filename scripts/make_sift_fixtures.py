#!/usr/bin/env python3
"""Golden fixtures for the `sift-opencv` flavour (tests/features_sift_opencv.rs).

For each real photograph from scikit-image's data set (converted to 8-bit grey with OpenCV's
RGB2GRAY) this writes fixtures/sift/<name>.png and fixtures/sift/<name>_opencv.safetensors with
what OpenGlue's OPENCV_SIFT computes before descriptor normalisation:
cv2.SIFT_create(contrastThreshold=-10000, edgeThreshold=-10000).detectAndCompute, greedy radius NMS
(diameter 9, OpenGlue's nms_keypoints with a *stable* sort so ties break by OpenCV's order), then
the top 2048 by response (stable). Tensors: pt (N,2) f32, size (N,) f32, angle (N,) f32 (degrees),
response (N,) f32, descriptors (N,128) u8 (raw OpenCV values; RootSIFT is applied by the test),
counts (2,) i64 = [cv2's keypoints before NMS, after NMS].

Usage: $REFENV/bin/python scripts/make_sift_fixtures.py   (byte-identical on rerun)
"""
from pathlib import Path

import cv2
import numpy as np
from safetensors.numpy import save_file
from scipy.spatial import KDTree
import skimage.data

OUT = Path(__file__).resolve().parent.parent / "fixtures" / "sift"


def nms_keypoints(kpts, responses, radius):
    kd_tree = KDTree(kpts)
    sorted_idx = np.argsort(-responses, kind="stable")
    keep, removed = [], set()
    for idx in sorted_idx:
        if idx in removed:
            continue
        keep.append(idx)
        removed.update(kd_tree.query_ball_point(kpts[idx], r=radius))
    mask = np.zeros((kpts.shape[0],), dtype=bool)
    mask[keep] = True
    return mask


def images():
    yield "camera", skimage.data.camera()  # 512x512 grey
    coffee = skimage.data.coffee()  # 400x600 RGB
    yield "coffee", cv2.cvtColor(coffee, cv2.COLOR_RGB2GRAY)


def colour_fixtures():
    """RGB (8-bit) and RGB (16-bit) crops with what cv2.cvtColor(cv2.imread(p), BGR2GRAY) gives."""
    rgb = skimage.data.coffee()[100:250, 200:400]  # 150x200 RGB
    cv2.imwrite(str(OUT / "coffee_rgb8.png"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    rng = np.random.default_rng(0)
    rgb16 = rgb.astype(np.uint16) * 257 + rng.integers(0, 256, rgb.shape, dtype=np.uint16) - 128
    rgb16 = np.clip(rgb16.astype(np.int64), 0, 65535).astype(np.uint16)
    cv2.imwrite(str(OUT / "coffee_rgb16.png"), cv2.cvtColor(rgb16, cv2.COLOR_RGB2BGR))
    for name in ["coffee_rgb8", "coffee_rgb16"]:
        gray = cv2.cvtColor(cv2.imread(str(OUT / f"{name}.png")), cv2.COLOR_BGR2GRAY)
        cv2.imwrite(str(OUT / f"{name}_cv2gray.png"), gray)


def main():
    OUT.mkdir(parents=True, exist_ok=True)
    colour_fixtures()
    for name, gray in images():
        assert gray.dtype == np.uint8 and gray.ndim == 2
        cv2.imwrite(str(OUT / f"{name}.png"), gray)
        back = cv2.imread(str(OUT / f"{name}.png"), cv2.IMREAD_GRAYSCALE)
        assert (back == gray).all()
        sift = cv2.SIFT_create(contrastThreshold=-10000, edgeThreshold=-10000)
        kps, desc = sift.detectAndCompute(gray, None)
        pt = np.array([k.pt for k in kps], dtype=np.float32)
        resp = np.array([k.response for k in kps], dtype=np.float32)
        mask = nms_keypoints(pt, resp, 4.5)
        idx = np.nonzero(mask)[0]
        order = idx[np.argsort(-resp[idx], kind="stable")][:2048]
        sel = [kps[i] for i in order]
        tensors = {
            "pt": pt[order],
            "size": np.array([k.size for k in sel], dtype=np.float32),
            "angle": np.array([k.angle for k in sel], dtype=np.float32),
            "response": resp[order],
            "descriptors": np.round(desc[order]).astype(np.uint8),
        }
        # counts = [cv2's raw keypoints, after NMS] (a tensor: metadata key order is not stable).
        tensors["counts"] = np.array([len(kps), int(mask.sum())], dtype=np.int64)
        save_file(tensors, str(OUT / f"{name}_opencv.safetensors"), metadata={"opencv": cv2.__version__})
        print(name, gray.shape, "raw", len(kps), "after nms", int(mask.sum()), "kept", len(order))


if __name__ == "__main__":
    main()
