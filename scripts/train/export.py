"""Export a training checkpoint as the shipped model: state dict -> .pth -> `openglue convert` -> safetensors.

    python scripts/train/export.py --run $WORK/run1 --binary target/release/openglue \
        --output fixtures/models/default.safetensors

Also writes ``<output stem>.loss.csv`` (the run's loss curve up to the exported checkpoint's step, one row per step; a run warm-started
from another run's checkpoint carries that run's rows at the head of its ``loss.csv``) next to the model, and prints
the training step.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import tempfile

import torch


def set_match_threshold(path: str, threshold: float) -> None:
    """Rewrite the stored config (safetensors metadata key ``openglue_config``) with a new match threshold.

    Only the JSON header is rewritten, with its keys in the order `openglue convert` wrote them, and the tensor
    bytes are copied unchanged, so the same checkpoint always exports to the same bytes (the weights hash that
    `openglue match` reports). Re-saving through ``safetensors.save_file`` would reorder the metadata keys from
    one process to the next."""
    with open(path, "rb") as f:
        blob = f.read()
    n = int.from_bytes(blob[:8], "little")
    header = json.loads(blob[8:8 + n])
    cfg = json.loads(header["__metadata__"]["openglue_config"])
    cfg["match_threshold"] = threshold
    header["__metadata__"]["openglue_config"] = json.dumps(cfg)
    text = json.dumps(header, separators=(",", ":")).encode()
    text += b" " * (-len(text) % 8)  # the format pads the header with spaces to 8-byte alignment
    with open(path, "wb") as f:
        f.write(len(text).to_bytes(8, "little") + text + blob[8 + n:])


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--run", required=True)
    ap.add_argument("--checkpoint", default="checkpoint.pt", help="checkpoint file inside --run (e.g. a snapshot)")
    ap.add_argument("--binary", default="target/release/openglue")
    ap.add_argument("--output", default="fixtures/models/default.safetensors")
    ap.add_argument("--match-threshold", type=float, default=None,
                    help="store this confidence threshold in the model's config (the default for `openglue match`)")
    args = ap.parse_args()
    ck = torch.load(os.path.join(args.run, args.checkpoint), weights_only=False)
    with tempfile.TemporaryDirectory() as tmp:
        pth = os.path.join(tmp, "model.pth")
        torch.save({k: v.detach().float() if v.is_floating_point() else v for k, v in ck["model"].items()}, pth)
        out_tmp = os.path.join(tmp, "model.safetensors")
        subprocess.run([args.binary, "convert", pth, "--attention", "softmax", "--heads", "4", "--output", out_tmp],
                       check=True)
        if args.match_threshold is not None:
            set_match_threshold(out_tmp, args.match_threshold)
        shutil.copyfile(out_tmp, args.output + ".tmp")
        os.replace(args.output + ".tmp", args.output)
    stem = os.path.splitext(args.output)[0]
    with open(os.path.join(args.run, "loss.csv")) as src:
        rows = [line.rstrip("\r\n") for line in src if int(line.split(",")[0]) <= ck["step"]]
    # A step logged twice is a resume's: the earlier row is the lost attempt's (train.py trims those since session
    # 22; older logs still hold them), the later one is on the path to the exported weights.
    last = {row.split(",")[0]: i for i, row in enumerate(rows)}
    with open(stem + ".loss.csv", "w") as dst:
        dst.writelines(row + "\n" for i, row in enumerate(rows) if last[row.split(",")[0]] == i)
    plot_loss(stem + ".loss.csv", stem + ".loss.png")
    print(f"exported step {ck['step']} to {args.output}")


def plot_loss(csv_path: str, png_path: str) -> None:
    """The loss curve (loss.csv: step, mean loss of the last 25 steps, lr, |grad|, k, matched/pair, pairs/h)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    rows = np.loadtxt(csv_path, delimiter=",", usecols=(0, 1))
    rows = rows.reshape(-1, 2)
    fig, ax = plt.subplots(figsize=(6, 3.2), dpi=100)
    ax.plot(rows[:, 0], rows[:, 1], lw=1)
    ax.set_xlabel("step (batch of 4 pairs)")
    ax.set_ylabel("training NLL (mean of 25 steps)")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(png_path)
    plt.close(fig)


if __name__ == "__main__":
    main()
