"""Readers with clear errors: Occ3D labels, nuScenes LiDAR and lidarseg files, images."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from radocc.classes import FREE


def load_labels(path: str | Path, shape: tuple[int, int, int] | None = None) -> dict[str, np.ndarray]:
    """Occ3D ``labels.npz`` -> semantics, mask_camera, mask_lidar (uint8 (X, Y, Z)), validated."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: Occ3D labels not found")
    try:
        with np.load(path) as d:
            data = {k: d[k] for k in d.files}
    except Exception as err:
        raise ValueError(f"{path}: not a readable .npz ({type(err).__name__}: {err})") from err
    for key in ("semantics", "mask_camera", "mask_lidar"):
        if key not in data:
            raise ValueError(f"{path}: missing '{key}' (has {sorted(data)})")
        a = data[key]
        if a.ndim != 3 or (shape is not None and tuple(a.shape) != tuple(shape)):
            raise ValueError(f"{path}: '{key}' has shape {a.shape}, expected {shape or '(X, Y, Z)'}")
        if a.dtype != np.uint8:
            raise ValueError(f"{path}: '{key}' has dtype {a.dtype}, expected uint8")
    if data["semantics"].max(initial=0) > FREE:
        raise ValueError(f"{path}: 'semantics' has label {int(data['semantics'].max())}, expected 0..{FREE}")
    for key in ("mask_camera", "mask_lidar"):
        if data[key].max(initial=0) > 1:
            raise ValueError(f"{path}: '{key}' must be 0/1, has {int(data[key].max())}")
    return data


def load_points(path: str | Path, dims: int = 5) -> np.ndarray:
    """nuScenes ``.pcd.bin``: float32 (N, 5) x, y, z, intensity, ring."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: LiDAR file not found")
    raw = np.fromfile(path, dtype=np.float32)
    if raw.size % dims:
        raise ValueError(f"{path}: {raw.size * 4} bytes is not a whole number of {dims}-float points")
    pts = raw.reshape(-1, dims)
    if len(pts) == 0:
        raise ValueError(f"{path}: empty point cloud (0 points)")
    if not np.isfinite(pts[:, :3]).all():
        raise ValueError(f"{path}: LiDAR points contain NaN or inf")
    return pts


def load_lidarseg(path: str | Path, num_points: int) -> np.ndarray:
    """nuScenes-lidarseg ``.bin``: uint8 raw class per point; length must match the point cloud."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: lidarseg labels not found")
    lab = np.fromfile(path, dtype=np.uint8)
    if lab.size != num_points:
        raise ValueError(f"{path}: {lab.size} labels for {num_points} points")
    if lab.max(initial=0) > 31:
        raise ValueError(f"{path}: raw lidarseg label {int(lab.max())} outside 0..31")
    return lab


def load_image(path: str | Path) -> np.ndarray:
    """RGB uint8 (H, W, 3)."""
    from PIL import Image, UnidentifiedImageError

    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: image not found")
    try:
        with Image.open(path) as im:
            return np.asarray(im.convert("RGB"))
    except (UnidentifiedImageError, OSError) as err:
        raise ValueError(f"{path}: image does not decode ({err})") from err
