#!/usr/bin/env python3
"""Generate the golden matcher fixtures (fixtures/matcher/**) and weight fixtures (fixtures/weights/*).

Usage (reference environment, see scripts/requirements.txt):

    $REFENV/bin/python scripts/make_matcher_fixtures.py --openglue-src $OPENGLUE_SRC

``--openglue-src`` (optional) points at an extracted OpenGlue checkout
(``git -C <mirror> archive HEAD | tar -x -C $OPENGLUE_SRC``); when given, every case is re-run
through upstream's own code (SuperGlue module, LAF converter, prepare_features_output and the
OpenGlueMatcher match extraction of inference.py) and the deltas are printed and asserted.

Every case folder fixtures/matcher/<case>/ holds
    model.safetensors                 state dict, OpenGlue key names (f32, num_batches_tracked int64)
    features0/1.safetensors           keypoints (N,2) f32, lafs (N,2,3) f32, responses (N,) f32,
                                      descriptors (N,D) f32, image_size (2,) int64 [W, H]
    expected.safetensors              log_assignment (M+1,N+1) f32, log_assignment_f64 (M+1,N+1) f64,
                                      matches0 (M,) i64, matching_scores0 (M,) f32,
                                      matches1 (N,) i64, matching_scores1 (N,) f32
    case.json                         configuration (see CASE_KEYS) + num_matches_f32

fixtures/weights/ holds lightning.ckpt (written by a real pytorch-lightning Trainer),
lightning_expected.safetensors (its state_dict without the ``superglue.`` prefix), state_dict.pth
(plain torch.save of the same model's state_dict) and lightning_case/ (a matcher case computed with
the model loaded from the ckpt).  fixtures/weights/torch_io/ is not touched.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import sys
import tempfile
import types
import zlib
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import save_file

sys.path.insert(0, str(Path(__file__).resolve().parent))
from openglue_reference import (OpenGlueReference, FavorKernelAttention,  # noqa: E402
                                orthogonal_random_features)

REPO = Path(__file__).resolve().parent.parent
MATCHER_DIR = REPO / "fixtures" / "matcher"
WEIGHTS_DIR = REPO / "fixtures" / "weights"
THRESHOLD = 0.2
GAP_MIN = 1e-3           # minimum best/second-best gap where a max decides a match
THRESH_MARGIN = 1e-3     # minimum |score - threshold| for mutual candidates
SIZE_LIMIT = 8_000_000
IMAGE0 = (640, 480)
IMAGE1 = (800, 600)
DESC_STD = 1.2           # per-channel std of the random descriptors
FC_OUT_GAIN = 0.5        # gain of the last conv of each message FFN

CASE_KEYS = ("attention", "heads", "use_offset", "residual", "side_info_method", "log_response",
             "num_stages", "descriptor_dim", "encoder_hidden")


def case(name, attention="softmax", heads=2, use_offset=False, residual=True, side="scale_rotation",
         log_response=False, stages=2, dim=32, hidden=(16, 32), m=37, n=53):
    return dict(name=name, attention=attention, heads=heads, use_offset=use_offset, residual=residual,
                side_info_method=side, log_response=log_response, num_stages=stages, descriptor_dim=dim,
                encoder_hidden=list(hidden), m=m, n=n)


CASES = [
    case("softmax_h2_residual_scale_rotation", "softmax", 2, False, True, "scale_rotation", False, 2, 32, (16, 32), 37, 53),
    case("softmax_h4_offset_affine", "softmax", 4, True, False, "affine", False, 2, 32, (32, 64), 48, 41),
    case("softmax_h1_none_logresp_3stages", "softmax", 1, False, True, "none", True, 3, 32, (16, 32), 30, 34),
    case("softmax_h2_offset_residual_scale", "softmax", 2, True, True, "scale", False, 2, 32, (32,), 44, 29),
    case("linear_h2_offset_scale", "linear", 2, True, False, "scale", False, 2, 32, (16, 32), 45, 38),
    case("linear_h4_residual_rotation_logresp", "linear", 4, False, True, "rotation", True, 2, 32, (32, 64), 36, 42),
    case("favor_relu_h1_rotation", "favor_relu", 1, False, True, "rotation", False, 2, 32, (16, 32), 40, 50),
    case("favor_relu_h4_perhead_scale_rotation", "favor_relu", 4, True, True, "scale_rotation", False, 2, 32, (16, 32), 35, 45),
    case("favor_softmax_h1_affine", "favor_softmax", 1, False, True, "affine", False, 2, 32, (16, 32), 40, 36),
    case("favor_softmax_h2_perhead_scale", "favor_softmax", 2, True, False, "scale", True, 2, 32, (16, 32), 33, 47),
    case("empty_m0_n5", "softmax", 2, False, True, "scale_rotation", False, 1, 32, (16, 32), 0, 5),
    case("empty_m4_n0", "softmax", 2, False, True, "scale_rotation", False, 1, 32, (16, 32), 4, 0),
    case("empty_m0_n0", "softmax", 2, False, True, "scale_rotation", False, 1, 32, (16, 32), 0, 0),
    case("single_m1_n20", "softmax", 2, False, True, "scale_rotation", False, 2, 32, (16, 32), 1, 20),
    case("single_m1_n1", "softmax", 2, True, False, "affine", False, 2, 32, (16, 32), 1, 1),
    case("paper_d128_h4_scale_rotation", "softmax", 4, False, True, "scale_rotation", False, 2, 128, (32, 64, 128), 200, 250),
]

LIGHTNING_CFG = case("lightning_case", "softmax", 2, False, True, "scale_rotation", False, 1, 32, (16, 32), 42, 39)


# ----------------------------------------------------------------------------------------------
# seeded random weights and inputs
# ----------------------------------------------------------------------------------------------
def _normal(gen, shape, std):
    return torch.randn(tuple(shape), generator=gen, dtype=torch.float64).mul_(std).float()


def _uniform(gen, shape, lo, hi):
    return (torch.rand(tuple(shape), generator=gen, dtype=torch.float64) * (hi - lo) + lo).float()


@torch.no_grad()
def randomize_model(model: OpenGlueReference, gen: torch.Generator):
    """Seeded, non-trivial weights; modest FFN gains so descriptors survive the GNN."""
    for name, mod in model.named_modules():
        if isinstance(mod, torch.nn.Conv1d):
            fan_in = mod.weight.shape[1]
            gain = 1.0
            if name.endswith("in_proj_q") or name.endswith("in_proj_k"):
                gain = 1.5
            elif name.endswith(".fc.3"):
                gain = FC_OUT_GAIN
            elif name.startswith("positional_encoding") and name.endswith(str(len(model.positional_encoding.encoder) - 1)):
                gain = 0.5
            if name == "linear_proj":
                d = mod.weight.shape[0]
                q, _ = torch.linalg.qr(torch.randn(d, d, generator=gen, dtype=torch.float64))
                w = 0.9 * q.float() + _normal(gen, (d, d), 0.3 / math.sqrt(d))
                mod.weight.copy_(w[:, :, None])
            else:
                mod.weight.copy_(_normal(gen, mod.weight.shape, gain / math.sqrt(fan_in)))
            mod.bias.copy_(_normal(gen, mod.bias.shape, 0.05))
        elif isinstance(mod, torch.nn.BatchNorm1d):
            c = mod.num_features
            mod.running_mean.copy_(_uniform(gen, (c,), 0.05, 0.6))
            mod.running_var.copy_(_uniform(gen, (c,), 0.4, 2.0))
            mod.weight.copy_(_uniform(gen, (c,), 0.6, 1.4))
            mod.bias.copy_(_normal(gen, (c,), 0.1))
            mod.num_batches_tracked.fill_(int(torch.randint(100, 100000, (1,), generator=gen)))
        elif isinstance(mod, FavorKernelAttention):
            rows, cols = mod.projection_matrix.shape
            mod.projection_matrix.copy_(orthogonal_random_features(rows, cols, gen))
    if model.residual:
        model.mix_coefs.copy_(_normal(gen, model.mix_coefs.shape, 1.0))
    model.dustbin_score.fill_(float(_uniform(gen, (), 0.8, 1.2)))


def _rot(theta):
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, s], [-s, c]])  # kornia LAF convention: a00 = s cos, a01 = s sin


def _random_affine_shapes(rng, n, aniso):
    scales = np.exp(rng.uniform(np.log(2.0), np.log(40.0), n))
    out = np.empty((n, 2, 2))
    for i in range(n):
        a = scales[i] * _rot(rng.uniform(-np.pi, np.pi))
        if aniso:
            r = rng.uniform(1.5, 4.0)
            phi = rng.uniform(-np.pi, np.pi)
            a = a @ _rot(phi).T @ np.diag([np.sqrt(r), 1 / np.sqrt(r)]) @ _rot(phi)
        out[i] = a
    return out


def _homography(rng):
    w0, h0 = IMAGE0
    w1, h1 = IMAGE1
    ang = rng.uniform(-0.35, 0.35)
    sc = rng.uniform(1.05, 1.3)
    t0 = np.array([[1, 0, -w0 / 2], [0, 1, -h0 / 2], [0, 0, 1.0]])
    a = np.eye(3)
    a[:2, :2] = sc * np.array([[np.cos(ang), -np.sin(ang)], [np.sin(ang), np.cos(ang)]])
    a[2, :2] = rng.uniform(-2e-4, 2e-4, 2)
    t1 = np.array([[1, 0, w1 / 2 + rng.uniform(-20, 20)], [0, 1, h1 / 2 + rng.uniform(-20, 20)], [0, 0, 1.0]])
    return t1 @ a @ t0


def _warp(hm, xy):
    p = hm @ np.array([xy[0], xy[1], 1.0])
    u = p[:2] / p[2]
    jac = (hm[:2, :2] - np.outer(u, hm[2, :2])) / p[2]
    return u, jac


def make_features(seed, m, n, dim, side_method):
    """Two feature sets with planted correspondences (homography warp + descriptor noise)."""
    rng = np.random.default_rng(seed)
    aniso = side_method == "affine"
    k = 0 if min(m, n) == 0 else max(1, int(round(0.6 * min(m, n))))
    hm = _homography(rng)
    w0, h0 = IMAGE0
    w1, h1 = IMAGE1
    xy0 = np.empty((m, 2))
    xy1 = np.empty((n, 2))
    a0 = _random_affine_shapes(rng, m, aniso)
    a1 = _random_affine_shapes(rng, n, aniso)
    d0 = DESC_STD * rng.standard_normal((m, dim))
    d1 = DESC_STD * rng.standard_normal((n, dim))
    for i in range(k):
        while True:
            p = rng.uniform([0, 0], [w0 - 1, h0 - 1])
            u, jac = _warp(hm, p)
            if 0 <= u[0] <= w1 - 1 and 0 <= u[1] <= h1 - 1:
                break
        xy0[i], xy1[i] = p, u
        a1[i] = jac @ a0[i]
        # keep both frames of a planted pair within the 2-40 px scale range (same factor on both)
        s1 = np.sqrt(abs(np.linalg.det(a1[i])))
        if s1 > 40.0 or s1 < 2.0:
            f = (40.0 if s1 > 40.0 else 2.0) / s1
            a0[i] *= f
            a1[i] *= f
        d1[i] = d0[i] + 0.15 * DESC_STD * rng.standard_normal(dim)
    xy0[k:] = rng.uniform([0, 0], [w0 - 1, h0 - 1], (m - k, 2))
    xy1[k:] = rng.uniform([0, 0], [w1 - 1, h1 - 1], (n - k, 2))
    r0 = rng.uniform(0.01, 0.1, m)
    r1 = rng.uniform(0.01, 0.1, n)
    perm0, perm1 = rng.permutation(m), rng.permutation(n)
    gt = [(int(np.where(perm0 == i)[0][0]), int(np.where(perm1 == i)[0][0])) for i in range(k)]

    def pack(xy, a, r, d, perm, size):
        laf = np.concatenate([a, xy[:, :, None]], axis=2)[perm]
        laf_t = torch.tensor(laf, dtype=torch.float32).reshape(len(perm), 2, 3)
        return {
            "keypoints": laf_t[:, :, 2].contiguous(),
            "lafs": laf_t.contiguous(),
            "responses": torch.tensor(r[perm], dtype=torch.float32),
            "descriptors": torch.tensor(d[perm], dtype=torch.float32).reshape(len(perm), dim),
            "image_size": torch.tensor(size, dtype=torch.int64),
        }

    return pack(xy0, a0, r0, d0, perm0, IMAGE0), pack(xy1, a1, r1, d1, perm1, IMAGE1), gt


# ----------------------------------------------------------------------------------------------
# running and checking a case
# ----------------------------------------------------------------------------------------------
@torch.no_grad()
def run_reference(model, f0, f1):
    model.eval()
    out32 = model.float().match(f0, f1, THRESHOLD)
    m64 = OpenGlueReference.from_config(model.cfg)
    m64.load_state_dict(model.state_dict())
    m64 = m64.double().eval()
    out64 = m64.match(f0, f1, THRESHOLD)
    return out32, out64


def decision_problems(la: np.ndarray, thr=THRESHOLD):
    """List of near-ties / near-threshold decisions in the inner block that could change matches."""
    m, n = la.shape[0] - 1, la.shape[1] - 1
    if m == 0 or n == 0:
        return []
    inner = la[:m, :n].astype(np.float64)
    idx0, idx1 = inner.argmax(1), inner.argmax(0)
    probs = []
    if n >= 2:
        for i in range(m):
            o = np.argsort(-inner[i])
            j1, j2 = o[0], o[1]
            if (idx1[j1] == i or idx1[j2] == i) and inner[i, j1] - inner[i, j2] < GAP_MIN:
                probs.append(f"row {i} gap {inner[i, j1] - inner[i, j2]:.2e}")
    if m >= 2:
        for j in range(n):
            o = np.argsort(-inner[:, j])
            i1, i2 = o[0], o[1]
            if (idx0[i1] == j or idx0[i2] == j) and inner[i1, j] - inner[i2, j] < GAP_MIN:
                probs.append(f"col {j} gap {inner[i1, j] - inner[i2, j]:.2e}")
    for i in range(m):
        if idx1[idx0[i]] == i and abs(math.exp(inner[i, idx0[i]]) - thr) < THRESH_MARGIN:
            probs.append(f"row {i} score near threshold")
    return probs


def build_case(cfg, max_attempts=60):
    base = zlib.crc32(cfg["name"].encode()) & 0x7FFFFFFF
    m, n = cfg["m"], cfg["n"]
    need = min(3, m, n)
    for attempt in range(max_attempts):
        seed = base + 1000003 * attempt
        gen = torch.Generator().manual_seed(seed)
        model = OpenGlueReference.from_config(cfg, generator=gen)
        model.cfg = cfg
        randomize_model(model, gen)
        f0, f1, gt = make_features(seed, m, n, cfg["descriptor_dim"], cfg["side_info_method"])
        out32, out64 = run_reference(model, f0, f1)
        nm = int((out32["matches0"] >= 0).sum())
        probs = decision_problems(out32["log_assignment"].numpy()) + \
            decision_problems(out64["log_assignment"].numpy())
        same = torch.equal(out32["matches0"], out64["matches0"]) and torch.equal(out32["matches1"], out64["matches1"])
        if nm >= need and not probs and same:
            return dict(cfg=cfg, seed=seed, attempt=attempt, model=model, f0=f0, f1=f1, gt=gt,
                        out32=out32, out64=out64, num_matches=nm)
        print(f"  {cfg['name']}: reseed (attempt {attempt}: matches {nm}, problems {probs[:3]}, f32==f64 {same})")
    raise RuntimeError(f"could not build case {cfg['name']}")


def write_case(res, folder: Path, write_model=True):
    folder.mkdir(parents=True, exist_ok=True)
    cfg, model = res["cfg"], res["model"]
    if write_model:
        sd = {k: v.detach().clone().contiguous() for k, v in model.float().state_dict().items()}
        save_file(sd, str(folder / "model.safetensors"))
    save_file(res["f0"], str(folder / "features0.safetensors"))
    save_file(res["f1"], str(folder / "features1.safetensors"))
    o32, o64 = res["out32"], res["out64"]
    exp = {
        "log_assignment": o32["log_assignment"].float().contiguous(),
        "log_assignment_f64": o64["log_assignment"].double().contiguous(),
        "matches0": o32["matches0"].contiguous(),
        "matching_scores0": o32["matching_scores0"].float().contiguous(),
        "matches1": o32["matches1"].contiguous(),
        "matching_scores1": o32["matching_scores1"].float().contiguous(),
    }
    save_file(exp, str(folder / "expected.safetensors"))
    meta = {k: cfg[k] for k in CASE_KEYS}
    meta.update(match_threshold=THRESHOLD, sinkhorn_iters=20, sinkhorn_reg=1.0,
                num_matches_f32=res["num_matches"], num_keypoints0=cfg["m"], num_keypoints1=cfg["n"],
                seed=res["seed"])
    (folder / "case.json").write_text(json.dumps(meta, indent=2) + "\n")


def summarize(res):
    la32 = res["out32"]["log_assignment"].double()
    la64 = res["out64"]["log_assignment"]
    fin = torch.isfinite(la64)
    d = (la32[fin] - la64[fin]).abs().max().item() if fin.any() else 0.0
    m, n = res["cfg"]["m"], res["cfg"]["n"]
    gt_hits = sum(1 for i, j in res["gt"] if int(res["out32"]["matches0"][i]) == j)
    return f"{res['cfg']['name']:<42} M={m:<4} N={n:<4} matches={res['num_matches']:<4} " \
           f"(planted {len(res['gt'])}, hit {gt_hits})  max|f32-f64|={d:.2e}  attempt={res['attempt']}"


# ----------------------------------------------------------------------------------------------
# upstream cross-check
# ----------------------------------------------------------------------------------------------
def import_upstream(src: str):
    src = str(Path(src).resolve())
    sys.path.insert(0, src)
    # inference.py imports plotting / kornia_moons helpers that are irrelevant to matching; stub
    # them only when they are not installed.  models.features pulls in every feature extractor,
    # so it is replaced by a namespace that still resolves models.features.utils from the checkout.
    for name in ("kornia_moons", "kornia_moons.feature", "matplotlib", "matplotlib.pyplot"):
        try:
            __import__(name)
        except Exception:
            mod = types.ModuleType(name)
            mod.__all__ = []
            sys.modules[name] = mod
    if "matplotlib.pyplot" in sys.modules and not hasattr(sys.modules["matplotlib"], "pyplot"):
        sys.modules["matplotlib"].pyplot = sys.modules["matplotlib.pyplot"]
    import models  # noqa: F401
    feats = types.ModuleType("models.features")
    feats.__path__ = [os.path.join(src, "models", "features")]
    feats.get_feature_extractor = lambda name: None
    sys.modules["models.features"] = feats
    models.features = feats
    import inference
    from models.superglue.superglue import SuperGlue
    from models.superglue.attention import GeneralizedFavorAttention, SoftmaxFavorAttention
    return types.SimpleNamespace(SuperGlue=SuperGlue, inference=inference,
                                 GeneralizedFavorAttention=GeneralizedFavorAttention,
                                 SoftmaxFavorAttention=SoftmaxFavorAttention)


SIDE_DIMS = {"none": 0, "scale": 1, "rotation": 2, "scale_rotation": 3, "affine": 5}


def upstream_config(cfg):
    d = cfg["descriptor_dim"]
    return {
        "laf_to_sideinfo_method": cfg["side_info_method"],
        "log_transform_response": cfg["log_response"],
        "descriptor_dim": d,
        "positional_encoding": {"output_size": d, "side_info_size": SIDE_DIMS[cfg["side_info_method"]] + 1,
                                "hidden_layers_sizes": list(cfg["encoder_hidden"]),
                                "encoder_name": "FeedForwardNet"},
        "attention_gnn": {"num_stages": cfg["num_stages"], "embed_dim": d, "num_heads": cfg["heads"],
                          "attention": cfg["attention"], "use_offset": cfg["use_offset"]},
        "dustbin_score_init": 1.0,
        "otp": {"num_iters": 20, "reg": 1.0},
        "residual": cfg["residual"],
    }


def build_upstream(up, cfg, state_dict):
    """Returns (module, how) where how is 'native' or 'patched' (FAVOR classes swapped in)."""
    conf = upstream_config(cfg)
    att, heads = cfg["attention"], cfg["heads"]
    native = att in ("softmax", "linear") or (att == "favor_relu" and heads == 1)
    if native:
        sg = up.SuperGlue(conf)
        how = "native"
    else:
        # favor_softmax is unreachable upstream (NameError in get_attention_mechanism) and the
        # favor classes only fit H == 1; build with softmax and swap in upstream's own FAVOR classes
        # constructed for the per-head dimension.
        conf["attention_gnn"]["attention"] = "softmax"
        sg = up.SuperGlue(conf)
        dh = cfg["descriptor_dim"] // heads
        for layer in sg.attention_gnn.layers:
            if att == "favor_relu":
                fn = up.GeneralizedFavorAttention(dh, kernel_func=torch.nn.ReLU(inplace=True),
                                                  num_orthogonal_features=2 * dh, eps=1e-8)
            else:
                fn = up.SoftmaxFavorAttention(dh, num_orthogonal_features=2 * dh, eps=1e-8)
            layer.module.mha.attention_func = fn
        how = "patched"
    sg.load_state_dict(state_dict, strict=True)
    return sg, how


@torch.no_grad()
def upstream_run(up, cfg, state_dict, f0, f1, dtype, exact_norm=False):
    if exact_norm:
        # upstream builds its Sinkhorn norm with torch.tensor(int).log(), i.e. in the default dtype
        # (float32) even for a float64 model; with the default dtype float64 that rounding is gone.
        prev = torch.get_default_dtype()
        torch.set_default_dtype(torch.float64)
        try:
            return upstream_run(up, cfg, state_dict, f0, f1, dtype, exact_norm=False)
        finally:
            torch.set_default_dtype(prev)
    sg, how = build_upstream(up, cfg, state_dict)
    sg = sg.to(dtype)
    captured = {}
    sg.register_forward_hook(lambda mod, inp, out: captured.update(scores=out["scores"]))
    match_conf = {"superglue": {"laf_to_sideinfo_method": cfg["side_info_method"],
                                "log_transform_response": cfg["log_response"]},
                  "inference": {"match_threshold": THRESHOLD}}
    matcher = up.inference.OpenGlueMatcher(None, sg, match_conf)
    data = {}
    for idx, f in ((0, f0), (1, f1)):
        w, h = (int(v) for v in f["image_size"])
        data[f"image{idx}"] = torch.zeros(1, 1, h, w, dtype=dtype)
        data[f"lafs{idx}"] = f["lafs"][None].to(dtype)
        data[f"responses{idx}"] = f["responses"][None].to(dtype)
        data[f"descriptors{idx}"] = f["descriptors"][None].to(dtype)
    out = matcher(data)
    return captured["scores"][0], out, how


def cross_check(up, results):
    rows = []
    for res in results:
        cfg = res["cfg"]
        sd = res["model"].float().state_dict()
        name = cfg["name"]
        if cfg["m"] == 0 or cfg["n"] == 0:
            try:
                upstream_run(up, cfg, sd, res["f0"], res["f1"], torch.float32)
                note = "upstream ran (unexpected)"
            except Exception as e:  # noqa: BLE001
                note = f"upstream raises {type(e).__name__}: {e}"
            rows.append((name, "skip", None, None, None, None, note))
            continue
        s32, out, how = upstream_run(up, cfg, sd, res["f0"], res["f1"], torch.float32)
        d32 = (s32 - res["out32"]["log_assignment"]).abs().max().item()
        s64, _, _ = upstream_run(up, cfg, sd, res["f0"], res["f1"], torch.float64)
        d64 = (s64 - res["out64"]["log_assignment"]).abs().max().item()
        s64x, _, _ = upstream_run(up, cfg, sd, res["f0"], res["f1"], torch.float64, exact_norm=True)
        d64x = (s64x - res["out64"]["log_assignment"]).abs().max().item()
        m0 = res["out32"]["matches0"]
        mine = torch.stack([torch.nonzero(m0 >= 0)[:, 0], m0[m0 >= 0]], dim=-1)
        theirs = out["original_matching_idxs"]
        same = mine.shape == theirs.shape and torch.equal(mine, theirs)
        conf_d = (out["confidence"] - res["out32"]["matching_scores0"][m0 >= 0]).abs().max().item() if same and len(mine) else float("nan")
        rows.append((name, how, d32, d64, d64x, same, f"max|dconf|={conf_d:.1e}"))
    print("\nUpstream cross-check (upstream OpenGlue code vs this reference)")
    print("  f64*: upstream run with torch default dtype float64 (removes its float32 Sinkhorn norm)")
    print(f"{'case':<42} {'upstream':<8} {'max|dLA| f32':>13} {'f64':>10} {'f64*':>10} {'matches':>8}  note")
    for name, how, d32, d64, d64x, same, note in rows:
        if d32 is None:
            print(f"{name:<42} {how:<8} {'-':>13} {'-':>10} {'-':>10} {'-':>8}  {note}")
        else:
            print(f"{name:<42} {how:<8} {d32:13.2e} {d64:10.2e} {d64x:10.2e} {str(same):>8}  {note}")
    bad = [r for r in rows if r[2] is not None and (r[2] > 1e-5 or r[3] > 1e-5 or r[4] > 1e-9 or not r[5])]
    if bad:
        raise AssertionError(f"upstream cross-check failed: {bad}")
    return rows


# ----------------------------------------------------------------------------------------------
# Lightning checkpoint
# ----------------------------------------------------------------------------------------------
def make_lightning(tmp: Path):
    import pytorch_lightning as pl
    from omegaconf import OmegaConf
    from pytorch_lightning.callbacks import ModelCheckpoint

    cfg = LIGHTNING_CFG
    sg_cfg = {k: cfg[k] for k in CASE_KEYS}
    sg_cfg.update(sinkhorn_iters=20, sinkhorn_reg=1.0)
    config = OmegaConf.create({"superglue": sg_cfg,
                               "train": {"lr": 1e-3, "scheduler_gamma": 0.9, "steps": 3},
                               "inference": {"match_threshold": THRESHOLD}})

    class MatchingFixtureModule(pl.LightningModule):
        def __init__(self, config):
            super().__init__()
            self.save_hyperparameters()
            self.superglue = OpenGlueReference.from_config(self.hparams.config.superglue)

        def training_step(self, batch, batch_idx):
            from openglue_reference import side_info_from_features
            sgc = self.hparams.config.superglue
            ins = []
            for i in (0, 1):
                lafs = batch[f"lafs{i}"]
                side = side_info_from_features(lafs, batch[f"responses{i}"], sgc.side_info_method, sgc.log_response)
                ins.append((lafs[..., :, 2], side, batch[f"descriptors{i}"], tuple(int(v) for v in batch[f"image_size{i}"][0])))
            (k0, s0, d0, z0), (k1, s1, d1, z1) = ins
            la = self.superglue(k0, k1, s0, s1, d0, d1, z0, z1)[0]
            gt0, gt1 = batch["gt0"][0], batch["gt1"][0]
            m, n = la.shape[0] - 1, la.shape[1] - 1
            pos = la[gt0, gt1]
            un0 = torch.ones(m, dtype=torch.bool)
            un0[gt0] = False
            un1 = torch.ones(n, dtype=torch.bool)
            un1[gt1] = False
            terms = torch.cat([pos, la[:m, n][un0], la[m, :n][un1]])
            return -terms.mean()

        def configure_optimizers(self):
            opt = torch.optim.Adam(self.superglue.parameters(), lr=self.hparams.config.train.lr)
            sched = torch.optim.lr_scheduler.StepLR(opt, step_size=1, gamma=self.hparams.config.train.scheduler_gamma)
            return {"optimizer": opt, "lr_scheduler": {"scheduler": sched, "interval": "step"}}

    class PairData(torch.utils.data.Dataset):
        def __init__(self, seed, count):
            self.items = []
            for i in range(count):
                f0, f1, gt = make_features(seed + i, cfg["m"], cfg["n"], cfg["descriptor_dim"], cfg["side_info_method"])
                item = {f"{k}0": v for k, v in f0.items()}
                item.update({f"{k}1": v for k, v in f1.items()})
                item["gt0"] = torch.tensor([a for a, _ in gt], dtype=torch.int64)
                item["gt1"] = torch.tensor([b for _, b in gt], dtype=torch.int64)
                self.items.append(item)

        def __len__(self):
            return len(self.items)

        def __getitem__(self, i):
            return self.items[i]

    pl.seed_everything(1234, workers=True)
    module = MatchingFixtureModule(config)
    randomize_model(module.superglue, torch.Generator().manual_seed(4321))
    ckpt_dir = tmp / "checkpoints"
    trainer = pl.Trainer(accelerator="cpu", devices=1, max_epochs=1, max_steps=3, logger=False,
                         enable_progress_bar=False, enable_model_summary=False, num_sanity_val_steps=0,
                         default_root_dir=str(tmp), deterministic=True,
                         callbacks=[ModelCheckpoint(dirpath=str(ckpt_dir), save_last=True)])
    loader = torch.utils.data.DataLoader(PairData(777, 3), batch_size=1, shuffle=False, num_workers=0)
    trainer.fit(module, loader)
    last = ckpt_dir / "last.ckpt"
    assert last.exists(), list(ckpt_dir.iterdir())
    ckpt = torch.load(str(last), map_location="cpu", weights_only=False)
    for key in ("state_dict", "optimizer_states", "lr_schedulers", "callbacks", "loops", "hyper_parameters"):
        assert key in ckpt, f"ckpt lacks {key}"
    assert ckpt["global_step"] == 3, ckpt["global_step"]
    prefix = "superglue."
    stripped = {k[len(prefix):]: v for k, v in ckpt["state_dict"].items()}
    assert all(k.startswith(prefix) for k in ckpt["state_dict"])
    WEIGHTS_DIR.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(last, WEIGHTS_DIR / "lightning.ckpt")
    save_file({k: v.detach().clone().contiguous() for k, v in stripped.items()},
              str(WEIGHTS_DIR / "lightning_expected.safetensors"))
    model = OpenGlueReference.from_config(cfg)
    model.cfg = cfg
    model.load_state_dict(stripped, strict=True)
    model.eval()
    torch.save(model.state_dict(), str(WEIGHTS_DIR / "state_dict.pth"))
    # the case: inputs reseeded until the decision checks pass, weights fixed (from the ckpt)
    base = zlib.crc32(cfg["name"].encode()) & 0x7FFFFFFF
    for attempt in range(60):
        seed = base + 1000003 * attempt
        f0, f1, gt = make_features(seed, cfg["m"], cfg["n"], cfg["descriptor_dim"], cfg["side_info_method"])
        out32, out64 = run_reference(model, f0, f1)
        nm = int((out32["matches0"] >= 0).sum())
        probs = decision_problems(out32["log_assignment"].numpy()) + decision_problems(out64["log_assignment"].numpy())
        if nm >= 3 and not probs and torch.equal(out32["matches0"], out64["matches0"]):
            res = dict(cfg=cfg, seed=seed, attempt=attempt, model=model, f0=f0, f1=f1, gt=gt,
                       out32=out32, out64=out64, num_matches=nm)
            # no model.safetensors here: the weights are lightning.ckpt (= lightning_expected.safetensors)
            write_case(res, WEIGHTS_DIR / "lightning_case", write_model=False)
            return res, ckpt
    raise RuntimeError("could not build lightning case")


def dir_size(paths):
    total = 0
    for p in paths:
        for f in Path(p).rglob("*") if Path(p).is_dir() else [Path(p)]:
            if f.is_file():
                total += f.stat().st_size
    return total


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--openglue-src", default=None, help="extracted OpenGlue checkout for the cross-check")
    ap.add_argument("--skip-lightning", action="store_true")
    args = ap.parse_args()
    torch.set_num_threads(1)
    torch.use_deterministic_algorithms(True)

    if MATCHER_DIR.exists():
        shutil.rmtree(MATCHER_DIR)
    MATCHER_DIR.mkdir(parents=True)
    results = []
    for cfg in CASES:
        res = build_case(cfg)
        write_case(res, MATCHER_DIR / cfg["name"])
        results.append(res)
        print(summarize(res))

    print("\nEmpty-set outputs (log_assignment f32 / f64):")
    for res in results:
        if res["cfg"]["m"] == 0 or res["cfg"]["n"] == 0:
            print(f"  {res['cfg']['name']}: f32 {res['out32']['log_assignment'].tolist()}")
            print(f"  {' ' * len(res['cfg']['name'])}  f64 {res['out64']['log_assignment'].tolist()}")

    if not args.skip_lightning:
        for stale in ("lightning.ckpt", "lightning_expected.safetensors", "state_dict.pth", "lightning_case"):
            p = WEIGHTS_DIR / stale
            if p.is_dir():
                shutil.rmtree(p)
            elif p.exists():
                p.unlink()
        # fixed scratch path: the ckpt's ModelCheckpoint state records it, so reruns are byte-identical
        tmp = Path(tempfile.gettempdir()) / "openglue-lightning-fixture"
        if tmp.exists():
            shutil.rmtree(tmp)
        tmp.mkdir(parents=True)
        lres, ckpt = make_lightning(tmp)
        print("\nLightning checkpoint: keys", sorted(ckpt.keys()))
        print(summarize(lres))
        results.append(lres)

    if args.openglue_src:
        up = import_upstream(args.openglue_src)
        cross_check(up, results)

    mine = [MATCHER_DIR] + [WEIGHTS_DIR / p for p in ("lightning.ckpt", "lightning_expected.safetensors",
                                                       "state_dict.pth", "lightning_case")]
    size = dir_size([p for p in mine if p.exists()])
    print(f"\nfixture size written by this script (matcher + weights, excluding weights/torch_io): "
          f"{size} bytes = {size / 2**20:.2f} MiB")
    total = dir_size([REPO / "fixtures" / "matcher", WEIGHTS_DIR])
    print(f"fixtures/matcher + fixtures/weights including torch_io: {total} bytes = {total / 2**20:.2f} MiB")
    assert size <= SIZE_LIMIT, "fixtures exceed 8 MB"


if __name__ == "__main__":
    main()
