"""Test-time augmentation (paper supp.): image flip, BEV flips and image scales 0.96 / 1.04; the class
probabilities of all views are averaged in the ego frame.

Each view transforms an evaluation batch: the images are warped by an extra 3x3 pixel transform ``M``
(flip about the image centre, or scale about it) and ``img_aug`` becomes ``M @ img_aug``, so the
model's rays stay right; a BEV flip mirrors the LiDAR points and composes ``bda``, and the predicted
volume is mirrored back before averaging.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from radocc.data.augment import warp_image


@dataclass(frozen=True)
class TTAView:
    """One test-time view."""

    image_flip: bool = False
    """Mirror every image left-right."""
    flip_x: bool = False
    """Mirror the ego frame's x axis (BEV flip)."""
    flip_y: bool = False
    """Mirror the ego frame's y axis (BEV flip)."""
    scale: float = 1.0
    """Image zoom about the image centre."""


PAPER_VIEWS = (TTAView(), TTAView(image_flip=True), TTAView(flip_x=True), TTAView(flip_y=True),
               TTAView(scale=0.96), TTAView(scale=1.04))


def _pixel_transform(view: TTAView, h: int, w: int) -> Tensor:
    M = torch.eye(3, dtype=torch.float64)
    cx, cy = w / 2.0, h / 2.0
    if view.scale != 1.0:
        S = torch.tensor([[view.scale, 0, cx * (1 - view.scale)], [0, view.scale, cy * (1 - view.scale)], [0, 0, 1]],
                         dtype=torch.float64)
        M = S @ M
    if view.image_flip:
        M = torch.tensor([[-1.0, 0, w], [0, 1, 0], [0, 0, 1]], dtype=torch.float64) @ M
    return M


def apply_view(batch: dict, view: TTAView) -> dict:
    """The batch as the model sees it under ``view`` (a new dict; the input is not modified)."""
    out = dict(batch)
    h, w = batch["images"].shape[-2:]
    M = _pixel_transform(view, h, w)
    if not torch.equal(M, torch.eye(3, dtype=torch.float64)):
        imgs = batch["images"]
        flat = imgs.reshape(-1, *imgs.shape[-3:])
        out["images"] = torch.stack([warp_image(im, M.to(im.dtype), (h, w)) for im in flat]).view_as(imgs)
        out["img_aug"] = (M.float() @ batch["img_aug"].float())
        if "history_images" in batch:
            hi = batch["history_images"]
            flat = hi.reshape(-1, *hi.shape[-3:])
            out["history_images"] = torch.stack([warp_image(im, M.to(im.dtype), (h, w)) for im in flat]).view_as(hi)
    if view.flip_x or view.flip_y:
        F = torch.diag(torch.tensor([-1.0 if view.flip_x else 1.0, -1.0 if view.flip_y else 1.0, 1.0, 1.0]))
        out["bda"] = F @ batch["bda"]
        if "points" in batch:
            out["points"] = [torch.cat([p[:, :3] @ F[:3, :3].T, p[:, 3:]], 1) for p in batch["points"]]
        if "history_poses" in batch:
            out["history_poses"] = F @ batch["history_poses"] @ F
    return out


def unflip(volume: Tensor, view: TTAView) -> Tensor:
    """Mirror a (B, C, X, Y, Z) prediction made under ``view`` back into the evaluation frame."""
    dims = ([2] if view.flip_x else []) + ([3] if view.flip_y else [])
    return volume.flip(dims) if dims else volume


def predict_probs_tta(predict, batch: dict, views=PAPER_VIEWS, grid=None) -> Tensor:
    """Mean class probabilities (B, C+1, X, Y, Z) over ``views``; ``predict(batch) -> logits``.

    BEV flips need a grid symmetric about x = y = 0 (``grid`` given, checked)."""
    if grid is not None and any(v.flip_x or v.flip_y for v in views):
        lo, hi = grid.lower, grid.upper
        if abs(lo[0] + hi[0]) > 1e-6 or abs(lo[1] + hi[1]) > 1e-6:
            raise ValueError(f"TTA BEV flips need a grid symmetric about x = y = 0, got {lo} .. {hi}")
    total = None
    for view in views:
        p = unflip(predict(apply_view(batch, view)).softmax(1), view)
        total = p if total is None else total + p
    return total / len(views)
