"""Dataset and collate: multi-view images with the paper's augmentations, history frames, LiDAR,
Occ3D labels and masks, segments, and lidarseg points — for the real Occ3D-nuScenes and the
synthetic world alike (both through an index from :mod:`radocc.data.index`)."""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import Tensor
from torch.utils.data import Dataset

from radocc.data.augment import AugConfig, bev_aug_matrix, flip_volume, sample_image_aug, warp_image
from radocc.data.cameras import CAMERA_NAMES
from radocc.data.io import load_image, load_labels, load_lidarseg, load_points
from radocc.data.index import load_index
from radocc.data.synth.nuscenes_schema import RAW_TO_LIDARSEG16
from radocc.ops import VoxelGrid
from radocc.segments.maps import instance_segments, load_segment_map, warp_segment_map

IMAGENET_MEAN = torch.tensor([0.485, 0.456, 0.406])[:, None, None]
IMAGENET_STD = torch.tensor([0.229, 0.224, 0.225])[:, None, None]
_RAW16 = np.zeros(32, np.int64)
for _raw, _c in RAW_TO_LIDARSEG16.items():
    _RAW16[_raw] = _c


@dataclass
class DataConfig:
    """What a sample holds.

    Attributes:
        grid: voxel grid of the labels (BEV flips need it symmetric about x = y = 0).
        input_size: (H, W) of the network's images.
        history: number of previous frames (paper: 3 on val, 8 on test).
        lidar: load LiDAR points (the teacher's input). sweeps: previous sweeps to merge.
        segments: ``"instance"`` (the data set's instance maps), a folder of precomputed maps
            (``radocc segments`` output for ``<dataroot>/samples``), or None.
        aug: augmentation ranges (train mode only).
    """

    grid: VoxelGrid = field(default_factory=VoxelGrid.occ3d)
    input_size: tuple[int, int] = (256, 704)
    history: int = 0
    lidar: bool = True
    sweeps: int = 0
    segments: str | None = None
    aug: AugConfig = field(default_factory=AugConfig)


class OccDataset(Dataset):
    """Samples of one split. ``train=True`` draws the image and BEV augmentations; eval draws none."""

    def __init__(self, index: str | Path | dict, split: str, config: DataConfig, train: bool = False, seed: int = 0):
        self.index = load_index(index) if not isinstance(index, dict) else index
        if split not in self.index["splits"]:
            raise ValueError(f"split {split!r} not in the index (has {sorted(self.index['splits'])})")
        self.samples = self.index["splits"][split]
        self.by_token = {s["token"]: s for recs in self.index["splits"].values() for s in recs}
        self.root = Path(self.index["dataroot"])
        self.occ_root = Path(self.index["occ3d_root"])
        self.cfg, self.train, self.seed, self.epoch = config, train, seed, 0
        g = config.grid
        self.symmetric = all(abs(g.lower[a] + g.upper[a]) < 1e-6 for a in (0, 1))

    def __len__(self) -> int:
        return len(self.samples)

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def _history(self, rec: dict) -> list[dict]:
        out, cur = [], rec
        for _ in range(self.cfg.history):
            prev = self.by_token.get(cur["prev"]) if cur["prev"] else None
            cur = prev or cur  # at a scene start, repeat the earliest frame (as BEVDet does)
            out.append(cur)
        return out

    def _images(self, rec: dict, augs: list[np.ndarray]) -> Tensor:
        h, w = self.cfg.input_size
        imgs = []
        for cam, A in zip(CAMERA_NAMES, augs):
            img = torch.from_numpy(load_image(self.root / rec["cams"][cam]["file"]).copy()).permute(2, 0, 1).float() / 255.0
            imgs.append((warp_image(img, torch.from_numpy(A), (h, w)) - IMAGENET_MEAN) / IMAGENET_STD)
        return torch.stack(imgs)

    def _lidar_ego(self, rec: dict) -> tuple[np.ndarray, np.ndarray]:
        """Keyframe LiDAR points in the ego frame (N, 5: x, y, z, intensity, time lag) and raw points."""
        raw = load_points(self.root / rec["lidar"]["file"])
        l2e = np.array(rec["lidar"]["lidar2ego"])
        pts = raw[:, :3].astype(np.float64) @ l2e[:3, :3].T + l2e[:3, 3]
        out = [np.concatenate([pts, raw[:, 3:4], np.zeros((len(pts), 1))], 1)]
        e2g_inv = np.linalg.inv(np.array(rec["lidar"]["ego2global"]))
        for sw in rec["lidar"]["sweeps"][: self.cfg.sweeps]:
            p = load_points(self.root / sw["file"])
            T = e2g_inv @ np.array(sw["ego2global"]) @ np.array(sw["lidar2ego"])
            q = p[:, :3].astype(np.float64) @ T[:3, :3].T + T[:3, 3]
            lag = (rec["lidar"]["timestamp"] - sw["timestamp"]) * 1e-6
            out.append(np.concatenate([q, p[:, 3:4], np.full((len(q), 1), lag)], 1))
        return np.concatenate(out).astype(np.float32), raw

    def __getitem__(self, item: int | tuple[int, int]) -> dict:
        """``item`` is a sample index, or ``(epoch, index)`` (what the training sampler yields) so
        that each pass over the data draws new augmentations, reproducibly."""
        epoch, i = item if isinstance(item, tuple) else (self.epoch, item)
        rec = self.samples[i]
        rng = np.random.default_rng([self.seed, epoch, i]) if self.train else None
        h, w = self.cfg.input_size
        augs = [sample_image_aug(rng, (rec["cams"][c]["height"], rec["cams"][c]["width"]), (h, w), self.cfg.aug)
                for c in CAMERA_NAMES]
        flip_x = flip_y = False
        if rng is not None and self.symmetric:
            flip_x, flip_y = bool(rng.random() < self.cfg.aug.bev_flip_p), bool(rng.random() < self.cfg.aug.bev_flip_p)
        bda = bev_aug_matrix(flip_x, flip_y)
        labels = load_labels(self.occ_root / rec["occ3d"], self.cfg.grid.shape)
        out = {
            "token": rec["token"],
            "images": self._images(rec, augs),
            "img_aug": torch.from_numpy(np.stack(augs)).float(),
            "K": torch.tensor([rec["cams"][c]["K"] for c in CAMERA_NAMES], dtype=torch.float32),
            "cam2ego": torch.tensor([rec["cams"][c]["cam2ego"] for c in CAMERA_NAMES], dtype=torch.float32),
            "bda": torch.from_numpy(bda).float(),
            "semantics": torch.from_numpy(flip_volume(labels["semantics"], flip_x, flip_y)).long(),
            "mask_camera": torch.from_numpy(flip_volume(labels["mask_camera"], flip_x, flip_y)).bool(),
            "mask_lidar": torch.from_numpy(flip_volume(labels["mask_lidar"], flip_x, flip_y)).bool(),
        }
        if self.cfg.history:
            e2g_cur = np.array(rec["lidar"]["ego2global"])
            hist = self._history(rec)
            out["history_images"] = torch.stack([self._images(hr, augs) for hr in hist])
            rel = [bda @ np.linalg.inv(e2g_cur) @ np.array(hr["lidar"]["ego2global"]) @ np.linalg.inv(bda) for hr in hist]
            out["history_poses"] = torch.from_numpy(np.stack(rel)).float()  # history ego -> current ego (BEV-augmented)
        if self.cfg.lidar or rec.get("lidarseg"):
            pts, raw = self._lidar_ego(rec)
            pts[:, :3] = pts[:, :3] @ bda[:3, :3].T
            if self.cfg.lidar:
                out["points"] = torch.from_numpy(pts)
            if rec.get("lidarseg"):
                lab = load_lidarseg(self.root / rec["lidarseg"], len(raw))
                out["lidarseg_points"] = torch.from_numpy(pts[: len(raw), :3].copy())
                out["lidarseg_labels"] = torch.from_numpy(_RAW16[lab])
        if self.cfg.segments:
            segs = []
            for cam, A in zip(CAMERA_NAMES, augs):
                name = Path(rec["cams"][cam]["file"])
                if self.cfg.segments == "instance":
                    seg = instance_segments(np.load(self.root / "instances" / cam / f"{name.stem}.npy"), background=-1)
                else:
                    seg = load_segment_map(Path(self.cfg.segments) / cam / f"{name.stem}.npy",
                                           (rec["cams"][cam]["height"], rec["cams"][cam]["width"]))
                segs.append(warp_segment_map(torch.from_numpy(seg), torch.from_numpy(A), (h, w)))
            out["segments"] = torch.stack(segs)
        return out


def collate(samples: list[dict]) -> dict:
    """Stack fixed-size fields; variable-size ones (points, lidarseg) stay lists."""
    out = {}
    for key in samples[0]:
        vals = [s[key] for s in samples]
        if key in ("points", "lidarseg_points", "lidarseg_labels", "token"):
            out[key] = vals
        else:
            out[key] = torch.stack(vals)
    return out
