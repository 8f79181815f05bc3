#!/usr/bin/env python3
"""PyTorch peer benchmark for the OpenGlue matcher forward pass (CPU, 2 threads).

    $REFENV/bin/python scripts/bench_pytorch.py --openglue-src $OPENGLUE_SRC

Times the UPSTREAM OpenGlue ``models.superglue.superglue.SuperGlue`` module (imported from
--openglue-src).  Without that checkout the independent reference in openglue_reference.py is
timed instead; the ``impl`` field says which ("pytorch-openglue" or "pytorch-reference").

Configurations: D=128, 9 stages, 4 heads, softmax attention, residual, scale_rotation side info
(side info = response + 3), encoder [32, 64, 128], N = M in {512, 1024, 2048}; plus D=256 at
N = M in {1024, 2048}.  Eval mode, torch.no_grad, torch.set_num_threads(2), random inputs and
weights; 1 warm-up forward then the median of 3 timed forwards.  Each configuration runs in its own
subprocess so that peak RSS (ru_maxrss) is clean; ``rss_after_setup_mb`` is the resident set after
model and input creation and ``peak_rss_delta_mb`` = peak - that.

A numpy sgemm figure (4096 x 4096 float32 matmul, 2 threads, median of 5 after 1 warm-up) is
measured in a subprocess with OPENBLAS_CORETYPE and OPENBLAS_L2_SIZE removed from the environment;
a torch.matmul figure (torch's own BLAS, same size and threads) is printed as well.

FLOP count (analytic, identical for the Rust implementation; multiply-add = 2 FLOP; biases, BN,
ReLU, softmax exps, normalisations and Sinkhorn are ignored).  With M keypoints in image 0, N in
image 1, descriptor dim D, encoder widths w_0 = 2 + S, w_1..w_k = hidden, w_{k+1} = D
(S = side-info size incl. response), L = 2 * num_stages attention layers:

    attention layer, image with Nq queries attending to Nkv keys/values:
        projections   2*D^2*(Nq + Nkv + Nkv + Nq)          (q, k, v, out; = 4*2*D^2*N when Nq = Nkv = N)
        attention     2*2*Nq*Nkv*D                         (Q K^T and A V)
        FFN           2*(2D*2D + 2D*D)*Nq                  (Conv 2D->2D, Conv 2D->D)
      each layer processes both images: (Nq, Nkv) = (M, M), (N, N) for self, (M, N), (N, M) for cross
    positional encoder   2*(M + N)*sum_i w_i*w_{i+1}
    linear_proj          2*D^2*(M + N)
    final scores         2*M*N*D

    GFLOP = [sum over L layers and both images + encoder + linear_proj + scores] / 1e9
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
SIDE_INFO_SIZE = 4  # response + scale_rotation (log-scale, sin, cos)
HIDDEN = [32, 64, 128]
STAGES = 9
HEADS = 4
CONFIGS = [(128, 512), (128, 1024), (128, 2048), (256, 1024), (256, 2048)]


def gflop(d, m, n, stages=STAGES, hidden=HIDDEN, side=SIDE_INFO_SIZE):
    def layer(nq, nkv):
        return 2 * d * d * (2 * nq + 2 * nkv) + 4 * nq * nkv * d + 2 * (4 * d * d + 2 * d * d) * nq

    total = 0
    for l in range(2 * stages):
        if l % 2 == 0:
            total += layer(m, m) + layer(n, n)
        else:
            total += layer(m, n) + layer(n, m)
    widths = [2 + side] + list(hidden) + [d]
    total += 2 * (m + n) * sum(a * b for a, b in zip(widths[:-1], widths[1:]))
    total += 2 * d * d * (m + n)
    total += 2 * m * n * d
    return total / 1e9


def current_rss_mb():
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    return float("nan")


def peak_rss_mb():
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: KiB


def import_upstream(src):
    sys.path.insert(0, str(Path(src).resolve()))
    from models.superglue.superglue import SuperGlue  # noqa: E402
    return SuperGlue


def worker(args):
    import torch
    torch.set_num_threads(2)
    torch.manual_seed(0)
    d, n = args.dim, args.n
    m = n
    w, h = 1024, 768
    impl = "pytorch-reference"
    if args.openglue_src and Path(args.openglue_src, "models", "superglue", "superglue.py").exists():
        SuperGlue = import_upstream(args.openglue_src)
        conf = {
            "descriptor_dim": d,
            "positional_encoding": {"output_size": d, "side_info_size": SIDE_INFO_SIZE,
                                    "hidden_layers_sizes": HIDDEN, "encoder_name": "FeedForwardNet"},
            "attention_gnn": {"num_stages": STAGES, "embed_dim": d, "num_heads": HEADS,
                              "attention": "softmax", "use_offset": False},
            "dustbin_score_init": 1.0, "otp": {"num_iters": 20, "reg": 1.0}, "residual": True,
        }
        model = SuperGlue(conf).eval()
        impl = "pytorch-openglue"
    else:
        sys.path.insert(0, str(HERE))
        from openglue_reference import OpenGlueReference
        model = OpenGlueReference(descriptor_dim=d, heads=HEADS, num_stages=STAGES, attention="softmax",
                                  residual=True, side_info_method="scale_rotation",
                                  encoder_hidden=HIDDEN).eval()

    def inputs(k):
        kp = torch.rand(1, k, 2) * torch.tensor([w - 1.0, h - 1.0])
        side = torch.cat([torch.rand(1, k, 1) * 0.09 + 0.01, torch.randn(1, k, 1) + 2.0,
                          torch.nn.functional.normalize(torch.randn(1, k, 2), dim=-1)], dim=-1)
        return kp, side, torch.randn(1, k, d)

    k0, s0, d0 = inputs(m)
    k1, s1, d1 = inputs(n)
    if impl == "pytorch-openglue":
        data = {"keypoints0": k0, "keypoints1": k1, "local_descriptors0": d0, "local_descriptors1": d1,
                "side_info0": s0, "side_info1": s1, "image0_size": [w, h], "image1_size": [w, h]}

        def fwd():
            return model(data)["scores"]
    else:
        def fwd():
            return model(k0, k1, s0, s1, d0, d1, (w, h), (w, h))

    rss_setup = current_rss_mb()
    times = []
    with torch.no_grad():
        out = fwd()  # warm-up
        assert out.shape == (1, m + 1, n + 1)
        for _ in range(3):
            t0 = time.perf_counter()
            out = fwd()
            times.append(time.perf_counter() - t0)
    sec = statistics.median(times)
    gf = gflop(d, m, n)
    peak = peak_rss_mb()
    print(json.dumps({"impl": impl, "D": d, "N": n, "M": m, "stages": STAGES, "heads": HEADS,
                      "threads": torch.get_num_threads(), "seconds": round(sec, 4),
                      "runs_s": [round(t, 4) for t in times], "min_s": round(min(times), 4), "gflop": round(gf, 3),
                      "gflops_rate": round(gf / sec, 2), "peak_rss_mb": round(peak, 1),
                      "rss_after_setup_mb": round(rss_setup, 1),
                      "peak_rss_delta_mb": round(peak - rss_setup, 1),
                      "loadavg_1m_after": round(os.getloadavg()[0], 2)}), flush=True)


def sgemm_worker(args):
    import numpy as np
    size = 4096
    info = None
    try:
        import threadpoolctl
        info = threadpoolctl.threadpool_info()
    except Exception:  # noqa: BLE001
        info = "threadpoolctl not installed"
    rng = np.random.default_rng(0)
    a = rng.standard_normal((size, size), dtype=np.float32)
    b = rng.standard_normal((size, size), dtype=np.float32)
    a @ b
    times = []
    for _ in range(5):
        t0 = time.perf_counter()
        a @ b
        times.append(time.perf_counter() - t0)
    sec = statistics.median(times)
    gf = 2 * size ** 3 / 1e9
    blas = None
    try:
        blas = np.show_config(mode="dicts")["Build Dependencies"]["blas"]
        blas = f"{blas.get('name')} {blas.get('version')}"
    except Exception:  # noqa: BLE001
        pass
    print(json.dumps({"impl": "numpy-sgemm", "n": size, "threads": 2, "seconds": round(sec, 4),
                      "gflop": round(gf, 3), "gflops_rate": round(gf / sec, 2), "blas": blas,
                      "OPENBLAS_CORETYPE": os.environ.get("OPENBLAS_CORETYPE"),
                      "OPENBLAS_L2_SIZE": os.environ.get("OPENBLAS_L2_SIZE"),
                      "threadpoolctl": info}), flush=True)
    import torch
    torch.set_num_threads(2)
    ta, tb = torch.from_numpy(a), torch.from_numpy(b)
    ta @ tb
    times = []
    for _ in range(5):
        t0 = time.perf_counter()
        ta @ tb
        times.append(time.perf_counter() - t0)
    sec = statistics.median(times)
    print(json.dumps({"impl": "torch-sgemm", "n": size, "threads": torch.get_num_threads(),
                      "seconds": round(sec, 4), "gflop": round(gf, 3), "gflops_rate": round(gf / sec, 2),
                      "blas": "torch BLAS (" + ("mkl" if torch.backends.mkl.is_available() else "other") + ")"}),
          flush=True)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--openglue-src", default=None, help="extracted OpenGlue checkout (upstream module is timed)")
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--sgemm-worker", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--dim", type=int, default=128)
    ap.add_argument("--n", type=int, default=512)
    ap.add_argument("--only", default=None, help="comma list of D:N to run, e.g. 128:512,256:2048")
    ap.add_argument("--no-sgemm", action="store_true")
    args = ap.parse_args()
    if args.worker:
        return worker(args)
    if args.sgemm_worker:
        return sgemm_worker(args)

    src = args.openglue_src
    if not (src and Path(src, "models", "superglue", "superglue.py").exists()):
        print(f"# upstream OpenGlue not found at {src!r}: timing the reference re-implementation", flush=True)
        src = None
    else:
        print(f"# timing upstream OpenGlue SuperGlue from {src}", flush=True)
    env_note = {k: os.environ.get(k) for k in ("OPENBLAS_CORETYPE", "OPENBLAS_L2_SIZE", "OMP_NUM_THREADS",
                                               "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")}
    print(f"# environment: {env_note}; cpus {os.cpu_count()}; loadavg {os.getloadavg()}", flush=True)
    print("# GFLOP formula: per attention layer & image 2*D^2*(2Nq+2Nkv) + 4*Nq*Nkv*D + 12*D^2*Nq; "
          "encoder 2*(M+N)*sum(w_i*w_i+1); linear_proj 2*D^2*(M+N); scores 2*M*N*D", flush=True)
    configs = CONFIGS
    if args.only:
        configs = [tuple(int(x) for x in c.split(":")) for c in args.only.split(",")]
    env = dict(os.environ, OMP_NUM_THREADS="2", MKL_NUM_THREADS="2")
    for d, n in configs:
        cmd = [sys.executable, __file__, "--worker", "--dim", str(d), "--n", str(n)]
        if src:
            cmd += ["--openglue-src", src]
        r = subprocess.run(cmd, env=env, capture_output=True, text=True)
        sys.stdout.write(r.stdout)
        if r.returncode:
            sys.stdout.write(json.dumps({"impl": "error", "D": d, "N": n, "stderr": r.stderr[-2000:]}) + "\n")
        sys.stdout.flush()
    if not args.no_sgemm:
        senv = {k: v for k, v in os.environ.items() if k not in ("OPENBLAS_CORETYPE", "OPENBLAS_L2_SIZE")}
        senv.update(OPENBLAS_NUM_THREADS="2", OMP_NUM_THREADS="2", MKL_NUM_THREADS="2")
        r = subprocess.run([sys.executable, __file__, "--sgemm-worker"], env=senv, capture_output=True, text=True)
        sys.stdout.write(r.stdout)
        if r.returncode:
            sys.stdout.write(json.dumps({"impl": "error", "what": "sgemm", "stderr": r.stderr[-2000:]}) + "\n")


if __name__ == "__main__":
    main()
