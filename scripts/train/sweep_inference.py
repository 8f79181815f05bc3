"""Inference-side settings of a trained model, measured on validation pairs: are the shipped ones the best?

    python scripts/train/sweep_inference.py --weights fixtures/models/default.safetensors --work $WORK/og-sweep \
        --photos unseen --seed 99 --pairs-per-photo 2

Everything after the network can be changed without training: the Sinkhorn iteration count and regularisation
(``sinkhorn_iters``, ``sinkhorn_reg`` of the stored config), an offset added to the learned dustbin score, and the
confidence that the match threshold is applied to. For each pair of eval_quality.py's kind (the same pairs for the
same ``--photos``/``--seed``/``--pairs-per-photo``; features from the Rust binary, cached in ``--work``) this script
runs the network once (the PyTorch reference, float32), then every variant below on its scores (float64), and prints
each variant's correct matches per pair at 95% precision (eval_quality.at_precision on a 0.01 threshold grid) with
its ratio to SMNN on the same features. Choose on ``unseen`` (or ``train``) photos, never on the held-out ones.

Confidence rules (all on the mutual argmax of the inner log assignment, as `openglue match-features` extracts):
  * ``p``: exp(log_assignment[i, j]), the shipped rule (OpenGlue's);
  * ``margin``: p minus the larger of the second-best p in row i and in column j;
  * ``share``: p times the smaller of p's shares of row i's and column j's inner mass (the dustbins left out).
"""
from __future__ import annotations

import argparse
import os
import tempfile
import sys
import time

import numpy as np
import torch
from safetensors.numpy import load_file
from safetensors.torch import load_file as load_tensors

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
sys.path.insert(0, os.path.join(HERE, ".."))
import photos  # noqa: E402
from eval_quality import Ours, at_precision, smnn, summarise  # noqa: E402
from homography_pairs import PairSpec, make_pair, project  # noqa: E402
from openglue_reference import extract_matches, sinkhorn_log_assignment  # noqa: E402
from train import build_model  # noqa: E402

# name -> (sinkhorn iterations, reg, dustbin offset, confidence rule); "shipped" is what the binary computes
VARIANTS = {
    "shipped": (20, 1.0, 0.0, "p"),
    "iters 50": (50, 1.0, 0.0, "p"),
    "iters 100": (100, 1.0, 0.0, "p"),
    "reg 0.8": (20, 0.8, 0.0, "p"),
    "reg 1.25": (20, 1.25, 0.0, "p"),
    "dustbin -1": (20, 1.0, -1.0, "p"),
    "dustbin +1": (20, 1.0, 1.0, "p"),
    "margin": (20, 1.0, 0.0, "margin"),
    "share": (20, 1.0, 0.0, "share"),
}
GRID = tuple(round(0.01 * i, 2) for i in range(100))


def confident_matches(log_assignment: torch.Tensor, rule: str):
    """(M+1, N+1) log assignment -> indices i (K,), j (K,) of the mutual argmax pairs (the reference's
    extract_matches, as `openglue match-features` extracts them) and their confidence (K,) under ``rule``."""
    m0, p0, _, _ = extract_matches(log_assignment, threshold=0.0)
    i = torch.nonzero(m0 >= 0).squeeze(1)
    j, p = m0[i], p0[i]
    if rule != "p":
        prob = log_assignment[:-1, :-1].exp()
        if rule == "margin":
            second_row = prob.topk(2, dim=1).values[i, 1]
            second_col = prob.topk(2, dim=0).values[1, j]
            p = p - torch.maximum(second_row, second_col)
        else:  # share
            row_mass, col_mass = prob.sum(1)[i], prob.sum(0)[j]
            p = p * torch.minimum(p / row_mass.clamp_min(1e-300), p / col_mass.clamp_min(1e-300))
    return i.numpy(), j.numpy(), p.numpy()


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--binary", default="target/release/openglue")
    ap.add_argument("--weights", default="fixtures/models/default.safetensors")
    ap.add_argument("--stages", type=int, default=6)
    ap.add_argument("--work", default=os.path.join(tempfile.gettempdir(), "og-sweep"))
    ap.add_argument("--photos", choices=("unseen", "train"), default="unseen")
    ap.add_argument("--photo-set", choices=photos.PHOTO_SETS, default="extended")
    ap.add_argument("--seed", type=int, default=99)
    ap.add_argument("--pairs-per-photo", type=int, default=2)
    ap.add_argument("--max-photos", type=int, default=None, help="only the first N photos (a quick check)")
    ap.add_argument("--long-side", type=int, default=None,
                    help="shrink each photo to this many pixels on its long side first (photos.shrink_to), so that "
                         "the 640 x 480 pairs are upsampled crops as the held-out photos' are")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--rust", action="store_true",
                    help="score the shipped settings with the binary's `openglue match-features --weights` (f32, as "
                         "`openglue match` computes; the network's depth read from the weights, --stages unused) "
                         "instead of the PyTorch reference: for choosing between models (nine stages, 20 pairs: 18 s "
                         "against 53 s, the same score)")
    ap.add_argument("--variants", default=",".join(VARIANTS),
                    help="comma-separated names from VARIANTS (default all); 'shipped' alone scores a model cheaply")
    args = ap.parse_args()
    chosen = [v.strip() for v in args.variants.split(",") if v.strip()]
    unknown = [v for v in chosen if v not in VARIANTS]
    if unknown or not chosen:
        raise SystemExit(f"--variants {args.variants!r}: unknown {unknown}; expected names from {list(VARIANTS)}")
    if args.rust and chosen != ["shipped"]:
        raise SystemExit("--rust scores the shipped settings only: pass --variants shipped")
    torch.set_num_threads(args.threads)
    os.makedirs(args.work, exist_ok=True)

    if not args.rust:
        model = build_model(args.stages)
        model.load_state_dict({k: v.float() for k, v in load_tensors(args.weights).items()})
        model.eval()

    extractor = Ours(args.binary, args.weights, args.work, 2048)

    def features(tag, img):  # cached: features do not depend on the weights, so one --work serves every model
        path = os.path.join(args.work, tag + ".safetensors")
        if not os.path.exists(path):
            extractor.features(tag, img)
        return load_file(path)

    names = photos.validation_names() if args.photos == "unseen" else photos.training_names(args.photo_set)
    names = names[:args.max_photos]
    spec = PairSpec(size=(640, 480))
    counts = {v: {t: ([], []) for t in GRID} for v in chosen}
    smnn_rows = ([], [])
    t0 = time.time()
    for pi, name in enumerate(names):
        photo = photos.load_rgb(name)
        if args.long_side is not None:
            photo = photos.shrink_to(photo, args.long_side)
        for k in range(args.pairs_per_photo):
            a, b, h = make_pair(photo, np.random.default_rng([args.seed, pi, k]), spec)
            tag = f"{name}_{k:03d}" + (f"_long{args.long_side}" if args.long_side else "")
            fa, fb = features(tag + "_a", a), features(tag + "_b", b)
            ka, kb = fa["keypoints"].astype(np.float64), fb["keypoints"].astype(np.float64)

            def correct(i, j):
                return np.linalg.norm(project(h, ka[i]) - kb[j], axis=1) <= 3.0

            ms = smnn(fa["descriptors"].astype(np.float64), fb["descriptors"].astype(np.float64))
            smnn_rows[0].append(int(correct(ms[:, 0], ms[:, 1]).sum()))
            smnn_rows[1].append(len(ms))
            if len(ka) == 0 or len(kb) == 0:
                for v in chosen:
                    for t in GRID:
                        counts[v][t][0].append(0)
                        counts[v][t][1].append(0)
                continue
            if args.rust:
                m, conf = extractor.match(os.path.join(args.work, tag + "_a.safetensors"),
                                          os.path.join(args.work, tag + "_b.safetensors"), tag)
                good = correct(m[:, 0], m[:, 1])
                for t in GRID:
                    keep = conf > t
                    counts["shipped"][t][0].append(int(good[keep].sum()))
                    counts["shipped"][t][1].append(int(keep.sum()))
                continue
            with torch.no_grad():
                (k0, s0, d0, z0), (k1, s1, d1, z1) = [model.inputs({k: torch.from_numpy(v) for k, v in f.items()})
                                                      for f in (fa, fb)]
                scores = model.scores(k0, k1, s0, s1, d0, d1, z0, z1).double()
                for v in chosen:
                    iters, reg, offset, rule = VARIANTS[v]
                    la = sinkhorn_log_assignment(scores, model.dustbin_score.double() + offset, iters, reg)[0]
                    i, j, conf = confident_matches(la, rule)
                    good = correct(i, j)
                    for t in GRID:
                        keep = conf > t
                        counts[v][t][0].append(int(good[keep].sum()))
                        counts[v][t][1].append(int(keep.sum()))
        print(f"{pi + 1}/{len(names)} photos, {time.time() - t0:.0f} s", file=sys.stderr, flush=True)

    base = summarise(*smnn_rows)
    print(f"{len(smnn_rows[0])} pairs; SMNN on the same features: {base['correct_per_pair']:.1f} correct per pair at "
          f"{100 * base['precision']:.1f}% precision")
    for v in chosen:
        at = at_precision({f"{t:.2f}": summarise(*counts[v][t]) for t in GRID})
        if at is None:
            print(f"{v:12s} never reaches 95% precision")
        else:
            print(f"{v:12s} {at['correct_per_pair']:7.1f} at threshold {at['threshold']:.3f}  "
                  f"{at['correct_per_pair'] / max(base['correct_per_pair'], 1e-12):.4f}x SMNN")


if __name__ == "__main__":
    main()
