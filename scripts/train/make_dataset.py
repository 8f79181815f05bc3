"""Build the homography self-supervision training set: synthetic pairs from the training photos, with features
extracted by this project's own Rust binary (``openglue extract --features sift-opencv``), so training sees
exactly the features inference sees.

    python scripts/train/make_dataset.py --binary target/release/openglue --out $WORK/train --pairs 4000 \
        --photos base
    python scripts/train/make_dataset.py --binary target/release/openglue --out $WORK/train --pairs 7000

(the second adds shards 40-69 drawn from the extended photo set; together they are the shipped model's data).

Writes ``shard_XXXXX.npz`` files of ``--shard-size`` pairs each (atomically: temp file, then rename), skips
shards that already exist, so an interrupted run resumes where it stopped. Each shard holds, per side s in {0,1}:
``kpts{s}`` (P, K, 2) pixel x, y; ``lafs{s}`` (P, K, 2, 3); ``resp{s}`` (P, K); ``desc{s}`` (P, K, 128) float16
(RootSIFT values in [0, 1]; float16 keeps 3 significant digits), ``count{s}`` (P,) valid rows (padded with
zeros after), plus ``H`` (P, 3, 3) mapping A pixels to B pixels, ``size`` (W, H) and ``photo`` (P,) indices
into ``photos`` (names).
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile

import cv2
import numpy as np
from safetensors.numpy import load_file

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import photos  # noqa: E402
from homography_pairs import PairSpec, make_pair  # noqa: E402


def extract(binary: str, image_path: str, out_path: str, max_keypoints: int, nms: float):
    subprocess.run([binary, "extract", image_path, "--features", "sift-opencv", "--max-keypoints", str(max_keypoints),
                    "--nms-diameter", str(nms), "--output", out_path], check=True, stdout=subprocess.DEVNULL)
    return load_file(out_path)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--binary", default="target/release/openglue")
    ap.add_argument("--out", required=True)
    ap.add_argument("--pairs", type=int, default=4000)
    ap.add_argument("--shard-size", type=int, default=100)
    ap.add_argument("--max-keypoints", type=int, default=512)
    ap.add_argument("--nms-diameter", type=float, default=9.0)
    ap.add_argument("--width", type=int, default=512)
    ap.add_argument("--height", type=int, default=384)
    ap.add_argument("--seed", type=int, default=20261213)
    ap.add_argument("--first-shard", type=int, default=0,
                    help="build shards from this one on (the ones before may be links to another set's shards)")
    ap.add_argument("--photos", choices=photos.PHOTO_SETS, default="extended",
                    help="training photo set (photos.py); the shipped model's shards 0-39 used 'base', 40+ 'extended'")
    ap.add_argument("--new-photos-only", action="store_true",
                    help="draw only from the photos that --photos adds to the set before it (to give a newly added "
                         "set as many pairs per photo as the older ones have)")
    ap.add_argument("--shrink-prob", type=float, default=0.0,
                    help="probability that a pair's photo is first shrunk (photos.shrink_to) to a long side drawn "
                         "uniformly from --shrink-long-side, so that the pair is an upsampled crop; drawn from its own "
                         "generator (seed, i, 1), so a pair keeps its photo, homographies and photometric change")
    ap.add_argument("--shrink-long-side", type=int, nargs=2, default=(320, 512), metavar=("LO", "HI"))
    args = ap.parse_args()
    if not 0.0 <= args.shrink_prob <= 1.0:
        raise SystemExit(f"--shrink-prob {args.shrink_prob}: expected a probability in [0, 1]")
    lo_side, hi_side = args.shrink_long_side
    if not 16 <= lo_side <= hi_side:
        raise SystemExit(f"--shrink-long-side {lo_side} {hi_side}: expected 16 <= LO <= HI")

    os.makedirs(args.out, exist_ok=True)
    names = photos.training_names(args.photos)
    if args.new_photos_only:
        if args.photos == photos.PHOTO_SETS[0]:
            raise SystemExit(f"--new-photos-only: {args.photos!r} is the first set, it adds to none")
        older = set(photos.training_names(photos.PHOTO_SETS[photos.PHOTO_SETS.index(args.photos) - 1]))
        names = [n for n in names if n not in older]
    rgb = {n: photos.load_rgb(n) for n in names}
    spec = PairSpec(size=(args.width, args.height))
    k = args.max_keypoints
    for shard in range(args.first_shard, (args.pairs + args.shard_size - 1) // args.shard_size):
        path = os.path.join(args.out, f"shard_{shard:05d}.npz")
        if os.path.exists(path):
            continue
        lo, hi = shard * args.shard_size, min(args.pairs, (shard + 1) * args.shard_size)
        p = hi - lo
        arrays = {f"{key}{s}": np.zeros(shape, dtype) for s in (0, 1) for key, shape, dtype in (
            ("kpts", (p, k, 2), np.float32), ("lafs", (p, k, 2, 3), np.float32), ("resp", (p, k), np.float32),
            ("desc", (p, k, 128), np.float16), ("count", (p,), np.int32))}
        arrays["H"] = np.zeros((p, 3, 3), np.float64)
        arrays["photo"] = np.zeros((p,), np.int32)
        with tempfile.TemporaryDirectory() as tmp:
            for j, i in enumerate(range(lo, hi)):
                rng = np.random.default_rng([args.seed, i])
                which = int(rng.integers(len(names)))
                photo = rgb[names[which]]
                if args.shrink_prob > 0:
                    shrink_rng = np.random.default_rng([args.seed, i, 1])
                    if shrink_rng.random() < args.shrink_prob:
                        photo = photos.shrink_to(photo, int(shrink_rng.integers(lo_side, hi_side + 1)))
                img_a, img_b, h_ab = make_pair(photo, rng, spec)
                arrays["H"][j] = h_ab
                arrays["photo"][j] = which
                for s, img in enumerate((img_a, img_b)):
                    ip, fp = os.path.join(tmp, f"{s}.png"), os.path.join(tmp, f"{s}.safetensors")
                    cv2.imwrite(ip, cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
                    f = extract(args.binary, ip, fp, k, args.nms_diameter)
                    n = len(f["keypoints"])
                    arrays[f"count{s}"][j] = n
                    arrays[f"kpts{s}"][j, :n] = f["keypoints"]
                    arrays[f"lafs{s}"][j, :n] = f["lafs"]
                    arrays[f"resp{s}"][j, :n] = f["responses"]
                    arrays[f"desc{s}"][j, :n] = f["descriptors"].astype(np.float16)
        tmp_path = path + ".tmp.npz"
        np.savez(tmp_path, size=np.array(spec.size), photos=np.array(names), **arrays)
        os.replace(tmp_path, path)
        print(f"{path}: pairs {lo}..{hi}, keypoints per image min {min(arrays['count0'].min(), arrays['count1'].min())}",
              flush=True)


if __name__ == "__main__":
    main()
