#!/usr/bin/env python3
"""Extraction time of `openglue extract --features sift-opencv|sift-kornia` vs cv2 on a 960x720 photograph.

The photo is scikit-image's `coffee` resized to 960x720 (INTER_AREA) and converted to grey by cv2.
cv2 runs OpenGlue's OPENCV_SIFT: SIFT_create(contrastThreshold=-10000, edgeThreshold=-10000)
.detectAndCompute, then (timed separately) OpenGlue's KDTree NMS (diameter 9), top-2048 and
RootSIFT. The Rust time is the whole `openglue extract` process (PNG decoding, extraction, writing
the features file). Median of 7 interleaved runs after a warm-up, for 1 and 2 threads
(cv2.setNumThreads / RAYON_NUM_THREADS); the ratios are to cv2's detectAndCompute + OpenGlue's post-processing.

Usage: cargo build --release && $REFENV/bin/python scripts/bench_sift.py
"""
import os
import subprocess
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import skimage.data
from scipy.spatial import KDTree

ROOT = Path(__file__).resolve().parent.parent
BIN = ROOT / "target" / "release" / "openglue"


def nms(pts, resp, radius):
    tree = KDTree(pts)
    removed, keep = set(), []
    for i in np.argsort(-resp, kind="stable"):
        if i in removed:
            continue
        keep.append(i)
        removed.update(tree.query_ball_point(pts[i], r=radius))
    return np.array(keep)


def median(f, n=7):
    f()
    ts = []
    for _ in range(n):
        t = time.perf_counter()
        f()
        ts.append(time.perf_counter() - t)
    return sorted(ts)[n // 2]


def median_interleaved(fs, n=7):
    """Median wall time of each function, the functions run in turn n times after a warm-up."""
    for f in fs:
        f()
    ts = [[] for _ in fs]
    for _ in range(n):
        for f, t in zip(fs, ts):
            t0 = time.perf_counter()
            f()
            t.append(time.perf_counter() - t0)
    return [sorted(t)[n // 2] for t in ts]


def main():
    tmp = Path(tempfile.mkdtemp())
    img = cv2.cvtColor(cv2.resize(skimage.data.coffee(), (960, 720), interpolation=cv2.INTER_AREA), cv2.COLOR_RGB2GRAY)
    png = tmp / "coffee960.png"
    cv2.imwrite(str(png), img)
    sift = cv2.SIFT_create(contrastThreshold=-10000, edgeThreshold=-10000)
    kps, desc = sift.detectAndCompute(img, None)
    pts = np.array([k.pt for k in kps], np.float32)
    resp = np.array([k.response for k in kps], np.float32)

    def post():
        keep = nms(pts, resp, 4.5)[:2048]
        d = desc[keep].astype(np.float32)
        d /= np.abs(d).sum(1, keepdims=True)
        np.sqrt(d)

    print(f"image 960x720, cv2 {cv2.__version__}: {len(kps)} raw keypoints")
    t_post = median(post, 3)
    for threads in (1, 2):
        cv2.setNumThreads(threads)
        env = dict(os.environ, RAYON_NUM_THREADS=str(threads))

        def rust(flavour):
            cmd = [str(BIN), "extract", str(png), "--features", flavour, "-o", str(tmp / "f.safetensors")]
            return lambda: subprocess.run(cmd, env=env, check=True)

        # Interleaved so that load changes on a shared machine hit all three alike.
        t_cv, t_rs, t_rk = median_interleaved(
            [lambda: sift.detectAndCompute(img, None), rust("sift-opencv"), rust("sift-kornia")])
        cv_total = t_cv + t_post
        print(f"{threads} thread(s): cv2 detectAndCompute {t_cv:.3f} s (+ OpenGlue NMS/top-k/RootSIFT in Python "
              f"{t_post:.3f} s = {cv_total:.3f} s); openglue extract (whole process): sift-opencv {t_rs:.3f} s "
              f"({t_rs / cv_total:.2f}x cv2), sift-kornia {t_rk:.3f} s ({t_rk / cv_total:.2f}x cv2)")

if __name__ == "__main__":
    main()
