"""Export the camera-only student for deployment: cameras fixed at export time, images in, logits out.

No LiDAR and no teacher code is on this path. Both formats come from ``torch.export``, the exporter
PyTorch recommends since 2.9: ONNX through ``torch.onnx.export(..., dynamo=True)`` (opset 20, checked
with ONNX Runtime; it needs ``onnxscript``, pinned in pyproject.toml), or the ExportedProgram itself
as a ``.pt2`` file (``torch.export.save``; load it with ``torch.export.load(path).module()``). The
legacy TorchScript exporters (``torch.onnx.export(dynamo=False)``, ``torch.jit.trace``) are
deprecated and no longer used: every op of the deployed student exports through ``torch.export``.
"""
from __future__ import annotations

from pathlib import Path

import torch
import torch.nn as nn
from torch import Tensor

from radocc.models.student import CameraStudent, camera_aware_input
from radocc.ops.voxel_pool import frustum_points, voxel_pool_index


class DeployedStudent(nn.Module):
    """The student with its camera geometry baked in: ``forward(images (1, N, 3, H, W)) -> logits``."""

    def __init__(self, student: CameraStudent, K: Tensor, cam2ego: Tensor, img_aug: Tensor | None = None) -> None:
        """K (N, 3, 3), cam2ego (N, 4, 4), img_aug (N, 3, 3) of the deployed rig (batch 1)."""
        super().__init__()
        if student.depth_oracle:
            raise ValueError("a [student] depth_oracle student takes LiDAR depth beside the images: it is a diagnostic "
                             "and is not exported")
        if student.history or student.stereo:
            raise ValueError("export supports students without history frames (history = 0, stereo = false)")
        self.s = student.eval()
        n = K.shape[0]
        h, w = student.image_size
        img_aug = torch.eye(3).expand(n, 3, 3) if img_aug is None else img_aug
        fh, fw = student.lift_shape((h, w))
        with torch.no_grad():
            pts = frustum_points(K[None], cam2ego[None], img_aug[None], torch.eye(4)[None], (fh, fw), (h, w), student.view.depths)
            index, inside = voxel_pool_index(pts, student.grid)
        # Voxel pooling as gathers only: points sorted by voxel, a float64 cumulative sum, and per
        # voxel the difference at its run's end and start (ONNX ScatterND mis-adds duplicate indices).
        idx = torch.where(inside.reshape(-1), index.reshape(-1), torch.full_like(index.reshape(-1), student.grid.num_voxels))
        order = torch.argsort(idx, stable=True)
        counts = torch.bincount(idx, minlength=student.grid.num_voxels + 1)[: student.grid.num_voxels]
        ends = torch.cumsum(counts, 0)
        self.register_buffer("order", order)
        self.register_buffer("starts", ends - counts)
        self.register_buffer("ends", ends)
        cam = None  # a camera-aware lift's camera vectors, constants of the rig
        if student.view.camera_aware:
            cam = camera_aware_input(K[None], cam2ego[None], img_aug[None], torch.eye(4)[None], (h, w))[0]
        self.register_buffer("cam", cam)

    def forward(self, images: Tensor) -> Tensor:
        s = self.s
        _, lifted = s.view.lift(s.features(images).flatten(0, 1), cam=self.cam)
        c = s.view.out_channels
        pts = lifted.reshape(-1, c)[self.order].double()  # (M, C), sorted by voxel (batch 1)
        cs = torch.cat([pts.new_zeros(1, c), torch.cumsum(pts, 0)], 0)
        vol = (cs[self.ends] - cs[self.starts]).float()  # (V, C)
        vol = s.view.finish(vol.view(1, *s.grid.shape, c).permute(0, 4, 1, 2, 3))
        return s.decoder(s.encoder(vol))


class DeployedTPVStudent(nn.Module):
    """The TPV student with its rig baked in: the reference points' projections are constants,
    ``forward(images (1, N, 3, H, W)) -> logits`` (the dense volume at the voxel centres)."""

    def __init__(self, student, K: Tensor, cam2ego: Tensor, img_aug: Tensor | None = None) -> None:
        super().__init__()
        self.s = student.eval()
        n = K.shape[0]
        img_aug = torch.eye(3).expand(n, 3, 3) if img_aug is None else img_aug
        with torch.no_grad():
            ref, hit = student.reference_pixels(K[None], cam2ego[None], img_aug[None], torch.eye(4)[None])
        self.register_buffer("ref", ref)
        self.register_buffer("hit", hit)

    def forward(self, images: Tensor) -> Tensor:
        s = self.s
        return s.dense_logits(s.planes(images, None, None, None, None, refs=(self.ref, self.hit)))[0]


def export_student(student, K: Tensor, cam2ego: Tensor, out: str | Path, fmt: str = "onnx") -> Path:
    """Write the deployed student as ONNX (``fmt="onnx"``) or a ``torch.export`` program (``"pt2"``).

    Args:
        student: the camera-only student (``CameraStudent`` without history frames, or ``TPVStudent``);
            K (N, 3, 3), cam2ego (N, 4, 4): the rig.
        out: the file to write. Returns its path.
    """
    if fmt not in ("onnx", "pt2"):
        raise ValueError(f"format must be 'onnx' or 'pt2', got {fmt!r}")
    from radocc.models.tpv import TPVStudent

    # built before anything is written: a student it cannot deploy is refused there
    model = (DeployedTPVStudent if isinstance(student, TPVStudent) else DeployedStudent)(student, K, cam2ego).eval()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    h, w = student.image_size
    example = torch.randn(1, K.shape[0], 3, h, w)
    with torch.no_grad():
        if fmt == "onnx":
            torch.onnx.export(model, (example,), str(out), input_names=["images"], output_names=["logits"], dynamo=True,
                              verbose=False)
        else:
            torch.export.save(torch.export.export(model, (example,)), str(out))
    return out
