#!/usr/bin/env python3
"""Time of SuperPoint extraction in Rust (`features::superpoint::superpoint`) vs OpenGlue's PyTorch
`SuperPointNet` on a 960x720 photograph, both on 2 threads, measured side by side in one run.

The photo is scikit-image's `coffee` resized to 960x720 (INTER_AREA) and converted to grey by cv2 (as
bench_sift.py). Both run the MagicLeap network with the weights of fixtures/superpoint/superpoint_v1.pth
and OpenGlue's settings (2048 keypoints, NMS 9, border 4, threshold 0.005): PyTorch as
extract_features.py feeds it (grey / 255 as a float32 (1, 1, H, W) tensor, torch.set_num_threads(2),
inference mode, the whole forward incl. NMS, top-k and descriptor sampling); Rust through the ignored
test `superpoint_time_960x720` of tests/features_superpoint.rs with RAYON_NUM_THREADS=2 (the whole
`superpoint()` call: network, NMS, top-k, descriptors; not the PNG decoding). Each side reports the
median of 5 runs after a warm-up; the two are measured alternately, twice, and the load average is
printed, since a busy machine slows PyTorch's OpenMP threads far more than rayon's.

Usage: $REFENV/bin/python scripts/bench_superpoint.py --openglue-src $OPENGLUE_SRC
"""
import argparse
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2
import skimage.data
import torch

ROOT = Path(__file__).resolve().parent.parent


def median(f, n=5):
    f()
    ts = []
    for _ in range(n):
        t = time.perf_counter()
        f()
        ts.append(time.perf_counter() - t)
    return sorted(ts)[n // 2]


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--openglue-src", default=os.environ.get("OPENGLUE_SRC"),
                    help="extracted OpenGlue checkout (default: $OPENGLUE_SRC)")
    args = ap.parse_args()
    if not args.openglue_src:
        sys.exit("pass --openglue-src DIR or set OPENGLUE_SRC (an extracted OpenGlue checkout)")
    sys.path.insert(0, str(Path(args.openglue_src).resolve()))
    from models.features.superpoint.model import SuperPointNet

    threads = 2
    tmp = Path(tempfile.mkdtemp())
    img = cv2.cvtColor(cv2.resize(skimage.data.coffee(), (960, 720), interpolation=cv2.INTER_AREA), cv2.COLOR_RGB2GRAY)
    png = tmp / "coffee960.png"
    cv2.imwrite(str(png), img)
    torch.set_num_threads(threads)
    weights = ROOT / "fixtures" / "superpoint" / "superpoint_v1.pth"
    net = SuperPointNet(max_keypoints=2048, nms_kernel=9, remove_borders_size=4, keypoint_threshold=0.005,
                        weights=str(weights)).eval()
    x = (torch.FloatTensor(img) / 255.).unsqueeze(0).unsqueeze(0)

    def torch_run():
        with torch.inference_mode():
            return net(x)

    n_torch = torch_run()[1].shape[1]
    env = dict(os.environ, RAYON_NUM_THREADS=str(threads), SUPERPOINT_BENCH_IMAGE=str(png))
    cmd = ["cargo", "test", "--release", "--locked", "--test", "features_superpoint", "--", "--ignored",
           "--nocapture", "superpoint_time"]
    subprocess.run(cmd[:6] + ["--no-run"], cwd=ROOT, check=True, capture_output=True)

    def rust_run():
        out = subprocess.run(cmd, cwd=ROOT, env=env, check=True, capture_output=True, text=True).stdout
        m = re.search(r"(\d+) keypoints, median ([0-9.]+) s", out)
        return int(m.group(1)), float(m.group(2))

    rows = []
    for _ in range(2):
        load = open("/proc/loadavg").read().split()[0] if os.path.exists("/proc/loadavg") else "?"
        t_torch = median(torch_run)
        n_rust, t_rust = rust_run()
        rows.append((t_torch, t_rust))
        print(f"load {load}: PyTorch {t_torch:.3f} s ({n_torch} keypoints), Rust {t_rust:.3f} s "
              f"({n_rust} keypoints), Rust / PyTorch = {t_rust / t_torch:.2f}")
    best = min(r[1] / r[0] for r in rows)
    print(f"960x720, {threads} threads: Rust / PyTorch = {best:.2f} (best of {len(rows)} rounds)")


if __name__ == "__main__":
    sys.exit(main())
