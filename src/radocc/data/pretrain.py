"""Camera images with per-pixel class (and z-depth) labels, for ``radocc pretrain``: the 2D task the
student's image backbone is pretrained on (the embedded stand-in for ImageNet/nuImages)."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from torch import Tensor
from torch.utils.data import Dataset

from radocc.data.augment import AugConfig, sample_image_aug, warp_image
from radocc.data.cameras import CAMERA_NAMES
from radocc.data.dataset import IMAGENET_MEAN, IMAGENET_STD
from radocc.data.index import load_index
from radocc.data.io import load_image
from radocc.segments.maps import warp_segment_map

IGNORE = -1
"""Label of pixels that come from outside the original image (augmentation borders)."""


def pixel_classes(instances: np.ndarray, sky: int) -> np.ndarray:
    """Per-pixel class of an ``instances/`` map (instance * 32 + Occ3D class, -1 = sky): the Occ3D
    class, and ``sky`` where nothing was hit."""
    inst = np.asarray(instances).astype(np.int64)
    return np.where(inst >= 0, inst % 32, sky)


def label_paths(root: Path, rec: dict, cam: str) -> tuple[Path, Path]:
    """The ``instances/`` and ``depth/`` files of one camera image of a synthetic world."""
    stem = Path(rec["cams"][cam]["file"]).stem
    return root / "instances" / cam / f"{stem}.npy", root / "depth" / cam / f"{stem}.npy"


def check_pretrain_labels(index: str | Path | dict, split: str = "train", depth: bool = False) -> None:
    """Raise one line naming the command that writes them if the split's images lack their
    ``instances/`` (or, with ``depth``, ``depth/``) maps."""
    idx = load_index(index) if not isinstance(index, dict) else index
    root = Path(idx["dataroot"])
    recs = idx["splits"].get(split, [])
    if not recs:
        raise ValueError(f"the index has no {split!r} samples to pretrain on")
    for rec in recs:
        for cam in CAMERA_NAMES:
            inst, dep = label_paths(root, rec, cam)
            if not inst.exists():
                raise FileNotFoundError(f"{inst} is missing: radocc pretrain needs the per-pixel instance maps that "
                                        f"`radocc synth` writes (instances/CAM_*/<image>.npy) for every training image")
            if depth and not dep.exists():
                raise FileNotFoundError(f"{dep} is missing: the depth head needs the z-depth maps that `radocc synth` "
                                        f"writes (depth/CAM_*/<image>.npy); or set [pretrain] depth_weight "
                                        f"and lift_depth_weight to 0")


class ImageSegDataset(Dataset):
    """Every camera image of a split as ``{"image": (3, H, W), "classes": (H, W) int64, "depth": (H, W)}``.

    ``classes`` holds the Occ3D class (0-16), ``sky`` (default 17, the free class's slot) where the
    camera sees nothing, and -1 (:data:`IGNORE`) outside the augmented image; ``depth`` holds the
    z-depth in metres (inf = sky, 0 = outside). Items are ``i`` or ``(epoch, i)`` with
    ``i = sample * 6 + camera``; training draws the student's image augmentation seeded by
    ``(seed, epoch, i)``, so the stream is reproducible.
    """

    def __init__(self, index: str | Path | dict, split: str, input_size: tuple[int, int], train: bool = False,
                 aug: AugConfig | None = None, seed: int = 0, sky: int = 17, depth: bool = False) -> None:
        self.index = load_index(index) if not isinstance(index, dict) else index
        if split not in self.index["splits"]:
            raise ValueError(f"split {split!r} not in the index (has {sorted(self.index['splits'])})")
        self.samples = self.index["splits"][split]
        self.root = Path(self.index["dataroot"])
        self.input_size, self.train, self.seed, self.sky, self.depth = tuple(input_size), train, seed, sky, depth
        self.aug = aug or AugConfig()

    def __len__(self) -> int:
        return len(self.samples) * len(CAMERA_NAMES)

    def __getitem__(self, item: int | tuple[int, int]) -> dict[str, Tensor]:
        epoch, i = item if isinstance(item, tuple) else (0, item)
        rec, cam = self.samples[i // len(CAMERA_NAMES)], CAMERA_NAMES[i % len(CAMERA_NAMES)]
        rng = np.random.default_rng([self.seed, epoch, i]) if self.train else None
        h0, w0 = rec["cams"][cam]["height"], rec["cams"][cam]["width"]
        A = torch.from_numpy(sample_image_aug(rng, (h0, w0), self.input_size, self.aug))
        img = torch.from_numpy(load_image(self.root / rec["cams"][cam]["file"]).copy()).permute(2, 0, 1).float() / 255.0
        out = {"image": (warp_image(img, A, self.input_size) - IMAGENET_MEAN) / IMAGENET_STD}
        inst_path, depth_path = label_paths(self.root, rec, cam)
        classes = pixel_classes(np.load(inst_path), self.sky)
        if classes.shape != (h0, w0):
            raise ValueError(f"{inst_path}: instance map {classes.shape} does not match its image ({h0}, {w0})")
        # nearest sampling of the source pixel index, then one gather for every per-pixel label
        src = warp_segment_map(torch.arange(h0 * w0).view(h0, w0), A, self.input_size)
        inside = src >= 0
        out["classes"] = torch.where(inside, torch.from_numpy(classes).reshape(-1)[src.clamp(min=0)], IGNORE)
        if self.depth:
            d = torch.from_numpy(np.load(depth_path).astype(np.float32)).reshape(-1)
            out["depth"] = torch.where(inside, d[src.clamp(min=0)], 0.0)
        return out
