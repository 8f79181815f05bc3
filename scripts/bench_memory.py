#!/usr/bin/env python3
"""Peak resident memory of `openglue match` / `openglue extract` against OpenCV's SIFT on large photos.

Test photos: fixtures/match/motorcycle_{left,right}.jpg (a real stereo pair, 741x500) upscaled with
cv2 INTER_CUBIC to 4000x3000 (12 MP) and to 5000x5000 (25 MP), converted to grey, plus mild
Gaussian noise (sigma 2 grey levels, fixed seed) so the fine octaves see texture, written as PNG to
a temporary directory.

Measured per size, each in its own process, peak RSS from the kernel's accounting of that process
(`os.wait4`'s `ru_maxrss`, the same figure `/usr/bin/time -v` prints):

- `openglue match A B -o out.json` with default settings (sift-opencv, 2048 keypoints, embedded
  model, fundamental matrix), and the same with `--features sift-kornia`;
- `openglue extract A --features sift-opencv|sift-kornia -o A.safetensors` (one photo);
- OpenCV: `cv2.SIFT_create(contrastThreshold=-10000, edgeThreshold=-10000).detectAndCompute` on
  the grey photo A alone and on A then B in one Python process (OpenGlue's OPENCV_SIFT), with
  the resident size of that Python process just before the first detectAndCompute (interpreter,
  numpy, cv2 and the decoded photos) given separately.

Ratios are to OpenCV's detectAndCompute on the same photos (the whole process's peak). Threads:
RAYON_NUM_THREADS and cv2.setNumThreads both take --threads (default: all cores).

Usage: cargo build --release && $REFENV/bin/python scripts/bench_memory.py [--sizes 4000x3000,5000x5000]
       [--binary path/to/openglue] [--threads N] [--skip-kornia]
"""
import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
MB = 1e6

OPENCV_CHILD = r"""
import resource, sys
import cv2
cv2.setNumThreads(int(sys.argv[1]))
imgs = [cv2.imread(p, cv2.IMREAD_GRAYSCALE) for p in sys.argv[2:]]
before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
sift = cv2.SIFT_create(contrastThreshold=-10000, edgeThreshold=-10000)
n = [len(sift.detectAndCompute(im, None)[0]) for im in imgs]
print(before * 1024, *n)
"""


def raise_if(rc, cmd, err):
    if rc != 0:
        sys.exit(f"{' '.join(map(str, cmd))} failed with status {rc}:\n{err.decode(errors='replace')}")


def peak_rss(cmd, env):
    """Runs `cmd`; returns (peak RSS in bytes, wall seconds, stdout)."""
    t = time.perf_counter()
    with tempfile.TemporaryFile() as out, tempfile.TemporaryFile() as err:
        p = subprocess.Popen(cmd, env=env, stdout=out, stderr=err)
        _, status, usage = os.wait4(p.pid, 0)
        wall = time.perf_counter() - t
        p.returncode = os.waitstatus_to_exitcode(status)
        out.seek(0)
        err.seek(0)
        raise_if(p.returncode, cmd, err.read())
        # ru_maxrss is in KiB on Linux.
        return usage.ru_maxrss * 1024, wall, out.read().decode()


def make_pair(dir_, w, h):
    rng = np.random.default_rng(12)
    paths = []
    for name in ("motorcycle_left", "motorcycle_right"):
        img = cv2.imread(str(ROOT / "fixtures" / "match" / f"{name}.jpg"), cv2.IMREAD_GRAYSCALE)
        big = cv2.resize(img, (w, h), interpolation=cv2.INTER_CUBIC).astype(np.float32)
        big += rng.normal(0.0, 2.0, big.shape).astype(np.float32)
        p = Path(dir_) / f"{name}_{w}x{h}.png"
        cv2.imwrite(str(p), np.clip(np.rint(big), 0, 255).astype(np.uint8))
        paths.append(p)
    return paths


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", default="4000x3000,5000x5000")
    ap.add_argument("--binary", default=str(ROOT / "target" / "release" / "openglue"))
    ap.add_argument("--threads", type=int, default=os.cpu_count())
    ap.add_argument("--skip-kornia", action="store_true")
    args = ap.parse_args()
    env = dict(os.environ, RAYON_NUM_THREADS=str(args.threads))
    flavours = ["sift-opencv"] + ([] if args.skip_kornia else ["sift-kornia"])
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for size in args.sizes.split(","):
            w, h = map(int, size.split("x"))
            a, b = make_pair(tmp, w, h)
            px = w * h
            cv_one, cv_one_wall, _ = peak_rss([sys.executable, "-c", OPENCV_CHILD, str(args.threads), str(a)], env)
            cv_two, cv_wall, out2 = peak_rss([sys.executable, "-c", OPENCV_CHILD, str(args.threads), str(a), str(b)], env)
            cv_base = int(out2.split()[0])
            nkp = out2.split()[1:]
            rows.append((size, px, "cv2 detectAndCompute, photo A", cv_one, cv_one, cv_one_wall))
            rows.append((size, px, "cv2 detectAndCompute, A then B", cv_two, cv_two, cv_wall))
            print(f"{size}: cv2 keypoints {nkp}, Python process before SIFT {cv_base / MB:.0f} MB", flush=True)
            for fl in flavours:
                extra = [] if fl == "sift-opencv" else ["--features", fl]
                peak, wall, _ = peak_rss(
                    [args.binary, "extract", str(a), "--features", fl, "-o", str(Path(tmp) / "a.safetensors")], env
                )
                rows.append((size, px, f"openglue extract --features {fl}", peak, cv_one, wall))
                peak, wall, _ = peak_rss(
                    [args.binary, "match", str(a), str(b), *extra, "-o", str(Path(tmp) / "m.json")], env
                )
                rows.append((size, px, f"openglue match{' ' + ' '.join(extra) if extra else ''}", peak, cv_two, wall))
                print(f"{size}: {rows[-1][2]}: {peak / MB:.0f} MB, {wall:.1f} s", flush=True)
    print(f"\nthreads: {args.threads}; MB = 10^6 bytes; ratio = peak / cv2's peak on the same photo(s)\n")
    print("| size | command | peak RSS (MB) | bytes per input pixel | ratio to cv2 | wall (s) |")
    print("|---|---|---|---|---|---|")
    for size, px, what, peak, ref, wall in rows:
        # A pair has two photos: per-pixel figures count one photo's pixels.
        wall_s = f"{wall:.1f}" if wall else ""
        print(f"| {size} | {what} | {peak / MB:.0f} | {peak / px:.1f} | {peak / ref:.2f} | {wall_s} |")


if __name__ == "__main__":
    main()
