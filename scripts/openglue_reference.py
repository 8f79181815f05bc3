"""Independent PyTorch reference of the OpenGlue matcher (SuperGlue-style GNN + Sinkhorn).

This file is written from the behaviour of OpenGlue's PyTorch code (ucuapps/OpenGlue), not copied
from it.  Module attribute names are chosen so that ``state_dict()`` keys are identical to the
upstream ``models.superglue.superglue.SuperGlue`` module, so a state dict saved from one loads into
the other with ``strict=True``:

    positional_encoding.encoder.{i}.{weight,bias,running_mean,running_var,num_batches_tracked}
    attention_gnn.layers.{l}.module.mha.in_proj_{q,k,v}.{weight,bias}
    attention_gnn.layers.{l}.module.mha.out_proj.{weight,bias}
    attention_gnn.layers.{l}.module.mha.attention_func.projection_matrix      (FAVOR kinds only)
    attention_gnn.layers.{l}.module.fc.{0,2,3}.*                              (conv, [relu], bn, conv)
    linear_proj.{weight,bias}
    mix_coefs                                                                 (residual only)
    dustbin_score

Conventions (all tensors batch-first, B = 1 in the fixtures):
  * keypoints (B, N, 2) pixel x, y (= LAF centres ``laf[..., :, 2]``), normalised with
    ``2 * xy / [W - 1, H - 1] - 1``.
  * side info (B, N, 1 + S) = [response (optionally log(response + 0.1)), geometry(laf)].
  * descriptors (B, N, D).
  * heads: a (B, D, N) projection is viewed as (B, H, D/H, N); head h owns channels
    [h*D/H, (h+1)*D/H).
  * FAVOR projection matrices have shape (2*dh, dh) with dh = D/H; for H = 1 this is OpenGlue's
    (2D, D).  With H > 1 the matrix is shared by all heads of a layer (a generalisation: upstream
    only works for H = 1).

Empty keypoint sets (M == 0 or N == 0) cannot run the network; ``OpenGlueReference.match`` defines
the result as: skip the network, build the (M+1) x (N+1) augmented matrix (dustbin entries only) and
run the same Sinkhorn formulas with log(0) = -inf; for M == N == 0 the result is [[0.0]].
"""
from __future__ import annotations

import math
from typing import Dict, Optional, Sequence, Tuple

import torch
import torch.nn as nn
import torch.nn.functional as F

ATTENTION_KINDS = ("softmax", "linear", "favor_relu", "favor_softmax")
SIDE_INFO_METHODS = {"none": 0, "scale": 1, "rotation": 2, "scale_rotation": 3, "affine": 5}


# ----------------------------------------------------------------------------------------------
# LAF geometry -> side information
# ----------------------------------------------------------------------------------------------
def laf_scale(lafs: torch.Tensor) -> torch.Tensor:
    """sqrt(|a00*a11 - a10*a01 + 1e-10|) for lafs (..., 2, 3); returns (..., 1)."""
    det = lafs[..., 0, 0] * lafs[..., 1, 1] - lafs[..., 1, 0] * lafs[..., 0, 1] + 1e-10
    return det.abs().sqrt().unsqueeze(-1)


def laf_geometry(lafs: torch.Tensor, method: str) -> torch.Tensor:
    """Geometric side info from lafs (B, N, 2, 3) -> (B, N, S)."""
    method = method.lower()
    if method not in SIDE_INFO_METHODS:
        raise ValueError(f"unknown side-info method {method!r}")
    parts = []
    if method == "none":
        return lafs.new_zeros(lafs.shape[:-2] + (0,))
    s = laf_scale(lafs)
    if method in ("scale", "scale_rotation", "affine"):
        parts.append(torch.log(s))
    if method in ("rotation", "scale_rotation"):
        # (a01 / s, a00 / s): sine and cosine of the orientation for kornia-style LAFs
        parts.append(torch.stack([lafs[..., 0, 1], lafs[..., 0, 0]], dim=-1) / s)
    if method == "affine":
        a = lafs[..., :, :2]
        parts.append(a.reshape(a.shape[:-2] + (4,)) / s)
    return torch.cat(parts, dim=-1)


def side_info_from_features(lafs: torch.Tensor, responses: torch.Tensor, method: str,
                            log_response: bool = False) -> torch.Tensor:
    """[response, geometry] for lafs (B, N, 2, 3), responses (B, N) -> (B, N, 1 + S)."""
    r = responses.unsqueeze(-1)
    if log_response:
        r = torch.log(r + 0.1)
    return torch.cat([r, laf_geometry(lafs, method)], dim=-1)


# ----------------------------------------------------------------------------------------------
# building blocks
# ----------------------------------------------------------------------------------------------
class ConvBNStack(nn.Sequential):
    """1x1 conv MLP: for each hidden width Conv1d -> ReLU -> BatchNorm1d, then a final Conv1d.

    Sequential indices: 0 conv, 1 relu, 2 bn, 3 conv, 4 relu, 5 bn, ..., last conv.
    """

    def __init__(self, *widths: int):
        if len(widths) < 2:
            raise ValueError("need at least input and output width")
        blocks = []
        for w_in, w_out in zip(widths[:-2], widths[1:-1]):
            blocks += [nn.Conv1d(w_in, w_out, kernel_size=1), nn.ReLU(), nn.BatchNorm1d(w_out)]
        blocks.append(nn.Conv1d(widths[-2], widths[-1], kernel_size=1))
        super().__init__(*blocks)


class KeypointEncoder(nn.Module):
    def __init__(self, output_size: int, side_info_size: int, hidden: Sequence[int]):
        super().__init__()
        self.encoder = ConvBNStack(2 + side_info_size, *hidden, output_size)

    def forward(self, kpts_normalised: torch.Tensor, side_info: torch.Tensor) -> torch.Tensor:
        x = torch.cat([kpts_normalised, side_info], dim=-1)  # B, N, 2 + S'
        return self.encoder(x.transpose(1, 2))  # B, D, N


def orthogonal_random_features(num_rows: int, num_cols: int, generator: Optional[torch.Generator] = None,
                               dtype=torch.float32) -> torch.Tensor:
    """Orthogonal random feature matrix (num_rows, num_cols), OpenGlue/Performer construction.

    ceil(rows/cols) independent Gaussian (cols x cols) blocks; each block is replaced by the
    transposed Q of its QR decomposition (orthonormal rows) and row r is rescaled by the Euclidean
    norm of row r of the Gaussian blocks; the first num_rows rows are kept.
    """
    blocks = math.ceil(num_rows / num_cols)
    g = torch.randn(blocks, num_cols, num_cols, generator=generator, dtype=dtype)
    row_norms = torch.linalg.vector_norm(g, dim=-1).reshape(-1, 1)
    q, _ = torch.linalg.qr(g, mode="reduced")
    rows = q.transpose(-1, -2).reshape(-1, num_cols)
    return rows[:num_rows] * row_norms[:num_rows]


def kernel_linear_attention(qf: torch.Tensor, kf: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """Linear attention with non-negative feature maps.

    qf (B,H,F,N), kf (B,H,F,M), v (B,H,dh,M) -> (B,H,dh,N):  out_n = qf_n^T (kf v^T) / qf_n^T sum_m kf_m
    """
    kv = torch.matmul(kf, v.transpose(2, 3).contiguous())  # B,H,F,dh
    k_sum = kf.sum(dim=3, keepdim=True)  # B,H,F,1
    q_t = qf.transpose(2, 3).contiguous()  # B,H,N,F
    num = torch.matmul(q_t, kv)  # B,H,N,dh
    den = torch.matmul(q_t, k_sum)  # B,H,N,1
    return (num / den).transpose(2, 3).contiguous()


class FavorKernelAttention(nn.Module):
    """FAVOR+ random-feature attention; ``kind`` is 'relu' (generalised) or 'softmax' (positive RF)."""

    def __init__(self, head_dim: int, kind: str, num_features: Optional[int] = None, eps: float = 1e-8,
                 generator: Optional[torch.Generator] = None):
        super().__init__()
        if kind not in ("relu", "softmax"):
            raise ValueError(kind)
        self.kind = kind
        self.eps = eps
        nf = 2 * head_dim if num_features is None else num_features
        self.register_buffer("projection_matrix", orthogonal_random_features(nf, head_dim, generator))

    def features(self, x: torch.Tensor, is_query: bool) -> torch.Tensor:
        dh = x.shape[2]
        if self.kind == "relu":
            y = torch.matmul(self.projection_matrix, x * dh ** -0.25)
            return F.relu(y) + self.eps
        c = dh ** -0.25
        ratio = self.projection_matrix.shape[0] ** -0.5
        proj = torch.matmul(self.projection_matrix, c * x)  # B,H,F,N
        half_sq = (x ** 2).sum(dim=-2, keepdim=True) / 2.0 * (c ** 2)  # B,H,1,N
        if is_query:
            stab = proj.amax(dim=-2, keepdim=True)
        else:
            stab = proj.amax(dim=(-1, -2), keepdim=True)
        return ratio * (torch.exp(proj - half_sq - stab) + self.eps)

    def forward(self, q, k, v):
        return kernel_linear_attention(self.features(q, True), self.features(k, False), v)


def softmax_heads(q, k, v):
    dh = q.shape[2]
    logits = torch.matmul(q.transpose(2, 3).contiguous(), k) * dh ** -0.5  # B,H,N,M
    w = logits.softmax(dim=-1)
    return torch.matmul(w, v.transpose(2, 3).contiguous()).transpose(2, 3).contiguous()


def elu_linear_heads(q, k, v):
    return kernel_linear_attention(F.elu(q) + 1.0 + 1e-6, F.elu(k) + 1.0 + 1e-6, v)


class HeadedAttention(nn.Module):
    def __init__(self, dim: int, heads: int, attention: str, generator: Optional[torch.Generator] = None):
        super().__init__()
        if dim % heads:
            raise ValueError("descriptor dim must be divisible by heads")
        if attention not in ATTENTION_KINDS:
            raise ValueError(f"unknown attention {attention!r}")
        self.heads, self.head_dim, self.kind = heads, dim // heads, attention
        self.in_proj_q = nn.Conv1d(dim, dim, kernel_size=1)
        self.in_proj_k = nn.Conv1d(dim, dim, kernel_size=1)
        self.in_proj_v = nn.Conv1d(dim, dim, kernel_size=1)
        self.out_proj = nn.Conv1d(dim, dim, kernel_size=1)
        if attention.startswith("favor_"):
            self.attention_func = FavorKernelAttention(self.head_dim, attention[len("favor_"):],
                                                       generator=generator)
        else:
            self.attention_func = None

    def forward(self, x_q: torch.Tensor, x_kv: torch.Tensor) -> torch.Tensor:
        b = x_q.shape[0]
        q = self.in_proj_q(x_q).view(b, self.heads, self.head_dim, -1)
        k = self.in_proj_k(x_kv).view(b, self.heads, self.head_dim, -1)
        v = self.in_proj_v(x_kv).view(b, self.heads, self.head_dim, -1)
        if self.kind == "softmax":
            out = softmax_heads(q, k, v)
        elif self.kind == "linear":
            out = elu_linear_heads(q, k, v)
        else:
            out = self.attention_func(q, k, v)
        return self.out_proj(out.reshape(b, self.heads * self.head_dim, -1))


class MessageUpdate(nn.Module):
    """x <- x + fc(cat[x, msg])   (use_offset: cat[x - msg, msg])."""

    def __init__(self, dim, heads, attention, use_offset, generator=None):
        super().__init__()
        self.use_offset = use_offset
        self.mha = HeadedAttention(dim, heads, attention, generator)
        self.fc = ConvBNStack(2 * dim, 2 * dim, dim)

    def forward(self, x, source):
        msg = self.mha(x, source)
        first = x - msg if self.use_offset else x
        return x + self.fc(torch.cat([first, msg], dim=1))


class GNNLayer(nn.Module):
    def __init__(self, cross: bool, *args, **kw):
        super().__init__()
        self.cross = cross
        self.module = MessageUpdate(*args, **kw)

    def forward(self, d0, d1):
        if self.cross:
            d0 = self.module(d0, d1)
            d1 = self.module(d1, d0)  # sequential: uses the updated d0
        else:
            d0 = self.module(d0, d0)
            d1 = self.module(d1, d1)
        return d0, d1


class AttentionalGNN(nn.Module):
    def __init__(self, num_stages, dim, heads, attention, use_offset, generator=None):
        super().__init__()
        self.layers = nn.ModuleList(
            GNNLayer(bool(i % 2), dim, heads, attention, use_offset, generator=generator)
            for i in range(2 * num_stages))

    def forward(self, d0, d1):
        for layer in self.layers:
            d0, d1 = layer(d0, d1)
        return d0, d1


# ----------------------------------------------------------------------------------------------
# optimal transport and match extraction
# ----------------------------------------------------------------------------------------------
def _log_count(n: int) -> float:
    return math.log(n) if n > 0 else -math.inf


def sinkhorn_log_assignment(scores: torch.Tensor, dustbin: torch.Tensor, iters: int = 20,
                            reg: float = 1.0) -> torch.Tensor:
    """scores (B, M, N) -> log assignment (B, M+1, N+1), returned minus norm as OpenGlue does.

    norm = -log(M + N); log_a = norm (M+1 entries), log_a[M] += log N; log_b likewise with log M.
    u = log_a - LSE_j(C + v_j); v = log_b - LSE_i(C + u_i), C = S_aug / reg, ``iters`` times.
    M == N == 0 is defined as [[0.0]].
    """
    b, m, n = scores.shape
    if m == 0 and n == 0:
        return scores.new_zeros(b, 1, 1)
    aug = scores.new_empty(b, m + 1, n + 1)
    aug[:, :m, :n] = scores
    aug[:, m, :] = dustbin
    aug[:, :, n] = dustbin
    norm = -math.log(m + n)
    log_a = torch.full((b, m + 1), norm, dtype=scores.dtype)
    log_b = torch.full((b, n + 1), norm, dtype=scores.dtype)
    log_a[:, m] = log_a[:, m] + _log_count(n)
    log_b[:, n] = log_b[:, n] + _log_count(m)
    cost = aug / reg
    u = torch.zeros_like(log_a)
    v = torch.zeros_like(log_b)
    for _ in range(iters):
        u = log_a - torch.logsumexp(cost + v[:, None, :], dim=2)
        v = log_b - torch.logsumexp(cost + u[:, :, None], dim=1)
    return cost + u[:, :, None] + v[:, None, :] - norm


def extract_matches(log_assignment: torch.Tensor, threshold: float = 0.2):
    """Mutual-nearest match extraction on the inner block of (M+1, N+1) (no batch dim).

    Returns matches0 (M,) int64, scores0 (M,), matches1 (N,) int64, scores1 (N,).
    """
    m, n = log_assignment.shape[0] - 1, log_assignment.shape[1] - 1
    dt = log_assignment.dtype
    if m == 0 or n == 0:
        return (torch.full((m,), -1, dtype=torch.int64), torch.zeros(m, dtype=dt),
                torch.full((n,), -1, dtype=torch.int64), torch.zeros(n, dtype=dt))
    inner = log_assignment[:m, :n]
    best0, idx0 = inner.max(dim=1)
    _, idx1 = inner.max(dim=0)
    mutual0 = torch.arange(m) == idx1[idx0]
    mutual1 = torch.arange(n) == idx0[idx1]
    zero = torch.zeros((), dtype=dt)
    sc0 = torch.where(mutual0, best0.exp(), zero)
    sc1 = torch.where(mutual1, sc0[idx1], zero)
    valid0 = mutual0 & (sc0 > threshold)
    valid1 = mutual1 & valid0[idx1]
    m0 = torch.where(valid0, idx0, torch.full_like(idx0, -1))
    m1 = torch.where(valid1, idx1, torch.full_like(idx1, -1))
    return m0, sc0, m1, sc1


# ----------------------------------------------------------------------------------------------
# the model
# ----------------------------------------------------------------------------------------------
class OpenGlueReference(nn.Module):
    def __init__(self, descriptor_dim: int = 128, heads: int = 4, num_stages: int = 9,
                 attention: str = "softmax", use_offset: bool = False, residual: bool = True,
                 side_info_method: str = "none", log_response: bool = False,
                 encoder_hidden: Sequence[int] = (32, 64, 128), sinkhorn_iters: int = 20,
                 sinkhorn_reg: float = 1.0, dustbin_init: float = 1.0,
                 generator: Optional[torch.Generator] = None):
        super().__init__()
        self.descriptor_dim = descriptor_dim
        self.side_info_method = side_info_method
        self.log_response = log_response
        self.sinkhorn_iters, self.sinkhorn_reg = sinkhorn_iters, sinkhorn_reg
        self.residual = residual
        self.positional_encoding = KeypointEncoder(descriptor_dim, 1 + SIDE_INFO_METHODS[side_info_method],
                                                   list(encoder_hidden))
        self.attention_gnn = AttentionalGNN(num_stages, descriptor_dim, heads, attention, use_offset, generator)
        if residual:
            self.mix_coefs = nn.Parameter(torch.zeros(descriptor_dim, 1))
        self.linear_proj = nn.Conv1d(descriptor_dim, descriptor_dim, kernel_size=1)
        self.dustbin_score = nn.Parameter(torch.tensor(float(dustbin_init)))

    @staticmethod
    def from_config(cfg: Dict, generator=None) -> "OpenGlueReference":
        return OpenGlueReference(
            descriptor_dim=cfg["descriptor_dim"], heads=cfg["heads"], num_stages=cfg["num_stages"],
            attention=cfg["attention"], use_offset=cfg["use_offset"], residual=cfg["residual"],
            side_info_method=cfg["side_info_method"], log_response=cfg["log_response"],
            encoder_hidden=cfg["encoder_hidden"], sinkhorn_iters=cfg.get("sinkhorn_iters", 20),
            sinkhorn_reg=cfg.get("sinkhorn_reg", 1.0), generator=generator)

    @staticmethod
    def normalise_keypoints(kpts: torch.Tensor, size_wh: Tuple[int, int]) -> torch.Tensor:
        w, h = size_wh
        return 2 * kpts / torch.tensor([w - 1, h - 1], dtype=kpts.dtype) - 1.0

    def scores(self, kpts0, kpts1, side0, side1, desc0, desc1, size0, size1) -> torch.Tensor:
        """Network part: returns S (B, M, N) = g0^T g1 / sqrt(D).  desc (B, N, D)."""
        l0, l1 = desc0.transpose(1, 2), desc1.transpose(1, 2)
        pe0 = self.positional_encoding(self.normalise_keypoints(kpts0, size0), side0)
        pe1 = self.positional_encoding(self.normalise_keypoints(kpts1, size1), side1)
        g0, g1 = self.attention_gnn(l0 + pe0, l1 + pe1)
        g0, g1 = self.linear_proj(g0), self.linear_proj(g1)
        if self.residual:
            a = torch.sigmoid(self.mix_coefs)
            g0 = a * g0 + (1.0 - a) * l0
            g1 = a * g1 + (1.0 - a) * l1
        return torch.matmul(g0.transpose(1, 2), g1) * self.descriptor_dim ** -0.5

    def forward(self, kpts0, kpts1, side0, side1, desc0, desc1, size0, size1) -> torch.Tensor:
        """Returns the log assignment (B, M+1, N+1)."""
        m, n = kpts0.shape[1], kpts1.shape[1]
        if m == 0 or n == 0:
            s = desc0.new_zeros(desc0.shape[0], m, n)
        else:
            s = self.scores(kpts0, kpts1, side0, side1, desc0, desc1, size0, size1)
        return sinkhorn_log_assignment(s, self.dustbin_score, self.sinkhorn_iters, self.sinkhorn_reg)

    def inputs(self, feats: Dict[str, torch.Tensor]):
        """One unbatched features dict (see ``match``) -> (kpts (1, N, 2), side info (1, N, S), descriptors (1, N, D),
        image size (W, H)), the per-image arguments of ``scores``/``forward``, in the model's dtype."""
        dt = self.linear_proj.weight.dtype
        lafs = feats["lafs"].to(dt)[None]
        side = side_info_from_features(lafs, feats["responses"].to(dt)[None], self.side_info_method, self.log_response)
        return lafs[..., :, 2], side, feats["descriptors"].to(dt)[None], tuple(int(v) for v in feats["image_size"])

    def match(self, feats0: Dict[str, torch.Tensor], feats1: Dict[str, torch.Tensor],
              threshold: float = 0.2) -> Dict[str, torch.Tensor]:
        """Features dicts (unbatched: lafs (N,2,3), responses (N,), descriptors (N,D), image_size [W,H])
        -> log_assignment, matches0/1, matching_scores0/1.  Computes in the model's dtype."""
        (k0, s0, d0, z0), (k1, s1, d1, z1) = self.inputs(feats0), self.inputs(feats1)
        la = self.forward(k0, k1, s0, s1, d0, d1, z0, z1)[0]
        m0, sc0, m1, sc1 = extract_matches(la, threshold)
        return {"log_assignment": la, "matches0": m0, "matching_scores0": sc0,
                "matches1": m1, "matching_scores1": sc1}
