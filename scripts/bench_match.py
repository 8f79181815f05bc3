#!/usr/bin/env python3
"""Whole-pipeline speed: `openglue match` vs the Python OpenGlue stack, on the same 960x720 pair.

Input: fixtures/match/motorcycle_{left,right}.jpg (Middlebury 2014 via scikit-image) resized to
960x720 with cv2 (INTER_LINEAR) and written as PNG; intrinsics scaled from skimage's calibration.

- Rust: the whole `openglue match L R --max-keypoints 2048 --k0 … --k1 …` process (embedded default
  model, PNG decoding, two sift-opencv extractions, matcher, MAGSAC++ essential matrix, JSON
  writing), RAYON_NUM_THREADS=2. Wall time of the process, median of N runs after a warm-up.
- Python (OpenGlue's stack, 2 threads: torch.set_num_threads(2), cv2.setNumThreads(2)): cv2.imread
  + cvtColor, cv2 SIFT_create(contrastThreshold=-10000, edgeThreshold=-10000).detectAndCompute
  twice, OpenGlue's KDTree radius NMS (diameter 9), top-2048 by response, RootSIFT, LAFs
  (6·size, −deg2rad(angle)), the PyTorch reference matcher (scripts/openglue_reference.py) with
  fixtures/models/default.safetensors, and cv2.findEssentialMat(USAC_MAGSAC) on K-normalised
  matches (threshold 1 px / mean focal, as OpenGlue's evaluation) + cv2.recoverPose. Timed in
  process, after imports and model loading (which the Rust time includes), median of N runs.

Usage: cargo build --release && $REFENV/bin/python scripts/bench_match.py [--runs 5]
       [--baseline-binary OLD/openglue]   (another build, its runs interleaved with this one's: before/after)
"""
import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import torch
from safetensors.numpy import load_file
from safetensors import safe_open
from scipy.spatial import KDTree

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "scripts"))
from openglue_reference import OpenGlueReference  # noqa: E402

BIN = ROOT / "target" / "release" / "openglue"
MODEL = ROOT / "fixtures" / "models" / "default.safetensors"
W, H = 960, 720
# skimage stereo_motorcycle calibration (741x500 images), scaled to 960x720.
SX, SY = W / 741, H / 500
F, CX0, CX1, CY = 994.978, 311.193, 311.193 + 31.086, 254.877
K0 = np.array([[F * SX, 0, CX0 * SX], [0, F * SY, CY * SY], [0, 0, 1]])
K1 = np.array([[F * SX, 0, CX1 * SX], [0, F * SY, CY * SY], [0, 0, 1]])


def nms(pts, resp, radius):
    tree = KDTree(pts)
    removed, keep = set(), []
    for i in np.argsort(-resp, kind="stable"):
        if i in removed:
            continue
        keep.append(i)
        removed.update(tree.query_ball_point(pts[i], r=radius))
    return np.array(keep, dtype=np.int64)


def load_model():
    with safe_open(str(MODEL), "np") as f:
        cfg = json.loads(f.metadata()["openglue_config"])
    model = OpenGlueReference.from_config({
        "descriptor_dim": cfg["descriptor_dim"], "heads": cfg["num_heads"], "num_stages": cfg["num_stages"],
        "attention": cfg["attention"], "use_offset": cfg["use_offset"], "residual": cfg["residual"],
        "side_info_method": cfg["side_info"], "log_response": cfg["log_response"],
        "encoder_hidden": cfg["encoder_hidden"], "sinkhorn_iters": cfg["sinkhorn_iters"],
        "sinkhorn_reg": cfg["sinkhorn_reg"]})
    sd = {k: torch.from_numpy(v.astype(np.float32)) for k, v in load_file(str(MODEL)).items()}
    model.load_state_dict(sd, strict=False)
    return model.eval(), cfg["match_threshold"]


def python_pipeline(model, threshold, paths, stages):
    t = time.perf_counter()
    sift = cv2.SIFT_create(contrastThreshold=-10000, edgeThreshold=-10000)
    feats = []
    for p in paths:
        t0 = time.perf_counter()
        img = cv2.cvtColor(cv2.imread(str(p)), cv2.COLOR_BGR2GRAY)
        stages["decode"] += time.perf_counter() - t0
        t0 = time.perf_counter()
        kps, desc = sift.detectAndCompute(img, None)
        pts = np.array([k.pt for k in kps], np.float32)
        resp = np.array([k.response for k in kps], np.float32)
        keep = nms(pts, resp, 4.5)[:2048]
        d = desc[keep].astype(np.float32)
        d = np.sqrt(d / np.maximum(np.abs(d).sum(1, keepdims=True), 1e-12))
        size = np.array([kps[i].size for i in keep], np.float32) * 6.0
        ang = -np.deg2rad(np.array([kps[i].angle for i in keep], np.float32))
        c, s = np.cos(ang), np.sin(ang)
        lafs = np.stack([np.stack([size * c, size * s, pts[keep, 0]], -1),
                         np.stack([-size * s, size * c, pts[keep, 1]], -1)], 1)
        feats.append({"lafs": torch.from_numpy(lafs), "responses": torch.from_numpy(resp[keep]),
                      "descriptors": torch.from_numpy(d), "image_size": [img.shape[1], img.shape[0]]})
        stages["extract"] += time.perf_counter() - t0
    t0 = time.perf_counter()
    with torch.no_grad():
        out = model.match(feats[0], feats[1], threshold)
    m0 = out["matches0"].numpy()
    stages["match"] += time.perf_counter() - t0
    t0 = time.perf_counter()
    i0 = np.nonzero(m0 >= 0)[0]
    i1 = m0[i0]
    p0 = feats[0]["lafs"][i0, :, 2].numpy().astype(np.float64)
    p1 = feats[1]["lafs"][i1, :, 2].numpy().astype(np.float64)
    found = False
    if len(i0) >= 5:
        n0 = (p0 - K0[[0, 1], [2, 2]]) / K0[[0, 1], [0, 1]]
        n1 = (p1 - K1[[0, 1], [2, 2]]) / K1[[0, 1], [0, 1]]
        thr = 1.0 / np.mean([K0[0, 0], K0[1, 1], K1[0, 0], K1[1, 1]])
        E, mask = cv2.findEssentialMat(n0, n1, np.eye(3), method=cv2.USAC_MAGSAC, prob=0.99999, threshold=thr)
        if E is not None and E.shape == (3, 3):
            cv2.recoverPose(E, n0, n1, np.eye(3), mask=mask)
            found = True
    stages["geometry"] += time.perf_counter() - t0
    stages["total"] += time.perf_counter() - t
    return len(i0), found


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--baseline-binary", default=None,
                    help="another openglue build, timed in the same loop (runs interleaved) for a before/after ratio")
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp())
    paths = []
    for side in ("left", "right"):
        img = cv2.imread(str(ROOT / "fixtures" / "match" / f"motorcycle_{side}.jpg"))
        p = tmp / f"{side}.png"
        cv2.imwrite(str(p), cv2.resize(img, (W, H), interpolation=cv2.INTER_LINEAR))
        paths.append(p)

    # Rust, whole process.
    k = lambda K: f"{K[0, 0]},{K[1, 1]},{K[0, 2]},{K[1, 2]}"  # noqa: E731
    cmd = [str(BIN), "match", str(paths[0]), str(paths[1]), "--max-keypoints", "2048", "--k0", k(K0), "--k1", k(K1),
           "--output", str(tmp / "m.json")]
    env = dict(os.environ, RAYON_NUM_THREADS="2")
    subprocess.run(cmd, env=env, check=True)
    base_cmd = [args.baseline_binary] + cmd[1:] if args.baseline_binary else None
    if base_cmd:
        subprocess.run(base_cmd, env=env, check=True)
    walls, secs, base_walls, base_secs = [], [], [], []
    for _ in range(args.runs):
        t = time.perf_counter()
        subprocess.run(cmd, env=env, check=True)
        walls.append(time.perf_counter() - t)
        secs.append(json.loads((tmp / "m.json").read_text()))
        if base_cmd:
            t = time.perf_counter()
            subprocess.run(base_cmd, env=env, check=True)
            base_walls.append(time.perf_counter() - t)
            base_secs.append(json.loads((tmp / "m.json").read_text()))
    # The two extractions one after the other (openglue extract processes, 2 threads each).
    seq = []
    for _ in range(args.runs):
        t = time.perf_counter()
        for p in paths:
            subprocess.run([str(BIN), "extract", str(p), "--features", "sift-opencv", "-o", str(tmp / "f.safetensors")],
                           env=env, check=True)
        seq.append(time.perf_counter() - t)
    seq_extract = sorted(seq)[len(seq) // 2]
    order = np.argsort(walls)
    med = order[len(order) // 2]
    rs_wall, rs = walls[med], secs[med]

    # Python, 2 threads (as specified) and 1 thread (torch's spinning threads lose much time on a
    # loaded machine; the faster of the two gives the conservative ratio).
    model, threshold = load_model()
    keys = ("decode", "extract", "match", "geometry", "total")
    pys = {}
    for threads in (2, 1):
        torch.set_num_threads(threads)
        cv2.setNumThreads(threads)
        python_pipeline(model, threshold, paths, {k: 0.0 for k in keys})
        runs = []
        for _ in range(args.runs):
            st = {k: 0.0 for k in keys}
            nm, found = python_pipeline(model, threshold, paths, st)
            runs.append(st)
        pys[threads] = sorted(runs, key=lambda s: s["total"])[len(runs) // 2]
    py, py1 = pys[2], pys[1]

    s = rs["seconds"]
    print(f"960x720 pair, 2048 keypoints, 2 threads, median of {args.runs} "
          f"(torch {torch.__version__}, cv2 {cv2.__version__})")
    print(f"{'stage':<22}{'openglue-rs':>12}{'python':>12}{'python 1 thr':>14}")
    print(f"{'decode (both)':<22}{s['decode']:>12.3f}{py['decode']:>12.3f}{py1['decode']:>14.3f}")
    print(f"{'extract (both)':<22}{s['extract_wall']:>12.3f}{py['extract']:>12.3f}{py1['extract']:>14.3f}"
          f"   (rs: wall of the two running in parallel; each alone: {s['extract0']:.3f} + {s['extract1']:.3f})")
    print(f"{'match':<22}{s['match']:>12.3f}{py['match']:>12.3f}{py1['match']:>14.3f}")
    print(f"{'geometry':<22}{s['geometry']:>12.3f}{py['geometry']:>12.3f}{py1['geometry']:>14.3f}")
    print(f"{'total':<22}{s['total']:>12.3f}{py['total']:>12.3f}{py1['total']:>14.3f}   (rs: in process)")
    print(f"{'process wall':<22}{rs_wall:>12.3f}{'':>12}   (rs: incl. start-up and model load)")
    print(f"matches: rs {rs['num_matches']} ({rs['num_inliers']} inliers, found {rs['found']}), python {nm} "
          f"(found {found})")
    print(f"rs extraction one image after the other (two `openglue extract` processes): {seq_extract:.3f} s "
          f"vs {s['extract_wall']:.3f} s for both in parallel inside `openglue match`")
    print(f"speed-up (python total / rs process wall): {py['total'] / rs_wall:.2f}x at 2 threads, "
          f"{min(py['total'], py1['total']) / rs_wall:.2f}x against the faster python setting")
    if base_cmd:
        bw = sorted(base_walls)[len(base_walls) // 2]
        bm = sorted(b["seconds"]["match"] for b in base_secs)[len(base_secs) // 2]
        rm = sorted(x["seconds"]["match"] for x in secs)[len(secs) // 2]
        print(f"baseline {args.baseline_binary} (runs interleaved with the above): process wall {bw:.3f} s, "
              f"match stage {bm:.3f} s; this build / baseline: wall {rs_wall / bw:.3f}, match {rm / bm:.3f}; "
              f"matches {base_secs[0]['num_matches']} vs {rs['num_matches']}")


if __name__ == "__main__":
    main()
