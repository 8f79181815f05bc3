"""Held-out matching quality of an OpenGlue model vs SMNN, the paper's SIFT baseline.

    python scripts/train/eval_quality.py --binary target/release/openglue --weights fixtures/models/default.safetensors \
        --work $WORK/og-eval --pairs-per-photo 20 --out quality.json

Held-out data (never trained on; see photos.HELD_OUT):
  * homography pairs: astronaut, coffee, chelsea, ``--pairs-per-photo`` each at 640x480, built by
    homography_pairs.make_pair with a seed disjoint from the training set's; a match is correct when the
    true homography maps its keypoint in A to within 3 px of its keypoint in B;
  * the Middlebury motorcycle stereo pair skimage ships with its disparity map: correct when the right-image
    keypoint lies within 3 px of (x_left - disparity, y_left); matches on pixels without disparity are left out
    of both counts.
Methods (all with 2048 keypoints per image):
  * ``openglue``: `openglue extract --features sift-opencv` (NMS 9, RootSIFT) + `openglue match-features`
    (mutual argmax of the log assignment, confidence > threshold; default 0.2, swept for the precision curve);
  * ``smnn_cv2``: cv2.SIFT_create(nfeatures=2048) with OpenCV's default thresholds, RootSIFT, mutual nearest
    neighbour + Lowe ratio 0.8 (the issue's "OpenCV SIFT 2048" taken literally: cv2's detection thresholds);
  * ``smnn_same``: the same mutual-NN + ratio 0.8 on exactly the features the model sees;
  * ``smnn_imc``: the same mutual-NN + ratio 0.8 on cv2 SIFT as the Image Matching Challenge runs it for the paper's
    SMNN rows (contrastThreshold = edgeThreshold = -10000, the 2048 strongest by response, RootSIFT) -- the model's
    feature recipe without its NMS. Without NMS one image point can carry several keypoints (other orientations,
    octaves), so its block also has ``distinct_correct_per_pair``: correct matches counted once per correspondence
    (a correct match whose two keypoints both lie within 1 px of those of a match counted before is not counted).
``--photos unseen`` makes the same kind of pairs from the 62 validation photos of photos.VALIDATION (never trained
on; ``--photos train`` uses training photos) for choosing snapshots and thresholds without touching the held-out set.
The JSON's ``homography`` holds the summaries over all pairs, ``per_photo`` the same for each photo's pairs; each has
``openglue_at_95``, the figure the goal is stated in: correct matches per pair at 95% precision, interpolated between
the two thresholds of the sweep that straddle it, with its threshold and its ratio to ``smnn_same``.
``--verify`` adds ``homography_verified`` (and ``stereo_motorcycle_verified``): the same counts after every method's
matches went through this project's MAGSAC++ (`openglue estimate`, a homography for the homography pairs, a
fundamental matrix for the stereo pair, inlier threshold ``--verify-px``), keeping its inliers only, as
`openglue match --geometry ...` marks them; the model's matches are verified at every threshold of the sweep.
"""
from __future__ import annotations

import argparse
import json
import os
import tempfile
import subprocess
import sys

import cv2
import numpy as np
from safetensors.numpy import load_file

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
import photos  # noqa: E402
from homography_pairs import PairSpec, make_pair, project  # noqa: E402

EVAL_SEED = 777_000_111  # training uses other seeds (make_dataset.py --seed)
THRESHOLDS = tuple(round(0.05 * i, 2) for i in range(20))  # 0.0, 0.05, ..., 0.95


def rootsift(desc: np.ndarray) -> np.ndarray:
    d = desc / np.maximum(np.abs(desc).sum(1, keepdims=True), 1e-12)
    return np.sqrt(np.maximum(d, 0))


def smnn(d0: np.ndarray, d1: np.ndarray, ratio: float = 0.8) -> np.ndarray:
    """Mutual nearest neighbours passing Lowe's ratio test in both directions -> (K, 2) indices."""
    if len(d0) < 2 or len(d1) < 2:
        return np.zeros((0, 2), np.int64)
    sim = d0 @ d1.T
    dist = np.sqrt(np.maximum(2 - 2 * sim, 0))
    nn01 = dist.argmin(1)
    nn10 = dist.argmin(0)
    s01 = np.sort(dist, 1)[:, :2]
    s10 = np.sort(dist, 0)[:2, :].T
    i = np.arange(len(d0))
    ok = (nn10[nn01] == i) & (s01[:, 0] < ratio * s01[:, 1]) & (s10[nn01, 0] < ratio * s10[nn01, 1])
    return np.stack([i[ok], nn01[ok]], 1)


def _cv2_rootsift(sift, img_rgb: np.ndarray, n=None):
    """Detect and describe with a cv2 SIFT object -> (K, 2) keypoints (x, y), (K, 128) RootSIFT; with ``n``, only the
    ``n`` strongest by response (ties in detection order)."""
    kps, desc = sift.detectAndCompute(cv2.cvtColor(img_rgb, cv2.COLOR_RGB2GRAY), None)
    if desc is None:
        return np.zeros((0, 2)), np.zeros((0, 128))
    keep = np.arange(len(kps)) if n is None else np.argsort(-np.array([k.response for k in kps]), kind="stable")[:n]
    return np.array([kps[i].pt for i in keep], np.float64), rootsift(desc[keep].astype(np.float64))


def cv2_sift(img_rgb: np.ndarray, n: int = 2048):
    """cv2 SIFT with its default thresholds, keeping its own ``n`` best (``nfeatures``), RootSIFT."""
    return _cv2_rootsift(cv2.SIFT_create(nfeatures=n), img_rgb)


def cv2_sift_imc(img_rgb: np.ndarray, n: int = 2048):
    """cv2 SIFT without contrast or edge rejection, the ``n`` strongest by response, RootSIFT: the Image Matching
    Challenge's SIFT for a keypoint budget (its ``sift-lowth`` keypoints), the features of the paper's SMNN rows. Ties
    (a point's keypoints of other orientations share its response) stay in detection order, where the benchmark's
    sort reverses them: the two can differ only in which tied keypoint the cut at ``n`` keeps."""
    return _cv2_rootsift(cv2.SIFT_create(contrastThreshold=-10000, edgeThreshold=-10000), img_rgb, n)


def distinct(k0: np.ndarray, k1: np.ndarray, m: np.ndarray, px: float = 1.0) -> int:
    """How many of the matches ``m`` (K, 2) are distinct correspondences: in order, a match is counted unless both its
    keypoints lie within ``px`` of those of a match counted before (duplicated keypoints of one image point)."""
    a, b, n = np.empty((len(m), 2)), np.empty((len(m), 2)), 0  # the keypoints of the matches counted so far
    for i, j in m:
        if np.any((np.linalg.norm(a[:n] - k0[i], axis=1) <= px) & (np.linalg.norm(b[:n] - k1[j], axis=1) <= px)):
            continue
        a[n], b[n], n = k0[i], k1[j], n + 1
    return n


class Ours:
    def __init__(self, binary, weights, work, max_keypoints, nms_diameter=9.0):
        self.binary, self.weights, self.work, self.k = binary, weights, work, max_keypoints
        self.nms = nms_diameter

    def features(self, name, img_rgb):
        ip = os.path.join(self.work, name + ".png")
        fp = os.path.join(self.work, name + ".safetensors")
        cv2.imwrite(ip, cv2.cvtColor(img_rgb, cv2.COLOR_RGB2BGR))
        subprocess.run([self.binary, "extract", ip, "--features", "sift-opencv", "--max-keypoints", str(self.k),
                        "--nms-diameter", str(self.nms), "--output", fp], check=True, stdout=subprocess.DEVNULL)
        return fp

    def match(self, f0, f1, tag):
        out = os.path.join(self.work, tag + ".json")
        subprocess.run([self.binary, "match-features", "--weights", self.weights, "--features0", f0, "--features1",
                        f1, "--match-threshold", "0", "--output", out], check=True, stdout=subprocess.DEVNULL)
        j = json.load(open(out))
        m0, sc = np.array(j["matches0"]), np.array(j["matching_scores0"])
        i = np.nonzero(m0 >= 0)[0]
        return np.stack([i, m0[i]], 1), sc[i]


def verify(binary, work, tag, k0, k1, m, px, model="homography"):
    """Geometric verification as `openglue match --geometry MODEL` applies it: MAGSAC++ (this project's,
    `openglue estimate MODEL`, seed 0) on the matched keypoints k0[m[:, 0]] -> k1[m[:, 1]] (pixels) with inlier
    threshold ``px`` (transfer error for a homography, Sampson distance for a fundamental matrix) -> (K,) bool inlier
    mask; all False when there are fewer matches than the minimal sample (4 for H, 7 for F) or no model is found."""
    if len(m) < (4 if model == "homography" else 7):
        return np.zeros(len(m), bool)
    csv, out = os.path.join(work, tag + ".corr.csv"), os.path.join(work, tag + ".h.json")
    np.savetxt(csv, np.hstack([k0[m[:, 0]], k1[m[:, 1]]]), delimiter=",", fmt="%.6f")
    subprocess.run([binary, "estimate", model, "--input", csv, "--threshold", str(px), "--seed", "0",
                    "--output", out], check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    j = json.load(open(out))
    return np.array(j["inliers"], bool) if j["found"] else np.zeros(len(m), bool)


def summarise(correct, total, distinct_correct=None):
    correct, total = np.array(correct, float), np.array(total, float)
    out = {"pairs": len(correct), "correct_per_pair": float(correct.mean()), "matches_per_pair": float(total.mean()),
           "precision": float(correct.sum() / max(total.sum(), 1))}
    if distinct_correct is not None:
        out["distinct_correct_per_pair"] = float(np.mean(distinct_correct))
    return out


def at_precision(curve, target=0.95):
    """The headline figure: correct matches per pair where the precision of a threshold sweep reaches ``target``.

    curve: {"0.00": summary, "0.05": summary, ...} as ``summarise`` writes them. Between the first two consecutive
    thresholds whose precisions straddle ``target``, the correct count and the threshold are interpolated linearly in
    the precision.
    Returns {"correct_per_pair", "threshold"}: the lowest threshold's when its precision already reaches ``target``,
    None when no threshold of the sweep reaches it.
    """
    ts = sorted(curve, key=float)
    if curve[ts[0]]["precision"] >= target:  # every match of the sweep's lowest threshold is already precise enough
        return {"correct_per_pair": curve[ts[0]]["correct_per_pair"], "threshold": float(ts[0])}
    for lo, hi in zip(ts, ts[1:]):
        p_lo, p_hi = curve[lo]["precision"], curve[hi]["precision"]
        if p_lo < target <= p_hi:
            f = (target - p_lo) / (p_hi - p_lo)
            c_lo, c_hi = curve[lo]["correct_per_pair"], curve[hi]["correct_per_pair"]
            return {"correct_per_pair": c_lo + f * (c_hi - c_lo), "threshold": float(lo) + f * (float(hi) - float(lo))}
    return None


def headline(block):
    """Adds ``openglue_at_95`` (see at_precision) and its ratios to SMNN on the same features (and on the IMC features,
    where the block has them) to a result block."""
    at = at_precision(block["openglue"])
    if at is not None:
        at["ratio_to_smnn_same"] = at["correct_per_pair"] / max(block["smnn_same"]["correct_per_pair"], 1e-12)
        if "smnn_imc" in block:
            at["ratio_to_smnn_imc"] = at["correct_per_pair"] / max(block["smnn_imc"]["correct_per_pair"], 1e-12)
    block["openglue_at_95"] = at
    return block


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--binary", default="target/release/openglue")
    ap.add_argument("--weights", default="fixtures/models/default.safetensors")
    ap.add_argument("--work", default=os.path.join(tempfile.gettempdir(), "og-eval"))
    ap.add_argument("--pairs-per-photo", type=int, default=20)
    ap.add_argument("--max-keypoints", type=int, default=2048)
    ap.add_argument("--px", type=float, default=3.0)
    ap.add_argument("--nms-diameter", type=float, default=9.0,
                    help="NMS diameter of the model's features (`openglue extract --nms-diameter`; 9 is OpenGlue's and "
                         "what the model trains on, 0 disables it); smnn_same uses the same features")
    ap.add_argument("--out", default=None)
    ap.add_argument("--photos", choices=("heldout", "train", "unseen"), default="heldout",
                    help="heldout: the quality measurement; train: a validation set from the training photos "
                         "(new pairs: other seed and size than training) for choosing the match threshold; unseen: "
                         "the 62 validation photos no run trains on (photos.VALIDATION), for choosing snapshots")
    ap.add_argument("--seed", type=int, default=EVAL_SEED)
    ap.add_argument("--photo-set", choices=photos.PHOTO_SETS, default="extended",
                    help="with --photos train: which training photo set (photos.py)")
    ap.add_argument("--no-stereo", action="store_true")
    ap.add_argument("--verify", action="store_true",
                    help="also write ``homography_verified`` and ``stereo_motorcycle_verified``: every method's "
                         "matches kept only where this project's MAGSAC++ (`openglue estimate`: a homography for the "
                         "homography pairs, a fundamental matrix for the stereo pair, inlier threshold --verify-px) "
                         "accepts them, as `openglue match --geometry ...` marks inliers; for the model, verified at "
                         "each threshold of the sweep, as `--match-threshold t` would be")
    ap.add_argument("--verify-px", type=float, default=3.0,
                    help="MAGSAC++ inlier threshold of --verify in pixels (`openglue match --threshold`; its default "
                         "is 1)")
    args = ap.parse_args()
    os.makedirs(args.work, exist_ok=True)
    ours = Ours(args.binary, args.weights, args.work, args.max_keypoints, args.nms_diameter)
    spec = PairSpec(size=(640, 480))

    rows = {"openglue": {t: ([], []) for t in THRESHOLDS}, "smnn_cv2": ([], []), "smnn_same": ([], []),
            "smnn_imc": ([], [], [])}
    verified = {"openglue": {t: ([], []) for t in THRESHOLDS}, "smnn_cv2": ([], []), "smnn_same": ([], []),
                "smnn_imc": ([], [])}
    pair_photo = []  # the photo of each pair, for the per-photo breakdown
    if args.photos == "heldout":
        names = [n for n in photos.HELD_OUT if not n.startswith("motorcycle")]
    elif args.photos == "unseen":
        names = photos.validation_names()
    else:
        names = photos.training_names(args.photo_set)
    for pi, name in enumerate(names):
        photo = photos.load_rgb(name)
        for i in range(args.pairs_per_photo):
            rng = np.random.default_rng([args.seed, pi, i])
            a, b, h = make_pair(photo, rng, spec)
            tag = f"{name}_{i:03d}"
            pair_photo.append(name)
            fa, fb = ours.features(tag + "_a", a), ours.features(tag + "_b", b)
            ka, kb = load_file(fa)["keypoints"].astype(np.float64), load_file(fb)["keypoints"].astype(np.float64)

            def ok(m, k0, k1):
                if len(m) == 0:
                    return np.zeros(0, bool)
                return np.linalg.norm(project(h, k0[m[:, 0]]) - k1[m[:, 1]], axis=1) <= args.px

            m, sc = ours.match(fa, fb, tag)
            good = ok(m, ka, kb)
            for t in THRESHOLDS:
                keep = sc > t
                rows["openglue"][t][0].append(int(good[keep].sum()))
                rows["openglue"][t][1].append(int(keep.sum()))
                if args.verify:
                    inl = verify(args.binary, args.work, tag, ka, kb, m[keep], args.verify_px)
                    verified["openglue"][t][0].append(int(good[keep][inl].sum()))
                    verified["openglue"][t][1].append(int(inl.sum()))
            ms = smnn(load_file(fa)["descriptors"].astype(np.float64), load_file(fb)["descriptors"].astype(np.float64))
            g = ok(ms, ka, kb)
            rows["smnn_same"][0].append(int(g.sum()))
            rows["smnn_same"][1].append(len(ms))
            (ca, da), (cb, db) = cv2_sift(a), cv2_sift(b)
            mc = smnn(da, db)
            gc = ok(mc, ca, cb)
            rows["smnn_cv2"][0].append(int(gc.sum()))
            rows["smnn_cv2"][1].append(len(mc))
            (ia, ea), (ib, eb) = cv2_sift_imc(a, args.max_keypoints), cv2_sift_imc(b, args.max_keypoints)
            mi = smnn(ea, eb)
            gi = ok(mi, ia, ib)
            rows["smnn_imc"][0].append(int(gi.sum()))
            rows["smnn_imc"][1].append(len(mi))
            rows["smnn_imc"][2].append(distinct(ia, ib, mi[gi]))
            if args.verify:
                for key, mm, gg, k0, k1 in (("smnn_same", ms, g, ka, kb), ("smnn_cv2", mc, gc, ca, cb),
                                            ("smnn_imc", mi, gi, ia, ib)):
                    inl = verify(args.binary, args.work, tag, k0, k1, mm, args.verify_px)
                    verified[key][0].append(int(gg[inl].sum()))
                    verified[key][1].append(int(inl.sum()))
            print(f"{tag}: openglue@0.2 {rows['openglue'][0.2][0][-1]}/{rows['openglue'][0.2][1][-1]}  "
                  f"smnn_cv2 {rows['smnn_cv2'][0][-1]}/{rows['smnn_cv2'][1][-1]}  "
                  f"smnn_same {rows['smnn_same'][0][-1]}/{rows['smnn_same'][1][-1]}  "
                  f"smnn_imc {rows['smnn_imc'][0][-1]}/{rows['smnn_imc'][1][-1]}", flush=True)
    result = {"homography": {
        "openglue": {f"{t:.2f}": summarise(*rows["openglue"][t]) for t in THRESHOLDS},
        "smnn_cv2": summarise(*rows["smnn_cv2"]), "smnn_same": summarise(*rows["smnn_same"]),
        "smnn_imc": summarise(*rows["smnn_imc"])}}
    headline(result["homography"])
    if args.verify:
        result["verify_px"] = args.verify_px
        result["homography_verified"] = headline({
            "openglue": {f"{t:.2f}": summarise(*verified["openglue"][t]) for t in THRESHOLDS},
            "smnn_cv2": summarise(*verified["smnn_cv2"]), "smnn_same": summarise(*verified["smnn_same"]),
            "smnn_imc": summarise(*verified["smnn_imc"])})

    def of_photo(pair_rows, name):
        return [[v for v, n in zip(col, pair_photo) if n == name] for col in pair_rows]

    result["per_photo"] = {name: headline({
        "openglue": {f"{t:.2f}": summarise(*of_photo(rows["openglue"][t], name)) for t in THRESHOLDS},
        "smnn_cv2": summarise(*of_photo(rows["smnn_cv2"], name)),
        "smnn_same": summarise(*of_photo(rows["smnn_same"], name)),
        "smnn_imc": summarise(*of_photo(rows["smnn_imc"], name))}) for name in dict.fromkeys(pair_photo)}

    result["weights"] = args.weights
    result["nms_diameter"] = args.nms_diameter
    result["photos"] = args.photos
    if args.no_stereo or args.photos != "heldout":
        return finish(result, args.out)

    # stereo pair with ground-truth disparity of the left image (Middlebury convention x_right = x_left - d)
    import skimage.data

    left, right, disp = skimage.data.stereo_motorcycle()
    fl, fr = ours.features("moto_left", left), ours.features("moto_right", right)
    kl, kr = load_file(fl)["keypoints"].astype(np.float64), load_file(fr)["keypoints"].astype(np.float64)

    def stereo_ok(m, k0, k1):
        if len(m) == 0:
            return np.zeros(0, bool), np.zeros(0, bool)
        p0, p1 = k0[m[:, 0]], k1[m[:, 1]]
        r = np.clip(np.round(p0[:, 1]).astype(int), 0, disp.shape[0] - 1)
        c = np.clip(np.round(p0[:, 0]).astype(int), 0, disp.shape[1] - 1)
        d = disp[r, c]
        known = np.isfinite(d)
        good = known & (np.abs(p1[:, 0] - (p0[:, 0] - np.where(known, d, 0))) <= args.px) & \
            (np.abs(p1[:, 1] - p0[:, 1]) <= args.px)
        return good, known

    stereo = {}
    m, sc = ours.match(fl, fr, "moto")
    good, known = stereo_ok(m, kl, kr)
    stereo["openglue"] = {f"{t:.2f}": {"correct": int(good[sc > t].sum()), "with_ground_truth": int(known[sc > t].sum())}
                          for t in THRESHOLDS}
    ms = smnn(load_file(fl)["descriptors"].astype(np.float64), load_file(fr)["descriptors"].astype(np.float64))
    good, known = stereo_ok(ms, kl, kr)
    stereo["smnn_same"] = {"correct": int(good.sum()), "with_ground_truth": int(known.sum())}
    (cl, dl), (cr, dr) = cv2_sift(left), cv2_sift(right)
    mc = smnn(dl, dr)
    good, known = stereo_ok(mc, cl, cr)
    stereo["smnn_cv2"] = {"correct": int(good.sum()), "with_ground_truth": int(known.sum())}
    (il, el), (ir, er) = cv2_sift_imc(left, args.max_keypoints), cv2_sift_imc(right, args.max_keypoints)
    mi = smnn(el, er)
    good, known = stereo_ok(mi, il, ir)
    stereo["smnn_imc"] = {"correct": int(good.sum()), "with_ground_truth": int(known.sum()),
                          "distinct_correct": distinct(il, ir, mi[good])}
    result["stereo_motorcycle"] = stereo
    if args.verify:  # the stereo pair is not a homography: verified by a fundamental matrix, as `openglue match` does
        def verified_counts(mm, k0, k1, tag):
            inl = verify(args.binary, args.work, tag, k0, k1, mm, args.verify_px, "fundamental")
            good, known = stereo_ok(mm[inl], k0, k1)
            return {"correct": int(good.sum()), "with_ground_truth": int(known.sum())}

        result["stereo_motorcycle_verified"] = {
            "openglue": {f"{t:.2f}": verified_counts(m[sc > t], kl, kr, "moto") for t in THRESHOLDS},
            "smnn_same": verified_counts(ms, kl, kr, "moto"), "smnn_cv2": verified_counts(mc, cl, cr, "moto"),
            "smnn_imc": verified_counts(mi, il, ir, "moto")}
    finish(result, args.out)


def finish(result, out):
    text = json.dumps(result, indent=1)
    print(text)
    if out:
        with open(out + ".tmp", "w") as f:
            f.write(text + "\n")
        os.replace(out + ".tmp", out)


if __name__ == "__main__":
    main()
