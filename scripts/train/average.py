"""Average the weights of several training checkpoints (stochastic weight averaging, Izmailov et al. 2018) into one
checkpoint that ``export.py`` exports like any other.

    python scripts/train/average.py --out /work/cache/swa12 /work/cache/run11/snap_*.pt /work/cache/run12/snap_*.pt
    python scripts/train/export.py --run /work/cache/swa12 --match-threshold 0.65 --output W.safetensors

Every floating-point tensor of the state dicts (weights, biases, BatchNorm running means and variances) is the
uniform mean over the checkpoints, accumulated in float64 and stored as float32; integer tensors (BatchNorm's
``num_batches_tracked``) are taken from the last checkpoint, as is ``step``. The checkpoints must come from one
architecture (the same keys and shapes). Duplicates (the same file twice, or two files of one step) are dropped, so
each step counts once. ``loss.csv`` of the run of the last checkpoint is copied next to the result, for
``export.py``'s loss curve. The running BatchNorm statistics are averaged, not recomputed on data as SWA's recipe
does (across run11's 21 snapshots the running means move by a median 0.07, at most 0.45, of their channel's standard
deviation; recomputing was not tried).
"""
from __future__ import annotations

import argparse
import os
import shutil

import torch


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", required=True, help="run directory to write checkpoint.pt (and loss.csv) into")
    ap.add_argument("checkpoints", nargs="+", help="checkpoint files (train.py's checkpoint.pt / snap_STEP.pt)")
    args = ap.parse_args()

    loaded = {}
    for path in args.checkpoints:
        ck = torch.load(path, map_location="cpu", weights_only=False)
        if ck["step"] in loaded:
            print(f"{path}: step {ck['step']} already included, skipped")
            continue
        loaded[ck["step"]] = (path, ck["model"])
    steps = sorted(loaded)
    first_path, first = loaded[steps[0]]
    total = {k: v.double().clone() if v.is_floating_point() else v.clone() for k, v in first.items()}
    for step in steps[1:]:
        path, sd = loaded[step]
        if sd.keys() != first.keys() or any(sd[k].shape != first[k].shape for k in first):
            raise SystemExit(f"{path}: other keys or shapes than {first_path}: not one architecture")
        for k, v in sd.items():
            if v.is_floating_point():
                total[k] += v.double()
            else:
                total[k] = v.clone()
    model = {k: (v / len(steps)).float() if v.is_floating_point() else v for k, v in total.items()}

    os.makedirs(args.out, exist_ok=True)
    tmp = os.path.join(args.out, "checkpoint.pt.tmp")
    torch.save({"model": model, "step": steps[-1], "averaged_steps": steps}, tmp)
    os.replace(tmp, os.path.join(args.out, "checkpoint.pt"))
    loss = os.path.join(os.path.dirname(os.path.abspath(loaded[steps[-1]][0])), "loss.csv")
    if os.path.exists(loss):
        shutil.copyfile(loss, os.path.join(args.out, "loss.csv"))
    print(f"averaged {len(steps)} checkpoints, steps {steps[0]}..{steps[-1]}, into {args.out}/checkpoint.pt")


if __name__ == "__main__":
    main()
