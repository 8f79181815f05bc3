"""Synthetic two-view pairs: one photo seen through two random homographies, each with its own photometric change.

Pair ``i`` of a set is a pure function of (photo, seed, i), so a set can be rebuilt bit for bit and resumed.
Image A = warp(photo, M_A) and image B = warp(photo, M_B), both ``size`` = (W, H) pixels; the ground truth maps
pixel x, y of A to B: ``H_ab = M_B @ inv(M_A)`` (pixel centres at integers, as OpenCV's warpPerspective).
M_A is a random similarity (scale, small rotation, shift) that keeps the crop inside the photo; M_B adds a
perspective jitter of the four corners (up to ``corner_jitter`` · size, as OpenGlue's homography pretraining
perturbs corners), an in-plane rotation up to ``max_rotation_deg`` and a scale change up to ``max_scale_change``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Tuple

import cv2
import numpy as np


@dataclass
class PairSpec:
    size: Tuple[int, int] = (512, 384)
    corner_jitter: float = 0.15
    max_rotation_deg: float = 30.0
    max_scale_change: float = 1.4


def _similarity(scale: float, angle: float, centre_src, centre_dst) -> np.ndarray:
    c, s = math.cos(angle) * scale, math.sin(angle) * scale
    a = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    t_src = np.array([[1, 0, -centre_src[0]], [0, 1, -centre_src[1]], [0, 0, 1.0]])
    t_dst = np.array([[1, 0, centre_dst[0]], [0, 1, centre_dst[1]], [0, 0, 1.0]])
    return t_dst @ a @ t_src


def _photometric(img: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    x = img.astype(np.float32) / 255.0
    x = x ** rng.uniform(0.7, 1.4)
    x = (x - 0.5) * rng.uniform(0.7, 1.3) + 0.5 + rng.uniform(-0.15, 0.15)
    x = x * rng.uniform(0.9, 1.1, size=(1, 1, 3)).astype(np.float32)  # colour cast
    if rng.random() < 0.3:
        x = cv2.GaussianBlur(x, (0, 0), rng.uniform(0.5, 1.5))
    x = x + rng.normal(0.0, rng.uniform(0.0, 0.03), size=x.shape).astype(np.float32)
    return (np.clip(x, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)


def make_pair(photo: np.ndarray, rng: np.random.Generator, spec: PairSpec = PairSpec()):
    """photo (h, w, 3) uint8 -> (image_a, image_b, H_ab) with images (H, W, 3) uint8 and H_ab (3, 3) float64."""
    w, h = spec.size
    ph, pw = photo.shape[:2]
    # scale so that the crop (possibly rotated) fits inside the photo with some margin
    fit = min(pw / (w * 1.15), ph / (h * 1.15))
    scale_a = rng.uniform(1.0, 1.8) / fit  # > 1/fit: zoom into the photo
    angle_a = math.radians(rng.uniform(-10, 10))
    span_x, span_y = max(0.0, pw - w / scale_a), max(0.0, ph - h / scale_a)
    centre = (pw / 2 + rng.uniform(-0.4, 0.4) * span_x, ph / 2 + rng.uniform(-0.4, 0.4) * span_y)
    m_a = _similarity(scale_a, angle_a, centre, ((w - 1) / 2, (h - 1) / 2))

    corners = np.array([[0, 0], [w - 1, 0], [w - 1, h - 1], [0, h - 1]], dtype=np.float64)
    jitter = rng.uniform(-spec.corner_jitter, spec.corner_jitter, size=(4, 2)) * np.array([w, h])
    p = cv2.getPerspectiveTransform(corners.astype(np.float32), (corners + jitter).astype(np.float32))
    rot = _similarity(math.exp(rng.uniform(-1, 1) * math.log(spec.max_scale_change)),
                      math.radians(rng.uniform(-spec.max_rotation_deg, spec.max_rotation_deg)),
                      ((w - 1) / 2, (h - 1) / 2), ((w - 1) / 2, (h - 1) / 2))
    h_ab = rot @ p
    m_b = h_ab @ m_a
    img_a = cv2.warpPerspective(photo, m_a, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
    img_b = cv2.warpPerspective(photo, m_b, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
    return _photometric(img_a, rng), _photometric(img_b, rng), h_ab / h_ab[2, 2]


def project(h: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Apply H (3, 3) to points (N, 2) -> (N, 2)."""
    p = np.concatenate([xy, np.ones((len(xy), 1))], axis=1) @ h.T
    return p[:, :2] / p[:, 2:3]
