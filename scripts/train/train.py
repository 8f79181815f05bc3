"""Train the default OpenGlue model by homography self-supervision on cached Rust-extracted SIFT features.

    python scripts/train/train.py --data $WORK/train --run $WORK/run1 --steps 20000

Model: scripts/openglue_reference.py (state-dict keys identical to upstream OpenGlue), D = 128, 4 heads, softmax
attention, ``--stages`` self+cross stages, residual mix, scale_rotation side info, 20 Sinkhorn iterations.
Labels (OpenGlue's models/gt_matches_generation.py, with the semantics its comments state):
  mutual nearest neighbours under the true homography with symmetric reprojection distance <= positive threshold
  are MATCHED; mutual pairs with distance in (positive, negative] and non-mutual keypoints whose nearest
  reprojection is within the negative threshold are IGNORED; everything else is UNMATCHED (dustbin).
  (Upstream writes its IGNORED/UNMATCHED refinements through chained boolean indexing, which assigns to a copy,
  so there every mutual nearest neighbour ends up MATCHED whatever its distance; we apply the thresholds.)
Loss (OpenGlue's utils/losses.py criterion): per pair, mean of -log P over matched entries
  + 0.5 (mean of -log P(i -> dustbin) over unmatched keypoints of A + the same for B); averaged over the batch.
Initialisation (fresh runs): ``descriptor_init`` — the untrained network matches like mutual nearest neighbours
of the descriptors (measured: 96% precision, 46% recall of the 3 px ground truth on training pairs), so the few
steps CPU training affords are spent improving on SMNN rather than rediscovering descriptor matching.
Optimiser: Adam, linear warm-up then exponential decay, gradient clipping at 10 (upstream's grad_clip).

Checkpoints ``<run>/checkpoint.pt`` every ``--checkpoint-minutes`` (written to a temp file, then renamed) hold the
model, optimiser, step and RNG state; rerunning the same command resumes. ``<run>/loss.csv`` logs the loss; a resume drops its rows past the checkpoint's
step (those steps are trained again).
With ``--snapshots`` each checkpoint is also kept as ``<run>/snap_<step>.pt`` (for choosing a snapshot on validation,
or for averaging them with ``average.py``).
"""
from __future__ import annotations

import argparse
import csv
import glob
import math
import os
import shutil
import sys
import time

import numpy as np
import torch

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, ".."))
from openglue_reference import OpenGlueReference, side_info_from_features  # noqa: E402

UNMATCHED, IGNORED = -1, -2


def load_shards(data_dir: str):
    shards = sorted(glob.glob(os.path.join(data_dir, "shard_*.npz")))
    if not shards:
        raise SystemExit(f"no shard_*.npz in {data_dir}: run make_dataset.py first")
    parts = [dict(np.load(p)) for p in shards]
    keys = [k for k in parts[0] if k not in ("size", "photos")]
    data = {k: np.concatenate([p[k] for p in parts]) for k in keys}
    data["size"] = tuple(int(v) for v in parts[0]["size"])
    return data, len(shards)


def project(h: torch.Tensor, xy: torch.Tensor) -> torch.Tensor:
    """h (3, 3), xy (N, 2) -> (N, 2)."""
    p = xy @ h[:2, :2].T + h[:2, 2]
    w = xy @ h[2, :2] + h[2, 2]
    return p / w[:, None]


def ground_truth(k0: torch.Tensor, k1: torch.Tensor, h01: torch.Tensor, pos: float, neg: float):
    """k0 (M, 2), k1 (N, 2) pixels, h01 maps 0 -> 1. Returns gt0 (M,), gt1 (N,) with index / -1 / -2."""
    d01 = torch.cdist(project(h01, k0), k1)  # M x N
    d10 = torch.cdist(project(torch.linalg.inv(h01), k1), k0)  # N x M
    min0, nn0 = d01.min(1)
    min1, nn1 = d10.min(1)
    m, n = len(k0), len(k1)
    mutual0 = nn1[nn0] == torch.arange(m)
    mutual1 = nn0[nn1] == torch.arange(n)
    gt0 = torch.full((m,), UNMATCHED, dtype=torch.long)
    gt1 = torch.full((n,), UNMATCHED, dtype=torch.long)
    # symmetric distance of a mutual pair (i, nn0[i])
    sym0 = 0.5 * (min0 + min1[nn0])
    sym1 = 0.5 * (min1 + min0[nn1])
    gt0[mutual0 & (sym0 <= pos)] = nn0[mutual0 & (sym0 <= pos)]
    gt1[mutual1 & (sym1 <= pos)] = nn1[mutual1 & (sym1 <= pos)]
    gt0[mutual0 & (sym0 > pos) & (sym0 <= neg)] = IGNORED
    gt1[mutual1 & (sym1 > pos) & (sym1 <= neg)] = IGNORED
    gt0[~mutual0 & (min0 <= neg)] = IGNORED
    gt1[~mutual1 & (min1 <= neg)] = IGNORED
    return gt0, gt1


def nll(log_p: torch.Tensor, gt0: torch.Tensor, gt1: torch.Tensor) -> torch.Tensor:
    """log_p (M+1, N+1) log assignment of one pair."""
    m, n = len(gt0), len(gt1)
    loss = log_p.new_zeros(())
    i = torch.nonzero(gt0 >= 0).squeeze(1)
    if len(i):
        loss = loss - log_p[i, gt0[i]].mean()
    u0 = torch.nonzero(gt0 == UNMATCHED).squeeze(1)
    u1 = torch.nonzero(gt1 == UNMATCHED).squeeze(1)
    if len(u0):
        loss = loss - 0.5 * log_p[u0, n].mean()
    if len(u1):
        loss = loss - 0.5 * log_p[m, u1].mean()
    return loss


def batch_inputs(data, idx, swap, dt=torch.float32):
    """Stack pairs idx (truncated to the smallest keypoint count among them) into model inputs."""
    k = int(min(min(data["count0"][i], data["count1"][i]) for i in idx))
    out = {"kpts": [[], []], "side": [[], []], "desc": [[], []], "h": []}
    for i, s in zip(idx, swap):
        sides = (1, 0) if s else (0, 1)
        h = torch.from_numpy(data["H"][i])
        out["h"].append(torch.linalg.inv(h) if s else h)
        for slot, side in enumerate(sides):
            lafs = torch.from_numpy(data[f"lafs{side}"][i, :k]).to(dt)
            resp = torch.from_numpy(data[f"resp{side}"][i, :k]).to(dt)
            out["kpts"][slot].append(lafs[:, :, 2])
            out["side"][slot].append(side_info_from_features(lafs[None], resp[None], "scale_rotation")[0])
            out["desc"][slot].append(torch.from_numpy(data[f"desc{side}"][i, :k].astype(np.float32)))
    for key in ("kpts", "side", "desc"):
        out[key] = [torch.stack(v) for v in out[key]]
    return out, k


def build_model(stages: int) -> OpenGlueReference:
    """The trained configuration: D = 128, 4 heads, softmax attention, residual, scale_rotation side info."""
    return OpenGlueReference(descriptor_dim=128, heads=4, num_stages=stages, attention="softmax", residual=True,
                             side_info_method="scale_rotation")


def frozen_modules(model: OpenGlueReference, first_trained_stage: int) -> list:
    """The modules ``--train-from-stage`` freezes: the keypoint encoder and the self and cross layers of the
    stages before ``first_trained_stage`` (stage s is layers 2s and 2s + 1); none for 0."""
    if first_trained_stage == 0:
        return []
    return [model.positional_encoding] + list(model.attention_gnn.layers[: 2 * first_trained_stage])


def usable_pairs(data, min_keypoints=None) -> np.ndarray:
    """Indices of the pairs whose two images both have at least ``min_keypoints`` keypoints (default: the
    dataset's full count, so that a batch needs no truncation; about 92% of pairs at 512 keypoints, 78% at 1024).
    A lower count keeps more of the low-texture photos' pairs, whose images run short of keypoints first."""
    least = data["kpts0"].shape[1] if min_keypoints is None else min_keypoints
    return np.nonzero(np.minimum(data["count0"], data["count1"]) >= least)[0]


def descriptor_init(model: OpenGlueReference, gain: float, dustbin: float) -> None:
    """Start as descriptor matching: every message MLP's last conv and the keypoint encoder's last conv are
    zero (the GNN is the identity, positions are not yet used) and ``linear_proj = gain * I``, so that the
    initial scores are ``((gain + 1) / 2)^2 cos(d0, d1) / sqrt(D)`` (RootSIFT descriptors have unit L2 norm,
    sigmoid(mix_coefs = 0) = 1/2) and the untrained model already matches like mutual nearest neighbours,
    with the dustbin score as the acceptance level. A zero last layer of a residual branch still receives
    gradients, so every layer trains."""
    with torch.no_grad():
        for name, mod in model.named_modules():
            if name.endswith("module.fc"):
                mod[-1].weight.zero_()
                mod[-1].bias.zero_()
        model.positional_encoding.encoder[-1].weight.zero_()
        model.positional_encoding.encoder[-1].bias.zero_()
        model.linear_proj.weight.copy_(gain * torch.eye(model.descriptor_dim)[:, :, None])
        model.linear_proj.bias.zero_()
        model.dustbin_score.fill_(dustbin)


def save_checkpoint(path, model, opt, step, rng_state, extra):
    tmp = path + ".tmp"
    torch.save({"model": model.state_dict(), "optimizer": opt.state_dict(), "step": step, "rng": rng_state,
                **extra}, tmp)
    os.replace(tmp, path)


def trim_loss_log(path, step):
    """Drop the rows of ``path`` logged after ``step``: after a resume from the checkpoint of ``step`` those steps are
    trained again, and the rows of the lost attempt would give the curve two values for one step (rewritten through a
    temp file, then renamed, as the checkpoint is)."""
    if not os.path.exists(path):
        return 0
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    kept = [r for r in rows if not (r and r[0].isdigit() and int(r[0]) > step)]
    if len(kept) < len(rows):
        with open(path + ".tmp", "w", newline="") as f:
            csv.writer(f).writerows(kept)
        os.replace(path + ".tmp", path)
    return len(rows) - len(kept)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", required=True)
    ap.add_argument("--run", required=True)
    ap.add_argument("--steps", type=int, default=20000)
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--stages", type=int, default=6)
    ap.add_argument("--lr", type=float, default=3e-4)
    ap.add_argument("--lr-final", type=float, default=5e-5)
    ap.add_argument("--warmup", type=int, default=300)
    ap.add_argument("--positive-threshold", type=float, default=3.0)
    ap.add_argument("--negative-threshold", type=float, default=5.0)
    ap.add_argument("--min-keypoints", type=int, default=None,
                    help="train on the pairs whose two images both have at least this many keypoints (default: the "
                         "dataset's full --max-keypoints); a batch is cut to the smallest count among its pairs, "
                         "i.e. to the strongest keypoints, as the extractor orders them by response")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--checkpoint-minutes", type=float, default=5.0)
    ap.add_argument("--snapshots", action="store_true",
                    help="keep a copy of every checkpoint as <run>/snap_<step>.pt (about 25 MB each at D = 128)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--train-from-stage", type=int, default=0,
                    help="freeze the keypoint encoder and GNN stages below this one (their parameters get no "
                         "gradient and their BatchNorms use their running statistics, as at inference); the "
                         "stages from it on, the final projection, mix_coefs and the dustbin train. With stages "
                         "appended by expand_stages.py (e.g. 6 of 9), only the new stages learn, and the backward "
                         "pass stops at the first of them. Pass the same value when resuming (the optimiser's "
                         "state holds only the trained parameters)")
    ap.add_argument("--init-gain", type=float, default=35.0, help="descriptor_init gain (fresh runs)")
    ap.add_argument("--init-dustbin", type=float, default=22.0, help="descriptor_init dustbin score (fresh runs)")
    ap.add_argument("--init", default=None,
                    help="safetensors weights to start from when <run> has no checkpoint (e.g. the shipped "
                         "fixtures/models/default.safetensors, to continue training on a fresh machine)")
    ap.add_argument("--init-step", type=int, default=0,
                    help="the step the --init weights were taken at: the run counts on from it (so its log and "
                         "snapshots continue the earlier run's numbering) and the warm-up and decay start there; "
                         "pass it again when resuming")
    args = ap.parse_args()
    if args.init_step and not args.init:
        raise SystemExit("--init-step: only with --init (the step the --init weights were taken at)")
    if args.min_keypoints is not None and args.min_keypoints < 64:
        raise SystemExit(f"--min-keypoints {args.min_keypoints}: expected at least 64")
    if not 0 <= args.init_step < args.steps:
        raise SystemExit(f"--init-step {args.init_step}: expected 0 <= it < --steps ({args.steps})")

    torch.set_num_threads(args.threads)
    os.makedirs(args.run, exist_ok=True)
    ckpt_path = os.path.join(args.run, "checkpoint.pt")
    torch.manual_seed(args.seed)
    model = build_model(args.stages)
    if not 0 <= args.train_from_stage < args.stages:
        raise SystemExit(f"--train-from-stage {args.train_from_stage}: expected 0 <= it < --stages ({args.stages})")
    frozen = frozen_modules(model, args.train_from_stage)
    for mod in frozen:
        mod.requires_grad_(False)
    opt = torch.optim.Adam([p for p in model.parameters() if p.requires_grad], lr=args.lr)
    step = 0
    rng = np.random.default_rng(args.seed)
    if os.path.exists(ckpt_path):
        ck = torch.load(ckpt_path, weights_only=False)
        model.load_state_dict(ck["model"])
        opt.load_state_dict(ck["optimizer"])
        step = ck["step"]
        rng.bit_generator.state = ck["rng"]
        torch.set_rng_state(ck["torch_rng"])
        dropped = trim_loss_log(os.path.join(args.run, "loss.csv"), step)
        print(f"resumed at step {step}" + (f" ({dropped} loss rows after it dropped)" if dropped else ""), flush=True)
    elif args.init:
        from safetensors.torch import load_file

        state = load_file(args.init)
        own = model.state_dict()
        missing = sorted(set(own) - set(state))
        if missing:
            raise SystemExit(f"{args.init} lacks {missing[:5]}...: not a model of this configuration")
        model.load_state_dict({k: state[k].to(own[k].dtype) for k in own})
        step = args.init_step
        print(f"initialised from {args.init} at step {step} (optimiser state starts fresh)", flush=True)
    else:
        descriptor_init(model, args.init_gain, args.init_dustbin)
        print(f"descriptor initialisation: gain {args.init_gain}, dustbin {args.init_dustbin}", flush=True)

    def lr_at(s):
        s -= args.init_step
        if s < args.warmup:
            return args.lr * (s + 1) / args.warmup
        frac = (s - args.warmup) / max(1, args.steps - args.init_step - args.warmup)
        return args.lr * (args.lr_final / args.lr) ** frac

    def usable_or_exit(data):
        pairs = usable_pairs(data, args.min_keypoints)
        if not len(pairs):
            raise SystemExit(f"no pair in {args.data} has {args.min_keypoints or data['kpts0'].shape[1]} keypoints "
                             "in both images (see --min-keypoints)")
        return pairs

    data, nshards = load_shards(args.data)
    usable = usable_or_exit(data)
    size = data["size"]
    print(f"{len(data['H'])} pairs from {nshards} shards, size {size}", flush=True)
    log = open(os.path.join(args.run, "loss.csv"), "a", newline="")
    writer = csv.writer(log)
    last_ckpt = time.time()
    t0, seen, run_loss, run_n = time.time(), 0, 0.0, 0
    model.train()
    for mod in frozen:
        mod.eval()
    while step < args.steps:
        if step % 100 == 0:  # pick up shards the dataset builder added meanwhile
            fresh = len(glob.glob(os.path.join(args.data, "shard_*.npz")))
            if fresh > nshards:
                data, nshards = load_shards(args.data)
                usable = usable_or_exit(data)
                print(f"reloaded: {len(data['H'])} pairs from {nshards} shards", flush=True)
        idx = usable[rng.integers(len(usable), size=args.batch)]
        swap = rng.random(args.batch) < 0.5
        inp, k = batch_inputs(data, idx, swap)
        if k < 64:
            continue
        for g in opt.param_groups:
            g["lr"] = lr_at(step)
        log_p = model(inp["kpts"][0], inp["kpts"][1], inp["side"][0], inp["side"][1], inp["desc"][0],
                      inp["desc"][1], size, size)
        losses, matched = [], 0
        for b in range(args.batch):
            gt0, gt1 = ground_truth(inp["kpts"][0][b].double(), inp["kpts"][1][b].double(), inp["h"][b],
                                    args.positive_threshold, args.negative_threshold)
            matched += int((gt0 >= 0).sum())
            losses.append(nll(log_p[b], gt0, gt1))
        loss = torch.stack(losses).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        gnorm = float(torch.nn.utils.clip_grad_norm_(model.parameters(), 10.0))
        opt.step()
        step += 1
        seen += args.batch
        run_loss += float(loss.detach())
        run_n += 1
        if step % 25 == 0:
            el = time.time() - t0
            writer.writerow([step, f"{run_loss / run_n:.5f}", f"{lr_at(step):.3g}", f"{gnorm:.3f}", k,
                             matched // args.batch, f"{seen / el * 3600:.0f}"])
            log.flush()
            print(f"step {step} loss {run_loss / run_n:.4f} lr {lr_at(step):.2e} |g| {gnorm:.2f} k {k} "
                  f"matched/pair {matched // args.batch} pairs/h {seen / el * 3600:.0f}", flush=True)
            run_loss, run_n = 0.0, 0
        if time.time() - last_ckpt > args.checkpoint_minutes * 60 or step == args.steps:
            save_checkpoint(ckpt_path, model, opt, step, rng.bit_generator.state,
                            {"torch_rng": torch.get_rng_state(), "args": vars(args)})
            if args.snapshots:
                snap = os.path.join(args.run, f"snap_{step}.pt")
                shutil.copyfile(ckpt_path, snap + ".tmp")
                os.replace(snap + ".tmp", snap)
            last_ckpt = time.time()
    log.close()


if __name__ == "__main__":
    main()
