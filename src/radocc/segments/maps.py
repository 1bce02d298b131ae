"""Segment maps: resolving overlapping masks, instance maps, warping by image augmentation, files."""
from __future__ import annotations

import os
from pathlib import Path
from typing import Sequence

import numpy as np
import torch
from torch import Tensor


def masks_to_segment_map(masks: Sequence[np.ndarray], shape: tuple[int, int] | None = None) -> np.ndarray:
    """Resolve overlapping binary masks into one integer map: small masks are drawn over large ones.

    Args:
        masks: M boolean (H, W) masks (e.g. SAM's ``segmentation`` fields).
        shape: (H, W), needed when ``masks`` is empty.
    Returns:
        int32 (H, W): the index (0..M-1, in the given order) of the smallest mask covering each
        pixel, -1 where none does.
    """
    if len(masks) == 0:
        if shape is None:
            raise ValueError("masks_to_segment_map: no masks and no shape given")
        return np.full(shape, -1, dtype=np.int32)
    h, w = masks[0].shape
    out = np.full((h, w), -1, dtype=np.int32)
    areas = np.array([int(np.count_nonzero(m)) for m in masks])
    for i in np.argsort(-areas, kind="stable"):  # largest first, so smaller ones overwrite
        m = np.asarray(masks[i], dtype=bool)
        if m.shape != (h, w):
            raise ValueError(f"mask {i} has shape {m.shape}, expected {(h, w)}")
        out[m] = i
    return out


def instance_segments(instance_map: np.ndarray, background: int = 0) -> np.ndarray:
    """A data set's per-pixel instance ids -> segment map: ids renumbered 0..M-1, background -1."""
    ids = np.asarray(instance_map)
    if ids.ndim != 2:
        raise ValueError(f"instance map must be (H, W), got shape {ids.shape}")
    uniq, inv = np.unique(ids, return_inverse=True)
    inv = inv.reshape(ids.shape).astype(np.int32)
    fg = uniq != background
    remap = np.full(len(uniq), -1, dtype=np.int32)
    remap[fg] = np.arange(int(fg.sum()), dtype=np.int32)
    return remap[inv]


def warp_segment_map(segments: Tensor, img_aug: Tensor, out_size: tuple[int, int]) -> Tensor:
    """Warp a segment map of the original image into the augmented image, nearest sampling.

    Args:
        segments: (H0, W0) or (N, H0, W0) integer map(s) of the original image(s).
        img_aug: (3, 3) or (N, 3, 3) original -> augmented pixel transform.
        out_size: (H, W) of the augmented image.
    Returns:
        (H, W) or (N, H, W) int64: for each augmented pixel centre, the segment at the original
        pixel it comes from; -1 where it comes from outside the original image.
    """
    single = segments.dim() == 2
    seg = segments[None] if single else segments
    A = img_aug[None] if img_aug.dim() == 2 else img_aug
    n, h0, w0 = seg.shape
    if A.shape != (n, 3, 3):
        raise ValueError(f"img_aug must be (3, 3) or ({n}, 3, 3), got {tuple(img_aug.shape)}")
    h, w = out_size
    v, u = torch.meshgrid(torch.arange(h, dtype=torch.float64) + 0.5, torch.arange(w, dtype=torch.float64) + 0.5,
                          indexing="ij")
    p = torch.stack([u, v, torch.ones_like(u)], dim=-1).reshape(-1, 3)  # (HW, 3)
    src = torch.linalg.solve(A.double()[:, None], p[None, :, :, None]).squeeze(-1)  # (N, HW, 3)
    x = torch.floor(src[..., 0] / src[..., 2]).long()
    y = torch.floor(src[..., 1] / src[..., 2]).long()
    inside = (x >= 0) & (x < w0) & (y >= 0) & (y < h0)
    flat = (y.clamp(0, h0 - 1) * w0 + x.clamp(0, w0 - 1))
    vals = torch.gather(seg.reshape(n, -1).long(), 1, flat)
    out = torch.where(inside, vals, torch.full_like(vals, -1)).reshape(n, h, w)
    return out[0] if single else out


def save_segment_map(path: str | Path, segments: np.ndarray) -> None:
    """Write an int32 map as .npy atomically (a kill mid-write never leaves a partial file)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        np.save(f, np.asarray(segments, dtype=np.int32))
    os.replace(tmp, path)


def load_segment_map(path: str | Path, shape: tuple[int, int] | None = None) -> np.ndarray:
    """Read a map written by :func:`save_segment_map`, checking its dtype and (optionally) shape."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: segment map not found")
    try:
        seg = np.load(path, allow_pickle=False)
    except Exception as err:
        raise ValueError(f"{path}: not a readable .npy segment map ({type(err).__name__}: {err})") from err
    if seg.ndim != 2 or not np.issubdtype(seg.dtype, np.integer):
        raise ValueError(f"{path}: segment map must be an integer (H, W) array, got {seg.dtype} {seg.shape}")
    if shape is not None and tuple(seg.shape) != tuple(shape):
        raise ValueError(f"{path}: segment map is {seg.shape}, the image is {tuple(shape)}")
    return seg.astype(np.int32)
