#!/usr/bin/env python3
"""Extraction time of the learned flavours against their PyTorch references, side by side.

    cargo build --release
    $REFENV/bin/python scripts/bench_extractors.py --openglue-src DIR [--threads 2] [--runs 5]

DIR is an extracted ucuapps/OpenGlue checkout (its `models/` package is imported). The photo is
scikit-image's `coffee` resized to 960x720 (INTER_AREA) and converted to grey by cv2, as
scripts/bench_sift.py does. Both sides use the random weights of the golden fixtures
(fixtures/superpoint/*.pth*, fixtures/affnet_hardnet/weights/), loaded the way each project loads
the published files: OpenGlue's `SuperPointNet(weights=...)` / `SuperPointNetBn(weights=...)`, and
for `DoGOpenCVAffNetHardNet` kornia's own loading from torch hub's checkpoints folder (a temporary
hub folder holding the fixture weights; the machine has no network).

Timed, median of `--runs` interleaved runs after a warm-up, at `--threads` threads
(torch.set_num_threads, cv2.setNumThreads, RAYON_NUM_THREADS), 2048 keypoints:
- the reference: the module's forward on the (1, 1, H, W) tensor grey / 255, in torch.no_grad(),
  as OpenGlue's extract_features.py runs it (the weights loaded once, outside the timing);
- openglue-rs: the whole `openglue extract` process (PNG decoding, loading the weights, extraction,
  writing the features file).
"""
from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import skimage.data
import torch

ROOT = Path(__file__).resolve().parent.parent
BIN = ROOT / "target" / "release" / "openglue"
SP_WEIGHTS = {"SuperPointNet": ROOT / "fixtures/superpoint/superpoint_v1.pth",
              "SuperPointNetBn": ROOT / "fixtures/superpoint/superpoint_bn.pth.tar"}
AFF_WEIGHTS = ROOT / "fixtures/affnet_hardnet/weights"


def median_interleaved(fs, n):
    for f in fs:
        f()
    ts = [[] for _ in fs]
    for _ in range(n):
        for f, t in zip(fs, ts):
            t0 = time.perf_counter()
            f()
            t.append(time.perf_counter() - t0)
    return [sorted(t)[n // 2] for t in ts]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--openglue-src", required=True, type=Path)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--runs", type=int, default=5)
    args = ap.parse_args()
    sys.path.insert(0, str(args.openglue_src))

    # kornia looks for its downloads in torch hub's checkpoints folder first: a temporary hub
    # folder holding the fixture weights under the published names answers every download.
    hub = Path(tempfile.mkdtemp()) / "hub"
    (hub / "checkpoints").mkdir(parents=True)
    for f in AFF_WEIGHTS.iterdir():
        shutil.copy(f, hub / "checkpoints" / f.name)
    torch.hub.set_dir(str(hub))
    from models.features.opencv.dog_affnet_harnet import DoGOpenCVAffNetHardNet
    from models.features.superpoint import SuperPointNet, SuperPointNetBn

    torch.set_num_threads(args.threads)
    cv2.setNumThreads(args.threads)
    env = dict(os.environ, RAYON_NUM_THREADS=str(args.threads))
    tmp = Path(tempfile.mkdtemp())
    grey = cv2.cvtColor(cv2.resize(skimage.data.coffee(), (960, 720), interpolation=cv2.INTER_AREA),
                        cv2.COLOR_RGB2GRAY)
    png = tmp / "coffee960.png"
    cv2.imwrite(str(png), grey)
    tensor = (torch.FloatTensor(grey) / 255.).unsqueeze(0).unsqueeze(0)

    def rust(flavour, weights):
        cmd = [str(BIN), "extract", str(png), "--features", flavour, "--feature-weights", str(weights),
               "--max-keypoints", "2048", "-o", str(tmp / "f.safetensors")]
        return lambda: subprocess.run(cmd, env=env, check=True, stdout=subprocess.DEVNULL)

    cases = [
        ("dog-affnet-hardnet", DoGOpenCVAffNetHardNet(max_keypoints=2048, nms_diameter=9.0).eval(), AFF_WEIGHTS),
    ]
    for name, cls in (("SuperPointNet", SuperPointNet), ("SuperPointNetBn", SuperPointNetBn)):
        model = cls(max_keypoints=2048, descriptor_dim=256, nms_kernel=9, remove_borders_size=4,
                    keypoint_threshold=0.005, weights=str(SP_WEIGHTS[name])).eval()
        cases.append((f"superpoint ({name})", model, SP_WEIGHTS[name]))

    print(f"960x720 photo, {args.threads} thread(s), torch {torch.__version__}, cv2 {cv2.__version__}, "
          f"median of {args.runs} interleaved runs")
    for label, model, weights in cases:
        flavour = label.split(" ")[0]

        def reference(model=model):
            with torch.no_grad():
                model(tensor)

        t_ref, t_rs = median_interleaved([reference, rust(flavour, weights)], args.runs)
        print(f"{label}: PyTorch reference {t_ref:.3f} s, openglue extract (whole process) {t_rs:.3f} s "
              f"= {t_rs / t_ref:.2f}x the reference")


if __name__ == "__main__":
    main()
