#!/usr/bin/env python3
"""Extraction time of `openglue extract --features sift-kornia` vs kornia 0.9.2 on a 960x720 photograph.

The photo is scikit-image's `coffee` resized to 960x720 (INTER_AREA) and converted to grey by cv2 (as
bench_sift.py). kornia runs OpenGlue's SIFT (models/features/sift.py as make_sift_kornia_fixtures.py
builds it: ScaleSpaceDetector(2048, ...), run_nms, LAFDescriptor(SIFTDescriptor(41))) on the
grey / 255 tensor, torch.set_num_threads(2), under no_grad. The Rust time is the whole `openglue
extract` process (PNG decoding, extraction, writing the features file) with RAYON_NUM_THREADS=2.
Median of 5 runs after a warm-up, both in the same run of this script.

Usage: cargo build --release && $REFENV/bin/python scripts/bench_sift_kornia.py
"""
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2
import skimage.data
import torch

ROOT = Path(__file__).resolve().parent.parent
BIN = ROOT / "target" / "release" / "openglue"
sys.path.insert(0, str(ROOT / "scripts"))
import make_sift_kornia_fixtures as ref  # noqa: E402


def median(f, n=5):
    f()
    ts = []
    for _ in range(n):
        t = time.perf_counter()
        f()
        ts.append(time.perf_counter() - t)
    return sorted(ts)[n // 2]


def main():
    threads = 2
    tmp = Path(tempfile.mkdtemp())
    img = cv2.cvtColor(cv2.resize(skimage.data.coffee(), (960, 720), interpolation=cv2.INTER_AREA), cv2.COLOR_RGB2GRAY)
    png = tmp / "coffee960.png"
    cv2.imwrite(str(png), img)
    torch.set_num_threads(threads)
    Features = ref.upstream_features_class()
    detector, descriptor = ref.build()
    x = torch.FloatTensor(img / 255.0)[None, None]

    def kornia_run():
        with torch.no_grad():
            return ref.openglue_sift(x, detector, descriptor, Features)

    n = kornia_run()[0].shape[1]
    t_k = median(kornia_run)
    env = dict(os.environ, RAYON_NUM_THREADS=str(threads))
    out = tmp / "f.safetensors"
    cmd = [str(BIN), "extract", str(png), "--features", "sift-kornia", "-o", str(out)]
    t_rs = median(lambda: subprocess.run(cmd, env=env, check=True))
    print(f"image 960x720, kornia {ref.kornia.__version__}, torch {torch.__version__}, {threads} threads: "
          f"{n} keypoints after OpenGlue's NMS")
    print(f"kornia (OpenGlue SIFT) {t_k:.3f} s; openglue extract --features sift-kornia (whole process) "
          f"{t_rs:.3f} s; kornia / openglue = {t_k / t_rs:.2f}x")


if __name__ == "__main__":
    main()
