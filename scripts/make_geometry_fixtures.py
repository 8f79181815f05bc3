#!/usr/bin/env python3
"""Golden fixtures for src/geometry/metrics.rs from kornia (0.9.2), float64.

Writes fixtures/geometry/kornia_golden.json: seeded random cases for essential_from_Rt,
symmetrical_epipolar_distance and sampson_epipolar_distance (squared and not),
essential_from_fundamental and fundamental_from_essential, plus pose AUC / mAA references
computed here with SuperGlue's pose_auc formula (numpy). Regenerates byte-identically.

Usage: $REFENV/bin/python scripts/make_geometry_fixtures.py
"""
import json
import os

import numpy as np
import torch
import kornia
import kornia.geometry.epipolar as epi

OUT = os.path.join(os.path.dirname(__file__), "..", "fixtures", "geometry", "kornia_golden.json")


def rot(rng):
    w = rng.normal(size=3)
    w = w / np.linalg.norm(w) * rng.uniform(-0.8, 0.8)
    k = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])
    a = np.linalg.norm(w)
    k = k / a
    return np.eye(3) + np.sin(a) * k + (1 - np.cos(a)) * k @ k


def K(rng):
    f = rng.uniform(300, 1500)
    return np.array([[f, 0, rng.uniform(200, 700)], [0, f * rng.uniform(0.9, 1.1), rng.uniform(150, 500)], [0, 0, 1.0]])


def t64(a):
    return torch.from_numpy(np.asarray(a, dtype=np.float64))


def pose_auc(errors, thresholds):
    # SuperGlue's definition.
    sort_idx = np.argsort(errors)
    errors = np.array(errors.copy())[sort_idx]
    recall = (np.arange(len(errors)) + 1) / len(errors)
    errors = np.r_[0.0, errors]
    recall = np.r_[0.0, recall]
    aucs = []
    for t in thresholds:
        last_index = np.searchsorted(errors, t)
        r = np.r_[recall[:last_index], recall[last_index - 1]]
        e = np.r_[errors[:last_index], t]
        aucs.append(float(np.trapezoid(r, x=e) / t))
    return aucs


def main():
    rng = np.random.default_rng(20261213)
    cases = []
    for c in range(12):
        r1, r2 = rot(rng), rot(rng)
        tv1, tv2 = rng.normal(size=3), rng.normal(size=3)
        k0, k1 = K(rng), K(rng)
        n = 16
        p0 = rng.uniform(0, 800, size=(n, 2))
        p1 = rng.uniform(0, 800, size=(n, 2))
        E = epi.essential_from_Rt(t64(r1)[None], t64(tv1)[None, :, None], t64(r2)[None], t64(tv2)[None, :, None])[0]
        F = epi.fundamental_from_essential(E[None], t64(k0)[None], t64(k1)[None])[0]
        E2 = epi.essential_from_fundamental(F[None], t64(k0)[None], t64(k1)[None])[0]
        P0, P1 = t64(p0)[None], t64(p1)[None]
        case = {
            "R1": r1.tolist(), "t1": tv1.tolist(), "R2": r2.tolist(), "t2": tv2.tolist(),
            "K0": k0.tolist(), "K1": k1.tolist(), "x0": p0.tolist(), "x1": p1.tolist(),
            "E": E.numpy().tolist(), "F": F.numpy().tolist(), "E_from_F": E2.numpy().tolist(),
            "sym_sq": epi.symmetrical_epipolar_distance(P0, P1, F[None], squared=True)[0].numpy().tolist(),
            "sym": epi.symmetrical_epipolar_distance(P0, P1, F[None], squared=False)[0].numpy().tolist(),
            "sampson_sq": epi.sampson_epipolar_distance(P0, P1, F[None], squared=True)[0].numpy().tolist(),
            "sampson": epi.sampson_epipolar_distance(P0, P1, F[None], squared=False)[0].numpy().tolist(),
        }
        cases.append(case)
    errs = rng.exponential(8.0, size=50)
    errs[[3, 17]] = np.inf
    auc = {"errors": [e if np.isfinite(e) else 1e308 for e in errs.tolist()],
           "thresholds": [5.0, 10.0, 20.0], "auc": pose_auc(errs, [5.0, 10.0, 20.0]),
           "maa10": float(np.mean(np.cumsum(np.histogram(np.where(np.isinf(errs), 1e6, errs), np.arange(11))[0])
                                         / len(errs)))}
    doc = {"generator": "scripts/make_geometry_fixtures.py", "kornia": kornia.__version__,
           "torch": torch.__version__, "cases": cases, "auc": auc}
    os.makedirs(os.path.dirname(OUT), exist_ok=True)
    with open(OUT, "w") as f:
        json.dump(doc, f, indent=None, separators=(",", ":"))
        f.write("\n")


if __name__ == "__main__":
    main()
