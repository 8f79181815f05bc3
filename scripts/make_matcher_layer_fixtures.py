#!/usr/bin/env python3
"""Generate the per-layer golden fixtures of the matcher (fixtures/matcher_layers/**).

Usage (reference environment, see scripts/requirements.txt; torch, numpy and safetensors suffice):

    $REFENV/bin/python scripts/make_matcher_layer_fixtures.py

The whole-matcher goldens (scripts/make_matcher_fixtures.py) say *that* a case differs; these say
*where*.  Every layer is run through the PyTorch reference (scripts/openglue_reference.py) on its
own, and its inputs and outputs are stored, so a Rust test can feed a layer exactly what PyTorch fed
it.  The layers are composed here from the reference's own modules, and each composition is asserted
bit-identical to the reference's whole forward pass (``scores`` and ``forward``), so the stored
intermediates are the ones the whole-matcher fixtures are built from.

Tensors are stored without the batch dimension, channel-major like the Rust matrices: per-point
activations (C, N), scores (M, N), log assignments (M+1, N+1).  Each output is stored twice:

    <name>        f32: the f32 reference layer on the stored f32 inputs
    <name>_f64    f64: the f64 reference layer on the same inputs widened to f64 (for the
                  positional encoder, on the f64 encoder input, which the f64 reference computes
                  from the features, as the f64 matcher does)

so a Rust f32 layer is compared with PyTorch's f32 run and a Rust f64 layer with PyTorch's f64 run,
each on identical inputs, with no error carried over from an earlier layer.

Case folders:

* model cases (one per attention kind, plus one more softmax case; the five cover every side-info
  method): a one-stage matcher (a self layer and a cross layer), D = 32, and the layers of one pair.
      model.safetensors          state dict, OpenGlue key names (as fixtures/matcher/*)
      features0/1.safetensors    features files (as fixtures/matcher/*)
      positional.safetensors     encoder_input{0,1} (2+1+S, N) = [normalised xy; response; geometry]
                                 (f32 and _f64, both outputs of the features), pe{0,1} (D, N)
      attention.safetensors      the cross layer's attention of image 0 to image 1: q (D, M),
                                 k, v (D, N) after the input projections -> out (D, M) before
                                 out_proj; FAVOR kinds also projection_matrix (K, D/H), the layer's
                                 fixed random features
      gnn_self.safetensors       x{0,1} = descriptors + pe -> y{0,1} (self layer on each image)
      gnn_cross.safetensors      x{0,1} (self layer's outputs) -> y{0,1}; y1 attends to the
                                 updated y0, as OpenGlue's cross layer
      gnn.safetensors            x{0,1} (as gnn_self) -> y{0,1} through the whole GNN
      projection.safetensors     g{0,1} (GNN outputs), local{0,1} (descriptors, (D, N)) ->
                                 p{0,1} = linear_proj + residual mix; scores (M, N) = p0^T p1 / sqrt(D)
                                 from the stored f32 p{0,1}
      sinkhorn.safetensors       scores (M, N), dustbin () -> log_assignment (M+1, N+1)
      case.json                  kind "model", config (the Rust MatcherConfig as JSON), seed, m, n
* attention cases: attention.safetensors alone, random q, k, v: more queries than one softmax
  tile (128), and FAVOR with a feature count other than 2 * D/H; case.json: kind, attention, heads.
* sinkhorn cases: sinkhorn.safetensors alone: other iteration counts and regularisations, wide
  score ranges, empty and single-keypoint sets; case.json: kind, iters, reg.
"""
from __future__ import annotations

import copy
import json
import shutil
import sys
import zlib
from pathlib import Path

import torch
from safetensors.torch import save_file

sys.path.insert(0, str(Path(__file__).resolve().parent))
from openglue_reference import (FavorKernelAttention, OpenGlueReference,  # noqa: E402
                                elu_linear_heads, sinkhorn_log_assignment, softmax_heads)
from make_matcher_fixtures import case, make_features, randomize_model  # noqa: E402

REPO = Path(__file__).resolve().parent.parent
OUT_DIR = REPO / "fixtures" / "matcher_layers"
SIZE_LIMIT = 3_000_000
SINKHORN_ITERS, SINKHORN_REG = 20, 1.0

# (name, attention, heads, use_offset, residual, side info, log_response, m, n).  m + 1 > 32 rows in
# most cases, so the Rust Sinkhorn's 32-row work units are exercised more than once.
MODEL_CASES = [
    case("softmax_h2_scale_rotation", "softmax", 2, False, True, "scale_rotation", False, 1, 32, (16, 32), 37, 29),
    case("linear_h4_offset_affine", "linear", 4, True, False, "affine", False, 1, 32, (16, 32), 34, 41),
    case("favor_relu_h1_rotation_logresp", "favor_relu", 1, False, True, "rotation", True, 1, 32, (16, 32), 33, 26),
    case("favor_softmax_h2_offset_scale", "favor_softmax", 2, True, True, "scale", False, 1, 32, (16, 32), 28, 35),
    case("softmax_h4_offset_none_logresp", "softmax", 4, True, False, "none", True, 1, 32, (32,), 21, 40),
]

# (name, attention, heads, dim, queries, keys, FAVOR feature count or None for 2 * dim / heads)
ATTENTION_CASES = [
    ("attention_softmax_h2_tiles", "softmax", 2, 32, 150, 70, None),
    ("attention_linear_h1", "linear", 1, 16, 23, 31, None),
    ("attention_favor_relu_h4_k24", "favor_relu", 4, 32, 27, 19, 24),
    ("attention_favor_softmax_h4_k12", "favor_softmax", 4, 32, 19, 27, 12),
]

# (name, m, n, score std, dustbin, iters, reg)
SINKHORN_CASES = [
    ("sinkhorn_reg0p5_iters7", 9, 6, 2.0, -0.3, 7, 0.5),
    ("sinkhorn_wide_range", 40, 70, 25.0, 1.5, 20, 1.0),
    ("sinkhorn_m1_n1", 1, 1, 1.0, 0.7, 20, 1.0),
    ("sinkhorn_m1_n9", 1, 9, 3.0, 0.2, 20, 1.0),
    ("sinkhorn_empty_m0_n4", 0, 4, 1.0, 1.0, 20, 1.0),
    ("sinkhorn_empty_m3_n0", 3, 0, 1.0, 1.0, 20, 1.0),
    ("sinkhorn_empty_m0_n0", 0, 0, 1.0, 1.0, 20, 1.0),
]


def seed_of(name: str) -> int:
    return zlib.crc32(name.encode()) & 0x7FFFFFFF


def unbatch(t: torch.Tensor) -> torch.Tensor:
    assert t.shape[0] == 1, t.shape
    return t[0].detach().clone().contiguous()


def with_f64(out: dict, name: str, t32: torch.Tensor, t64: torch.Tensor):
    assert t32.dtype == torch.float32 and t64.dtype == torch.float64, (name, t32.dtype, t64.dtype)
    out[name] = unbatch(t32)
    out[f"{name}_f64"] = unbatch(t64)


def rust_config(cfg) -> dict:
    """The Rust MatcherConfig (serde field names) of a case."""
    return {"descriptor_dim": cfg["descriptor_dim"], "num_stages": cfg["num_stages"], "num_heads": cfg["heads"],
            "attention": cfg["attention"], "use_offset": cfg["use_offset"], "residual": cfg["residual"],
            "side_info": cfg["side_info_method"], "encoder_hidden": list(cfg["encoder_hidden"]),
            "log_response": cfg["log_response"], "sinkhorn_iters": SINKHORN_ITERS,
            "sinkhorn_reg": SINKHORN_REG, "match_threshold": 0.2}


# ----------------------------------------------------------------------------------------------
# the reference's forward pass, one layer at a time
# ----------------------------------------------------------------------------------------------
def encoder_input(model: OpenGlueReference, feats):
    """(1, 2+1+S, N), the positional encoder's input, as KeypointEncoder.forward builds it."""
    kpts, side, _, size = model.inputs(feats)
    kn = model.normalise_keypoints(kpts, size)
    x = torch.cat([kn, side], dim=-1).transpose(1, 2)
    assert torch.equal(model.positional_encoding.encoder(x), model.positional_encoding(kn, side))
    return x


def attend(mha, q, k, v):
    """HeadedAttention.forward between the input projections and out_proj: (B, D, N) messages."""
    b = q.shape[0]
    heads = (t.view(b, mha.heads, mha.head_dim, -1) for t in (q, k, v))
    return attention_of_heads(mha.kind, mha.attention_func, *heads).reshape(b, mha.heads * mha.head_dim, -1)


def attention_of_heads(kind, favor, q, k, v):
    if kind == "softmax":
        return softmax_heads(q, k, v)
    if kind == "linear":
        return elu_linear_heads(q, k, v)
    return favor(q, k, v)


def projection(model: OpenGlueReference, g, local):
    """linear_proj and the residual mix, as OpenGlueReference.scores does them."""
    p = model.linear_proj(g)
    if model.residual:
        a = torch.sigmoid(model.mix_coefs)
        p = a * p + (1.0 - a) * local
    return p


def scores_of(model: OpenGlueReference, p0, p1):
    return torch.matmul(p0.transpose(1, 2), p1) * model.descriptor_dim ** -0.5


@torch.no_grad()
def model_case(cfg, folder: Path):
    seed = seed_of(cfg["name"])
    gen = torch.Generator().manual_seed(seed)
    m32 = OpenGlueReference.from_config(cfg, generator=gen)
    randomize_model(m32, gen)
    m32 = m32.float().eval()
    m64 = copy.deepcopy(m32).double().eval()
    f0, f1, _ = make_features(seed, cfg["m"], cfg["n"], cfg["descriptor_dim"], cfg["side_info_method"])
    (k0, s0, d0, size0), (k1, s1, d1, size1) = m32.inputs(f0), m32.inputs(f1)
    whole = (k0, k1, s0, s1, d0, d1, size0, size1)  # the arguments of the reference's forward
    l0, l1 = d0.transpose(1, 2), d1.transpose(1, 2)
    w = torch.Tensor.double  # an f32 input widened for the f64 layer

    files = {}
    pos = {}
    enc32 = [encoder_input(m32, f) for f in (f0, f1)]
    enc64 = [encoder_input(m64, f) for f in (f0, f1)]
    pe = []
    for i in (0, 1):
        with_f64(pos, f"encoder_input{i}", enc32[i], enc64[i])
        pe.append(m32.positional_encoding.encoder(enc32[i]))
        with_f64(pos, f"pe{i}", pe[i], m64.positional_encoding.encoder(enc64[i]))
    files["positional"] = pos

    x0, x1 = l0 + pe[0], l1 + pe[1]
    self_layer, cross_layer = m32.attention_gnn.layers
    self64, cross64 = m64.attention_gnn.layers
    assert not self_layer.cross and cross_layer.cross
    y0, y1 = self_layer(x0, x1)
    gs = {"x0": unbatch(x0), "x1": unbatch(x1)}
    o0, o1 = self64(w(x0), w(x1))
    with_f64(gs, "y0", y0, o0)
    with_f64(gs, "y1", y1, o1)
    files["gnn_self"] = gs

    c0, c1 = cross_layer(y0, y1)
    gc = {"x0": unbatch(y0), "x1": unbatch(y1)}
    o0, o1 = cross64(w(y0), w(y1))
    with_f64(gc, "y0", c0, o0)
    with_f64(gc, "y1", c1, o1)
    files["gnn_cross"] = gc

    g0, g1 = m32.attention_gnn(x0, x1)
    assert torch.equal(g0, c0) and torch.equal(g1, c1)
    gg = {"x0": unbatch(x0), "x1": unbatch(x1)}
    o0, o1 = m64.attention_gnn(w(x0), w(x1))
    with_f64(gg, "y0", g0, o0)
    with_f64(gg, "y1", g1, o1)
    files["gnn"] = gg

    mha, mha64 = cross_layer.module.mha, cross64.module.mha
    q, k, v = mha.in_proj_q(y0), mha.in_proj_k(y1), mha.in_proj_v(y1)
    msg = attend(mha, q, k, v)
    assert torch.equal(mha.out_proj(msg), mha(y0, y1))
    att = {"q": unbatch(q), "k": unbatch(k), "v": unbatch(v)}
    with_f64(att, "out", msg, attend(mha64, w(q), w(k), w(v)))
    if mha.attention_func is not None:
        att["projection_matrix"] = mha.attention_func.projection_matrix.detach().clone().contiguous()
    files["attention"] = att

    p0, p1 = projection(m32, g0, l0), projection(m32, g1, l1)
    s = scores_of(m32, p0, p1)
    assert torch.equal(s, m32.scores(*whole))
    pr = {"g0": unbatch(g0), "g1": unbatch(g1), "local0": unbatch(l0), "local1": unbatch(l1)}
    with_f64(pr, "p0", p0, projection(m64, w(g0), w(l0)))
    with_f64(pr, "p1", p1, projection(m64, w(g1), w(l1)))
    with_f64(pr, "scores", s, scores_of(m64, w(p0), w(p1)))
    files["projection"] = pr

    la = sinkhorn_log_assignment(s, m32.dustbin_score, SINKHORN_ITERS, SINKHORN_REG)
    assert torch.equal(la, m32(*whole))
    sk = {"scores": unbatch(s), "dustbin": m32.dustbin_score.detach().clone()}
    with_f64(sk, "log_assignment", la,
             sinkhorn_log_assignment(w(s), m64.dustbin_score, SINKHORN_ITERS, SINKHORN_REG))
    files["sinkhorn"] = sk

    # the f64 chain, layer by layer, is the f64 matcher: guards the composition above in f64 too
    (k0d, s0d, d0d, size0), (k1d, s1d, d1d, size1) = m64.inputs(f0), m64.inputs(f1)
    l0d, l1d = d0d.transpose(1, 2), d1d.transpose(1, 2)
    pe64 = [m64.positional_encoding.encoder(e) for e in enc64]
    h0, h1 = m64.attention_gnn(l0d + pe64[0], l1d + pe64[1])
    s64 = scores_of(m64, projection(m64, h0, l0d), projection(m64, h1, l1d))
    assert torch.equal(s64, m64.scores(k0d, k1d, s0d, s1d, d0d, d1d, size0, size1))

    folder.mkdir(parents=True)
    save_file({k_: t.detach().clone().contiguous() for k_, t in m32.state_dict().items()},
              str(folder / "model.safetensors"))
    save_file(f0, str(folder / "features0.safetensors"))
    save_file(f1, str(folder / "features1.safetensors"))
    for layer, tensors in files.items():
        save_file(tensors, str(folder / f"{layer}.safetensors"))
    meta = {"kind": "model", "config": rust_config(cfg), "seed": seed, "m": cfg["m"], "n": cfg["n"]}
    (folder / "case.json").write_text(json.dumps(meta, indent=2) + "\n")
    gap = {f"{layer}.{key}": (t.double() - files[layer][f"{key}_f64"]).abs().max().item()
           for layer, key in (("projection", "scores"), ("sinkhorn", "log_assignment"))
           for t in [files[layer][key]]}
    return f"{cfg['name']:<36} M={cfg['m']:<3} N={cfg['n']:<3} PyTorch max|f32 - f64|: " + \
        ", ".join(f"{k_} {v_:.1e}" for k_, v_ in gap.items())


@torch.no_grad()
def attention_case(name, kind, heads, dim, nq, nk, feats, folder: Path):
    seed = seed_of(name)
    gen = torch.Generator().manual_seed(seed)
    dh = dim // heads
    favor = None
    if kind.startswith("favor_"):
        favor = FavorKernelAttention(dh, kind[len("favor_"):], num_features=feats, generator=gen).float()
    # q and k share a random direction, so softmax weights are far from uniform
    common = torch.randn(1, dim, 1, generator=gen, dtype=torch.float64)
    q = (1.2 * torch.randn(1, dim, nq, generator=gen, dtype=torch.float64) + common).float()
    k = (1.2 * torch.randn(1, dim, nk, generator=gen, dtype=torch.float64) + common).float()
    v = torch.randn(1, dim, nk, generator=gen, dtype=torch.float64).float()

    def run(f, q_, k_, v_):
        hq, hk, hv = (t.view(1, heads, dh, -1) for t in (q_, k_, v_))
        return attention_of_heads(kind, f, hq, hk, hv).reshape(1, dim, -1)

    att = {"q": unbatch(q), "k": unbatch(k), "v": unbatch(v)}
    with_f64(att, "out", run(favor, q, k, v),
             run(copy.deepcopy(favor).double() if favor is not None else None, q.double(), k.double(), v.double()))
    if favor is not None:
        att["projection_matrix"] = favor.projection_matrix.detach().clone().contiguous()
    folder.mkdir(parents=True)
    save_file(att, str(folder / "attention.safetensors"))
    meta = {"kind": "attention", "attention": kind, "heads": heads, "seed": seed}
    (folder / "case.json").write_text(json.dumps(meta, indent=2) + "\n")
    return f"{name:<36} D={dim} H={heads} N={nq} M={nk}" + (f" K={favor.projection_matrix.shape[0]}" if favor else "")


@torch.no_grad()
def sinkhorn_case(name, m, n, std, dustbin, iters, reg, folder: Path):
    seed = seed_of(name)
    gen = torch.Generator().manual_seed(seed)
    s = (std * torch.randn(1, m, n, generator=gen, dtype=torch.float64)).float()
    bin32 = torch.tensor(dustbin, dtype=torch.float32)
    sk = {"scores": unbatch(s), "dustbin": bin32}
    with_f64(sk, "log_assignment", sinkhorn_log_assignment(s, bin32, iters, reg),
             sinkhorn_log_assignment(s.double(), bin32.double(), iters, reg))
    folder.mkdir(parents=True)
    save_file(sk, str(folder / "sinkhorn.safetensors"))
    meta = {"kind": "sinkhorn", "iters": iters, "reg": reg, "seed": seed}
    (folder / "case.json").write_text(json.dumps(meta, indent=2) + "\n")
    return f"{name:<36} M={m} N={n} iters={iters} reg={reg}"


def main():
    torch.set_num_threads(1)
    torch.use_deterministic_algorithms(True)
    if OUT_DIR.exists():
        shutil.rmtree(OUT_DIR)
    OUT_DIR.mkdir(parents=True)
    for cfg in MODEL_CASES:
        print(model_case(cfg, OUT_DIR / cfg["name"]))
    for name, *args in ATTENTION_CASES:
        print(attention_case(name, *args, OUT_DIR / name))
    for name, *args in SINKHORN_CASES:
        print(sinkhorn_case(name, *args, OUT_DIR / name))
    sizes = sorted(((f.stat().st_size, f.relative_to(OUT_DIR)) for f in OUT_DIR.rglob("*") if f.is_file()),
                   reverse=True)
    total = sum(sz for sz, _ in sizes)
    print(f"\n{len(sizes)} files, {total} bytes = {total / 2**20:.2f} MiB; largest: "
          + ", ".join(f"{p} {sz // 1024} KiB" for sz, p in sizes[:3]))
    assert total <= SIZE_LIMIT, f"fixtures/matcher_layers exceeds {SIZE_LIMIT} bytes"


if __name__ == "__main__":
    main()
