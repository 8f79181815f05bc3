#!/usr/bin/env python3
"""Relative-pose benchmark: openglue-rs `openglue estimate essential` (MAGSAC++) against
cv2.findEssentialMat(USAC_MAGSAC) + cv2.recoverPose and poselib.estimate_relative_pose on
synthetic scenes generated here (seeded).

Scenes: 640×480 images, focal length 300–1500 px, random rotation (≤ 15°) and translation
(baseline/depth 0.02–0.3 by default, `--baseline`), 3D points in a box or near-planar (depth jitter 1%), 300 matches,
noise 0.3–1.5 px, outliers 10–70% (uniform in image 1). Pose error as OpenGlue/SuperGlue:
max(rotation error, translation angle error taken as min(a, 180° − a)), degrees; failures = ∞.
Reports median error, AUC@5/10/20° and the mean wall time per estimate. openglue-rs is run twice
on the same scenes with the same seeds (so with identical poses): "openglue-rs batch" is one process
for all scenes (`openglue estimate --batch`) and its time is the estimator call alone, measured in
the process (`estimate_ms`, no parsing or I/O), like the Python timings of cv2/PoseLib (which exclude
the interpreter's start but include the Python↔C++ conversion); "openglue-rs process" spawns the
binary per scene and its time is the binary's wall time (process start, CSV/JSON I/O included).

Usage: $REFENV/bin/python scripts/bench_geometry.py [--scenes 100] [--seed 0 | --seeds 0-7]
       [--baseline LO,HI] [--bin target/release/openglue] [--rust-only] [--no-process] [--reps N]
       (--reps N: every method runs N times, interleaved, and each scene's time is its fastest run —
       less sensitive to a shared machine; the errors are those of the first run)
       (--seed draws other scenes: check settings tuned on seed 0 on another seed; --seeds runs
       several seeds, prints each seed's table and then the pooled one, split into general and
       near-planar scenes)
       (build first: cargo build --release)
"""
import argparse
import json
import os
import subprocess
import tempfile
import time

import cv2
import numpy as np
import poselib


def rot(rng, max_deg):
    w = rng.normal(size=3)
    w = w / np.linalg.norm(w) * np.deg2rad(rng.uniform(0, max_deg))
    R, _ = cv2.Rodrigues(w)
    return R


def make_scene(rng, planar, baseline=(0.02, 0.3)):
    f = rng.uniform(300, 1500)
    K = np.array([[f, 0, 320], [0, f, 240], [0, 0, 1.0]])
    R = rot(rng, 15)
    n, noise, outl = 300, rng.uniform(0.3, 1.5), rng.uniform(0.1, 0.7)
    depth = rng.uniform(4, 8)
    t = rng.normal(size=3)
    t = t / np.linalg.norm(t) * depth * rng.uniform(*baseline)
    pts = []
    attempts = 0
    while len(pts) < n:
        attempts += 1
        if attempts > 1_000_000:
            # The drawn pose leaves (nearly) all of the plane out of view in image 1: draw another
            # scene (the other seeds' scenes, which never get here, stay as they were).
            return make_scene(rng, planar, baseline)
        u, v = rng.uniform(0, 640), rng.uniform(0, 480)
        z = depth * (1 + (rng.uniform(-0.01, 0.01) if planar else rng.uniform(-0.5, 1.0)))
        X = np.array([(u - 320) / f * z, (v - 240) / f * z, z])
        Y = R @ X + t
        if Y[2] <= 0.1:
            continue
        y = K @ Y
        y = y[:2] / y[2]
        if not (0 <= y[0] < 640 and 0 <= y[1] < 480):
            continue
        pts.append([u, v, y[0], y[1]])
    pts = np.array(pts)
    pts += rng.normal(0, noise, size=pts.shape)
    out = rng.uniform(size=n) < outl
    pts[out, 2] = rng.uniform(0, 640, out.sum())
    pts[out, 3] = rng.uniform(0, 480, out.sum())
    return K, R, t, pts


def pose_error(R, t, Re, te):
    if Re is None:
        return np.inf
    c = np.clip((np.trace(R.T @ Re) - 1) / 2, -1, 1)
    er = abs(np.rad2deg(np.arccos(c)))
    ct = np.clip(np.dot(t, te) / (np.linalg.norm(t) * np.linalg.norm(te) + 1e-300), -1, 1)
    a = abs(np.rad2deg(np.arccos(ct)))
    return max(er, min(a, 180 - a))


def pose_auc(errors, thresholds):
    errors = np.sort(np.asarray(errors))
    recall = (np.arange(len(errors)) + 1) / len(errors)
    errors = np.r_[0.0, errors]
    recall = np.r_[0.0, recall]
    out = []
    for th in thresholds:
        i = np.searchsorted(errors, th)
        r = np.r_[recall[:i], recall[i - 1]]
        e = np.r_[errors[:i], th]
        out.append(float(np.trapezoid(r, x=e) / th))
    return out


def run_rust(binary, K, pts, thr, tmp, seed):
    csv = os.path.join(tmp, "c.csv")
    js = os.path.join(tmp, "e.json")
    np.savetxt(csv, pts, delimiter=",", fmt="%.17g")
    k = ",".join(repr(float(v)) for v in (K[0, 0], K[1, 1], K[0, 2], K[1, 2]))
    t0 = time.perf_counter()
    p = subprocess.run([binary, "estimate", "essential", "--input", csv, "--k0", k, "--k1", k,
                        "--threshold", str(thr), "--seed", str(seed), "--output", js], capture_output=True)
    dt = time.perf_counter() - t0
    if p.returncode != 0:
        return None, None, dt
    j = json.load(open(js))
    if not j["found"]:
        return None, None, dt
    return np.array(j["R"]), np.array(j["t"]), dt


def run_rust_batch(binary, scenes, thr, tmp):
    src = os.path.join(tmp, "batch.jsonl")
    dst = os.path.join(tmp, "batch_out.jsonl")
    with open(src, "w") as f:
        for s, (K, _, _, pts) in enumerate(scenes):
            k = [float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])]
            f.write(json.dumps({"x0": pts[:, :2].tolist(), "x1": pts[:, 2:].tolist(), "k0": k, "k1": k,
                                "seed": s}) + "\n")
    subprocess.run([binary, "estimate", "essential", "--batch", src, "--threshold", str(thr), "--output", dst],
                   check=True)
    out = []
    for line in open(dst):
        j = json.loads(line)
        if j["found"]:
            out.append((np.array(j["R"]), np.array(j["t"]), j["estimate_ms"] / 1000))
        else:
            out.append((None, None, j["estimate_ms"] / 1000))
    return out


def run_cv2(K, pts, thr):
    t0 = time.perf_counter()
    E, mask = cv2.findEssentialMat(pts[:, :2], pts[:, 2:], K, method=cv2.USAC_MAGSAC, prob=0.999, threshold=thr)
    Re = te = None
    if E is not None and E.shape == (3, 3):
        _, Re, te, _ = cv2.recoverPose(E, pts[:, :2], pts[:, 2:], K, mask=mask)
        te = te[:, 0]
    return Re, te, time.perf_counter() - t0


def run_poselib(K, pts, thr):
    cam = {"model": "PINHOLE", "width": 640, "height": 480, "params": [K[0, 0], K[1, 1], K[0, 2], K[1, 2]]}
    t0 = time.perf_counter()
    pose, info = poselib.estimate_relative_pose(pts[:, :2], pts[:, 2:], cam, cam, {"max_epipolar_error": thr}, {})
    dt = time.perf_counter() - t0
    return pose.R, pose.t, dt


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenes", type=int, default=100)
    ap.add_argument("--bin", default="target/release/openglue")
    ap.add_argument("--threshold", type=float, default=2.0, help="pixels, for all three")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--seeds", help="several seeds, e.g. 0-7 or 0,3,5: per-seed and pooled tables")
    ap.add_argument("--baseline", default="0.02,0.3",
                    help="baseline/depth range LO,HI (default 0.02,0.3; e.g. 0.005,0.03 for small-baseline pairs, "
                         "whose points nearly fit the infinite homography)")
    ap.add_argument("--rust-only", action="store_true", help="skip cv2 and PoseLib")
    ap.add_argument("--reps", type=int, default=1,
                    help="run every method this many times; times are per-scene minima (errors: first run)")
    ap.add_argument("--no-process", action="store_true", help="skip the process-per-scene run of openglue-rs")
    a = ap.parse_args()
    if a.seeds:
        seeds = [int(v) for v in a.seeds.split(",")] if "-" not in a.seeds else list(
            range(int(a.seeds.split("-")[0]), int(a.seeds.split("-")[1]) + 1))
    else:
        seeds = [a.seed]
    pooled, planar = None, []
    for seed in seeds:
        res = run_seed(a, seed)
        print(f"seed {seed}: {a.scenes} scenes (every 4th near-planar), threshold {a.threshold} px")
        print_table(res)
        planar += [s % 4 == 3 for s in range(a.scenes)]
        if pooled is None:
            pooled = {m: ([], []) for m in res}
        for m, (errs, times) in res.items():
            pooled[m][0].extend(errs)
            pooled[m][1].extend(times)
    if len(seeds) > 1:
        planar = np.array(planar)
        for title, mask in [("all", np.ones(len(planar), bool)), ("general", ~planar), ("near-planar", planar)]:
            print(f"pooled over seeds {seeds}: {title} ({mask.sum()} scenes)")
            print_table({m: (list(np.array(e)[mask]), list(np.array(t)[mask])) for m, (e, t) in pooled.items()})


def print_table(res):
    print(f"{'method':20s} {'median err °':>12s} {'AUC@5':>7s} {'AUC@10':>7s} {'AUC@20':>7s} {'ms/estimate':>12s}")
    for name, (errs, times) in res.items():
        auc = pose_auc(errs, [5, 10, 20])
        print(f"{name:20s} {np.median(errs):12.3f} {auc[0]:7.3f} {auc[1]:7.3f} {auc[2]:7.3f} {1000*np.mean(times):12.2f}")


def run_seed(a, seed):
    rng = np.random.default_rng(seed)
    baseline = tuple(float(v) for v in a.baseline.split(","))
    scenes = [make_scene(rng, planar=(s % 4 == 3), baseline=baseline) for s in range(a.scenes)]
    methods = ["openglue-rs batch"] + ([] if a.no_process else ["openglue-rs process"])
    methods += [] if a.rust_only else ["cv2 USAC_MAGSAC", "poselib"]
    # Errors from the first repetition; times: per scene the minimum over the repetitions (the
    # machine is shared, and the minimum is the least disturbed run of each method).
    errs = {m: [] for m in methods}
    times = {m: np.full(len(scenes), np.inf) for m in methods}
    with tempfile.TemporaryDirectory() as tmp:
        for rep in range(a.reps):
            for s, ((K, R, t, _), (Re, te, dt)) in enumerate(zip(scenes, run_rust_batch(a.bin, scenes, a.threshold, tmp))):
                if rep == 0:
                    errs["openglue-rs batch"].append(pose_error(R, t, Re, te))
                times["openglue-rs batch"][s] = min(times["openglue-rs batch"][s], dt)
            for s, (K, R, t, pts) in enumerate(scenes):
                runs = {"openglue-rs process": lambda: run_rust(a.bin, K, pts, a.threshold, tmp, s),
                        "cv2 USAC_MAGSAC": lambda: run_cv2(K, pts, a.threshold),
                        "poselib": lambda: run_poselib(K, pts, a.threshold)}
                for name in methods[1:]:
                    Re, te, dt = runs[name]()
                    if rep == 0:
                        errs[name].append(pose_error(R, t, Re, te))
                    times[name][s] = min(times[name][s], dt)
    return {m: (errs[m], list(times[m])) for m in methods}


if __name__ == "__main__":
    main()
