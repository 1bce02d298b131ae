"""The paper's augmentations as matrices (BEVDet-style): image scale/crop/flip/rotate as one 3x3
pixel transform, BEV flips as one 4x4 transform on ego points.

Pixel convention: continuous coordinates with pixel centres at integer + 0.5, so the 3x3 matrix maps
original-image coordinates to augmented-image coordinates and ``grid_sample(align_corners=False)``
samples exactly where the matrix says.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor


@dataclass(frozen=True)
class AugConfig:
    """Augmentation ranges (paper supp.: scale [0.94, 1.11], rotation [-5.4, 5.4] deg, flips p=0.5)."""

    scale: tuple[float, float] = (0.94, 1.11)
    rotate_deg: tuple[float, float] = (-5.4, 5.4)
    flip_p: float = 0.5
    bev_flip_p: float = 0.5

    def __post_init__(self):
        lo, hi = self.scale
        if not 0 < lo <= hi:
            raise ValueError(f"image scale range must be 0 < low <= high, got {tuple(self.scale)}")
        if not self.rotate_deg[0] <= self.rotate_deg[1]:
            raise ValueError(f"image rotation range must be low <= high, got {tuple(self.rotate_deg)}")


def image_aug_matrix(scale: float, crop: tuple[float, float], flip: bool, rotate_deg: float, out_w: int, out_h: int) -> np.ndarray:
    """3x3 original -> augmented pixel transform: scale, crop (shift by -crop), flip, rotate about the centre."""
    A = np.diag([scale, scale, 1.0])
    A[0, 2], A[1, 2] = -crop[0], -crop[1]
    if flip:
        A = np.array([[-1.0, 0.0, out_w], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]) @ A
    r = math.radians(rotate_deg)
    cx, cy = out_w / 2.0, out_h / 2.0
    R = np.array([[math.cos(r), -math.sin(r), 0.0], [math.sin(r), math.cos(r), 0.0], [0.0, 0.0, 1.0]])
    T1, T2 = np.eye(3), np.eye(3)
    T1[:2, 2], T2[:2, 2] = (-cx, -cy), (cx, cy)
    return T2 @ R @ T1 @ A


def sample_image_aug(rng: np.random.Generator | None, orig_hw: tuple[int, int], input_hw: tuple[int, int],
                     cfg: AugConfig = AugConfig()) -> np.ndarray:
    """The 3x3 matrix for one camera: resized to the input width, then (train, ``rng`` given)
    random scale, crop, flip and rotation; eval (``rng`` None): plain resize, centred, bottom crop."""
    h0, w0 = orig_hw
    h, w = input_hw
    base = w / w0
    if rng is None:
        s = base
        new_w, new_h = w0 * s, h0 * s
        return image_aug_matrix(s, ((new_w - w) / 2.0, new_h - h), False, 0.0, w, h)
    s = base * rng.uniform(*cfg.scale)
    new_w, new_h = w0 * s, h0 * s
    crop_x = rng.uniform(0.0, max(0.0, new_w - w))
    crop_y = new_h - h  # keep the bottom of the image (the road), as BEVDet does
    flip = bool(rng.random() < cfg.flip_p)
    rot = rng.uniform(*cfg.rotate_deg)
    return image_aug_matrix(s, (crop_x, crop_y), flip, rot, w, h)


def _pixel_shift(img_aug: Tensor, in_hw: tuple[int, int], out_hw: tuple[int, int]) -> tuple[slice, slice, bool] | None:
    """The source rows, the source columns and whether they are mirrored, where the 3x3 matrix moves
    whole pixels only (unit scale, no rotation, an optional horizontal flip, integer shifts) and the
    output lies inside the original image; None otherwise."""
    (sx, kx, tx), (ky, sy, ty), last = img_aug.detach().double().cpu().tolist()
    if abs(sx) != 1.0 or sy != 1.0 or kx != 0.0 or ky != 0.0 or last != [0.0, 0.0, 1.0] \
            or tx != round(tx) or ty != round(ty):
        return None
    (h0, w0), (h, w) = in_hw, out_hw
    tx, ty = int(round(tx)), int(round(ty))
    # pixel centre u + 0.5 comes from u - tx (sx = 1) or tx - 1 - u (sx = -1); v + 0.5 from v - ty
    x0 = -tx if sx > 0 else tx - w
    if not (0 <= x0 and x0 + w <= w0 and 0 <= -ty and h - ty <= h0):
        return None
    return slice(-ty, h - ty), slice(x0, x0 + w), sx < 0


def warp_image(image: Tensor, img_aug: Tensor, out_hw: tuple[int, int]) -> Tensor:
    """Bilinear warp of (C, H0, W0) by the 3x3 matrix into (C, H, W); outside the original image: 0.

    Where the matrix moves whole pixels only (no rescale or rotation, an optional flip: the study
    presets' augmentation, and every resize-free evaluation) the warp is a crop and a mirror, taken by
    indexing: exactly the bilinear values (``grid_sample``'s float32 sampling grid is off by ~3e-5 there)
    at a fraction of its cost."""
    shift = _pixel_shift(img_aug, tuple(image.shape[-2:]), out_hw)
    if shift is not None:
        rows, cols, mirror = shift
        out = image[:, rows, cols]
        return out.flip(-1) if mirror else out.clone()
    return warp_image_bilinear(image, img_aug, out_hw)


def warp_image_bilinear(image: Tensor, img_aug: Tensor, out_hw: tuple[int, int]) -> Tensor:
    """:func:`warp_image` by ``grid_sample`` always (its reference, and its path for any matrix)."""
    c, h0, w0 = image.shape
    h, w = out_hw
    v, u = torch.meshgrid(torch.arange(h, dtype=torch.float64) + 0.5, torch.arange(w, dtype=torch.float64) + 0.5, indexing="ij")
    p = torch.stack([u, v, torch.ones_like(u)], -1).reshape(-1, 3)
    src = p @ torch.linalg.inv(img_aug.double()).T
    x = src[:, 0] / src[:, 2] / w0 * 2 - 1
    y = src[:, 1] / src[:, 2] / h0 * 2 - 1
    g = torch.stack([x, y], -1).view(1, h, w, 2).to(image.dtype)
    return F.grid_sample(image[None], g, mode="bilinear", padding_mode="zeros", align_corners=False)[0]


def bev_aug_matrix(flip_x: bool, flip_y: bool) -> np.ndarray:
    """4x4 BEV augmentation on ego points: mirror x and/or y."""
    return np.diag([-1.0 if flip_x else 1.0, -1.0 if flip_y else 1.0, 1.0, 1.0])


def flip_volume(volume: np.ndarray, flip_x: bool, flip_y: bool) -> np.ndarray:
    """Apply the BEV flips to an (X, Y, Z) label or mask volume on a grid symmetric about x = y = 0."""
    if flip_x:
        volume = volume[::-1]
    if flip_y:
        volume = volume[:, ::-1]
    return np.ascontiguousarray(volume)
