"""Deepen a trained model by appending GNN stages that start as the identity.

    python scripts/train/expand_stages.py --weights fixtures/models/default.safetensors --stages 9 \
        --output $WORK/w9init.safetensors

Each appended stage (a self layer and a cross layer) copies the attention projections, first conv and BatchNorm
of the model's last stage of the same kind, and gets a zero last conv (``fc.3``): its residual update
``x + fc(cat[x, msg])`` is then exactly ``x``, so the deepened model computes the same log assignment as the
input model (checked here on random inputs) and ``train.py --stages N --init`` fine-tunes it from there. A zero
last layer still receives gradients (its input is the first conv's activations), so the new stages train.
The output is written through `openglue convert`, as ``export.py`` writes a shipped model, with the input's
match threshold.
"""
from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile

import torch
from safetensors.torch import load_file

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
from export import set_match_threshold  # noqa: E402
from train import build_model  # noqa: E402

LAYER = re.compile(r"^attention_gnn\.layers\.(\d+)\.(.*)$")


def stored_threshold(path: str):
    with open(path, "rb") as f:
        n = int.from_bytes(f.read(8), "little")
        header = json.loads(f.read(n))
    cfg = json.loads(header.get("__metadata__", {}).get("openglue_config", "{}"))
    return cfg.get("match_threshold")


def expand(state: dict, stages: int) -> dict:
    layers = sorted({int(m.group(1)) for k in state if (m := LAYER.match(k))})
    have = len(layers) // 2
    if layers != list(range(2 * have)):
        raise SystemExit(f"GNN layer indices {layers[:4]}...: expected 0..2S-1")
    if stages <= have:
        raise SystemExit(f"--stages {stages}: the model already has {have}")
    out = dict(state)
    for new in range(2 * have, 2 * stages):
        src = 2 * have - 2 + new % 2  # the last self (even) or cross (odd) layer
        for k, v in state.items():
            m = LAYER.match(k)
            if m and int(m.group(1)) == src:
                t = v.clone()
                if m.group(2).startswith("module.fc.3."):
                    t.zero_()
                out[f"attention_gnn.layers.{new}.{m.group(2)}"] = t
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--weights", required=True, help="safetensors model (e.g. fixtures/models/default.safetensors)")
    ap.add_argument("--stages", type=int, required=True, help="stages of the deepened model")
    ap.add_argument("--output", required=True)
    ap.add_argument("--binary", default="target/release/openglue")
    args = ap.parse_args()
    state = load_file(args.weights)
    have = len({int(m.group(1)) for k in state if (m := LAYER.match(k))}) // 2
    deep = expand(state, args.stages)

    # The deepened model must give the input model's log assignment.
    small, big = build_model(have).eval(), build_model(args.stages).eval()
    small.load_state_dict({k: v.float() if v.is_floating_point() else v for k, v in state.items()})
    big.load_state_dict({k: v.float() if v.is_floating_point() else v for k, v in deep.items()})
    g = torch.Generator().manual_seed(0)
    n, size = 200, (512, 384)
    kp = [torch.rand(1, n, 2, generator=g) * torch.tensor(size, dtype=torch.float32) for _ in range(2)]
    side = [torch.randn(1, n, 4, generator=g) for _ in range(2)]
    desc = [torch.nn.functional.normalize(torch.rand(1, n, 128, generator=g), dim=-1) for _ in range(2)]
    with torch.no_grad():
        a = small(kp[0], kp[1], side[0], side[1], desc[0], desc[1], size, size)
        b = big(kp[0], kp[1], side[0], side[1], desc[0], desc[1], size, size)
    diff = float((a - b).abs().max())
    if diff > 1e-5:
        raise SystemExit(f"deepened model differs from the input by {diff}: not an identity expansion")
    print(f"{have} -> {args.stages} stages; max |log assignment difference| on random inputs {diff:.2e}")

    with tempfile.TemporaryDirectory() as tmp:
        pth = os.path.join(tmp, "model.pth")
        torch.save({k: v.float() if v.is_floating_point() else v for k, v in deep.items()}, pth)
        out_tmp = os.path.join(tmp, "model.safetensors")
        subprocess.run([args.binary, "convert", pth, "--attention", "softmax", "--heads", "4", "--output", out_tmp],
                       check=True)
        threshold = stored_threshold(args.weights)
        if threshold is not None:
            set_match_threshold(out_tmp, threshold)
        shutil.copyfile(out_tmp, args.output + ".tmp")
        os.replace(args.output + ".tmp", args.output)
    print(f"wrote {args.output}")


if __name__ == "__main__":
    main()
