"""``radocc render``: render an Occ3D label file from the six cameras to a PNG (depth + semantics)."""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from radocc.classes import FREE, NUM_CLASSES
from radocc.data.cameras import CAMERA_NAMES, nuscenes_rig
from radocc.data.io import load_labels
from radocc.ops import Rays, VoxelGrid, density_from_labels, generate_rays, render_volume


def render_labels(
    semantics: np.ndarray, grid: VoxelGrid, height: int, width: int, camera_height: float | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Depth (6, H, W) and class (6, H, W) of a label volume seen from the nuScenes-like rig."""
    labels = torch.from_numpy(semantics.astype(np.int64))
    dens = density_from_labels(labels[None])
    onehot = F.one_hot(labels, NUM_CLASSES).permute(3, 0, 1, 2)[None, :FREE].float()
    K, T = nuscenes_rig(height, width)
    if camera_height is not None:
        T[:, 2, 3] = camera_height
    o, d = generate_rays(K[None], T[None], height, width)
    n = o.numel() // 3
    rays = Rays(o.reshape(-1, 3), d.reshape(-1, 3), torch.zeros(n, dtype=torch.long), torch.zeros(n, dtype=torch.long))
    out = render_volume(dens, onehot, rays, grid, sampler="voxel")
    depth = torch.where(out.escaped < 0.5, out.depth, torch.nan).view(6, height, width)
    cls = torch.where(out.escaped < 0.5, out.semantics.argmax(-1), FREE).view(6, height, width)
    return depth.numpy(), cls.numpy()


def run(args: argparse.Namespace) -> int:
    from radocc.vis.figures import camera_grid_figure

    grid = VoxelGrid.occ3d()
    data = load_labels(args.labels, grid.shape)
    depth, cls = render_labels(data["semantics"], grid, args.height, args.width, args.camera_height)
    out = Path(args.out)
    camera_grid_figure(depth, cls, CAMERA_NAMES, out, title=f"{args.labels}: rendered depth and class")
    print(f"wrote {out}")
    return 0


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("render", help="render an Occ3D labels.npz from six nuScenes-like cameras to a PNG")
    p.add_argument("--labels", required=True, help="path to an Occ3D labels.npz")
    p.add_argument("--out", default="render.png", help="output PNG")
    p.add_argument("--height", type=int, default=192)
    p.add_argument("--width", type=int, default=352)
    p.add_argument("--camera-height", type=float, default=None, help="override the cameras' height (m)")
    p.set_defaults(func=run)
