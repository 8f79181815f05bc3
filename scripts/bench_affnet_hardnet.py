#!/usr/bin/env python3
"""Times `dog-affnet-hardnet` against OpenGlue's DoGOpenCVAffNetHardNet (PyTorch/kornia) side by side.

Both run on the same 960x720 grey image (fixtures/match/motorcycle_left.jpg resized with cv2.resize,
INTER_LINEAR, written to a temporary PNG), 2048 keypoints, the fixture weights
(fixtures/affnet_hardnet/weights, loaded by kornia from a temporary torch hub cache), with the given
number of threads (torch.set_num_threads / RAYON_NUM_THREADS), alternating runs. The Rust time is
the best of the three calls of dog_affnet_hardnet() that the ignored test `timing` of
tests/features_affnet_hardnet.rs times in one process (each followed by the stages timed alone);
the PyTorch time is one call of the module's forward, after a first run.

Usage: $REFENV/bin/python scripts/bench_affnet_hardnet.py --openglue-src DIR [--threads 2] [--runs 3]
"""
import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
import make_affnet_hardnet_fixtures as fx  # noqa: E402


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--openglue-src", default=os.environ.get("OPENGLUE_SRC"))
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--runs", type=int, default=3)
    args = ap.parse_args()
    if not args.openglue_src:
        ap.error("pass --openglue-src or set OPENGLUE_SRC")
    torch.set_num_threads(args.threads)
    cv2.setNumThreads(1)
    tmp = tempfile.mkdtemp()
    try:
        gray = fx.load_gray(fx.ROOT / "fixtures" / "match" / "motorcycle_left.jpg")
        gray = cv2.resize(gray, (960, 720), interpolation=cv2.INTER_LINEAR)
        image = os.path.join(tmp, "bench_960x720.png")
        cv2.imwrite(image, gray)
        os.makedirs(os.path.join(tmp, "hub", "checkpoints"))
        for f in fx.FILES.values():
            shutil.copy(fx.WEIGHTS / f, os.path.join(tmp, "hub", "checkpoints", f))
        torch.hub.set_dir(os.path.join(tmp, "hub"))
        DoGOpenCVAffNetHardNet, _ = fx.upstream_module(args.openglue_src)
        model = DoGOpenCVAffNetHardNet(max_keypoints=2048, nms_diameter=9.0).eval()
        img = fx.to_tensor(gray)
        env = dict(os.environ, AFFNET_HARDNET_BENCH_IMAGE=image, RAYON_NUM_THREADS=str(args.threads))
        cmd = ["cargo", "test", "--release", "--locked", "--test", "features_affnet_hardnet", "--",
               "--ignored", "--nocapture", "--exact", "timing"]
        subprocess.run(cmd[:6] + ["--no-run"], cwd=fx.ROOT, check=True, capture_output=True)
        with torch.inference_mode():
            model(img)  # warm-up
        for _ in range(args.runs):
            with torch.inference_mode():
                t0 = time.perf_counter()
                _, _, desc = model(img)
                t1 = time.perf_counter()
            print(f"PyTorch/kornia ({args.threads} threads): {t1 - t0:.3f} s, {desc.shape[1]} keypoints", flush=True)
            out = subprocess.run(cmd, cwd=fx.ROOT, env=env, check=True, capture_output=True, text=True).stdout
            lines = [line for line in out.splitlines() if "keypoints" in line]
            best = min(lines, key=lambda line: float(line.split("total ")[1].split(" s")[0]))
            print(f"Rust ({args.threads} threads, best of {len(lines)} in one process): {best}", flush=True)
    finally:
        shutil.rmtree(tmp)


if __name__ == "__main__":
    sys.exit(main())
