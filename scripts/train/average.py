"""Average the weights of several training checkpoints (stochastic weight averaging, Izmailov et al. 2018) into one
checkpoint that ``export.py`` exports like any other.

    python scripts/train/average.py --out $WORK/swa12 $WORK/run11/snap_*.pt $WORK/run12/snap_*.pt
    python scripts/train/export.py --run $WORK/swa12 --match-threshold 0.65 --output W.safetensors

Every floating-point tensor of the state dicts (weights, biases, BatchNorm running means and variances) is the
uniform mean over the checkpoints, accumulated in float64 and stored as float32; integer tensors (BatchNorm's
``num_batches_tracked``) are taken from the last checkpoint, as is ``step``. The checkpoints must come from one
architecture (the same keys and shapes). Duplicates (the same file twice, or two files of one step) are dropped, so
each step counts once. ``loss.csv`` of the run of the last checkpoint is copied next to the result, for
``export.py``'s loss curve.

BatchNorm: by default the running statistics are averaged like the weights (across run11's 21 snapshots the running
means move by a median 0.07, at most 0.45, of their channel's standard deviation). With ``--recompute-bn DATA`` they
are instead re-estimated for the averaged weights, as SWA's recipe does: every BatchNorm's running mean and variance
is reset and accumulated as an equal-weight average (``momentum=None``) over ``--bn-batches`` forward passes in
training mode, without gradients, on batches of ``train.py``'s shards (the same batch size, keypoint selection and
pair sampling as training, a fixed seed). Measured on the shipped average of run11's 21 snapshots (100 batches of 4
pairs at 1024 keypoints from $WORK/train11, 19 min on the 2 shared cores): the re-estimated means differ from
the averaged ones by a median 0.002 of their channel's standard deviation and the variances by about 1% (median
ratio 0.99-1.00 per layer), so for these snapshots averaging the statistics is as good as re-estimating them.

``--floor-bn-var V`` raises every BatchNorm running variance below V to V (after averaging or re-estimating). About 965
of the model's 3296 BatchNorm channels barely move on the training batches (running variance below 1e-3), so in eval
mode they multiply a deviation by up to |gamma| / sqrt(1e-5) = 316 |gamma|; on rare inputs the later run12 weights then
grow without bound through the GNN and match nothing (model card, session 19). A floor of 1e-4 (797 channels) bounds
that gain at 95 |gamma|; it cured the one collapsed pair of the 248 unseen validation pairs and scored 398.1 there
against 396.3 without it.
"""
from __future__ import annotations

import argparse
import os
import shutil
import sys

import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))


def recompute_batchnorm(state: dict, data_dir: str, train_args: dict, batches: int, seed: int) -> dict:
    """Re-estimate every BatchNorm's running statistics of ``state`` on training batches (see the module doc)."""
    import numpy as np

    from train import batch_inputs, build_model, load_shards, usable_pairs

    batch = int(train_args.get("batch", 4))
    torch.set_num_threads(int(train_args.get("threads", 2)))
    model = build_model(int(train_args.get("stages", 6)))
    model.load_state_dict(state)
    norms = [m for m in model.modules() if isinstance(m, torch.nn.BatchNorm1d)]
    if not norms:
        raise SystemExit("--recompute-bn: the model has no BatchNorm layer")
    for m in norms:
        m.reset_running_stats()
        m.momentum = None  # cumulative average over all batches, each weighted equally
    data, nshards = load_shards(data_dir)
    usable = usable_pairs(data, train_args.get("min_keypoints"))
    if not len(usable):
        raise SystemExit(f"--recompute-bn: no pair in {data_dir} has the run's --min-keypoints in both images")
    rng = np.random.default_rng(seed)
    model.train()
    with torch.no_grad():
        for _ in range(batches):
            idx = usable[rng.integers(len(usable), size=batch)]
            inp, _k = batch_inputs(data, idx, rng.random(batch) < 0.5)
            model(inp["kpts"][0], inp["kpts"][1], inp["side"][0], inp["side"][1], inp["desc"][0], inp["desc"][1],
                  data["size"], data["size"])
    print(f"BatchNorm statistics of {len(norms)} layers re-estimated on {batches} batches of {batch} pairs "
          f"from {nshards} shards of {data_dir}")
    return {k: v.detach().clone() for k, v in model.state_dict().items()}


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", required=True, help="run directory to write checkpoint.pt (and loss.csv) into")
    ap.add_argument("checkpoints", nargs="+", help="checkpoint files (train.py's checkpoint.pt / snap_STEP.pt)")
    ap.add_argument("--recompute-bn", metavar="DATA", default=None,
                    help="train.py's --data directory: re-estimate the BatchNorm statistics of the average on it")
    ap.add_argument("--bn-batches", type=int, default=100, help="forward passes for --recompute-bn (default 100)")
    ap.add_argument("--seed", type=int, default=0, help="pair sampling seed for --recompute-bn")
    ap.add_argument("--floor-bn-var", metavar="V", type=float, default=None,
                    help="raise BatchNorm running variances below V to V (see the module doc; 1e-4 measured)")
    args = ap.parse_args()
    if args.bn_batches < 1:
        raise SystemExit(f"--bn-batches {args.bn_batches}: expected at least 1")
    if args.floor_bn_var is not None and not args.floor_bn_var > 0:
        raise SystemExit(f"--floor-bn-var {args.floor_bn_var}: expected a positive variance")

    loaded = {}
    train_args = None
    for path in args.checkpoints:
        if not os.path.isfile(path):
            raise SystemExit(f"{path}: no such checkpoint file")
        ck = torch.load(path, map_location="cpu", weights_only=False)
        if not isinstance(ck, dict) or "model" not in ck or "step" not in ck:
            raise SystemExit(f"{path}: not a train.py checkpoint (expected a dict with 'model' and 'step')")
        if ck["step"] in loaded:
            print(f"{path}: step {ck['step']} already included, skipped")
            continue
        loaded[ck["step"]] = (path, ck["model"])
        train_args = ck.get("args", train_args)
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
    if args.recompute_bn:
        model = recompute_batchnorm(model, args.recompute_bn, train_args or {}, args.bn_batches, args.seed)
    if args.floor_bn_var is not None:
        raised = 0
        for k, v in model.items():
            if k.endswith("running_var"):
                raised += int((v < args.floor_bn_var).sum())
                model[k] = v.clamp(min=args.floor_bn_var)
        print(f"--floor-bn-var {args.floor_bn_var:g}: raised {raised} BatchNorm running variances")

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
