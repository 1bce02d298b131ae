"""The image backbone + neck with a light 2D head (``radocc pretrain``), and loading its weights into
a student or a teacher's camera branch."""
from __future__ import annotations

from pathlib import Path

import torch.nn as nn
import torch.nn.functional as F
from torch import Tensor

from radocc.models.config import ModelConfig
from radocc.models.layers import FPNNeck, ImageBackbone, load_checkpoint_file, state_mismatches
from radocc.models.student import lift_from_config, upsample_for_lift

PRETRAINED_PARTS = ("backbone", "neck")
"""The submodules a pretraining checkpoint hands to a student (``CameraStudent.backbone`` / ``.neck``)."""
LIFT_PART = "view"
"""The submodule a pretraining with a lift depth head (``[pretrain] lift_depth_weight``) also hands over
(``CameraStudent.view``), to each model that has one."""


def check_lift_pretrainable(s) -> None:
    """Refuse a [student] table (:class:`~radocc.models.config.StudentConfig`) whose lift ``radocc pretrain``
    cannot train from single images: a stereo lift needs the previous keyframe, a camera-aware one the
    camera's geometry."""
    if s.stereo or s.camera_aware:
        raise ValueError("[pretrain] lift_depth_weight > 0 pretrains the lift from single images: not with "
                         "[student] stereo or camera_aware")


class SegmentationNet(nn.Module):
    """The student's ``ImageBackbone`` + ``FPNNeck`` (same names, so their weights move over key for
    key) and a head on the neck's features (stride ``neck_stride``): 3x3 conv, BN, ReLU, then 1x1 to ``num_classes`` class
    logits (+ 1 log-depth channel when ``depth``), upsampled bilinearly to the input size.

    ``lift_depth=True`` adds the student's lift (``view``, :func:`~radocc.models.student.lift_from_config`) on
    the neck's features, upsampled by ``[student] lift_upsample`` as the student's are; only its depth
    distribution is used. Refused for a stereo or camera-aware lift, whose depth needs a previous frame or
    the camera's geometry.

    ``forward(images (B, 3, H, W))`` -> ``{"logits": (B, num_classes, H, W)[, "log_depth": (B, H, W)]
    [, "lift_depth": (B, D, h, w)]}``, the last the lift's softmax over its D depth bins at the lift's
    feature size (h, w).
    """

    def __init__(self, cfg: ModelConfig, depth: bool = False, lift_depth: bool = False) -> None:
        super().__init__()
        s, p = cfg.student, cfg.pretrain
        self.backbone = ImageBackbone.for_student(s, frozen=False)  # pretraining trains every stage
        self.neck = FPNNeck(self.backbone.out_channels, s.neck_channels, s.channels_last)
        self.num_classes, self.depth = s.num_classes, depth
        self.head = nn.Sequential(nn.Conv2d(s.neck_channels, p.head_channels, 3, padding=1, bias=False),
                                  nn.BatchNorm2d(p.head_channels), nn.ReLU(inplace=True),
                                  nn.Conv2d(p.head_channels, s.num_classes + int(depth), 1))
        self.view, self.lift_upsample = None, s.lift_upsample
        if lift_depth:
            check_lift_pretrainable(s)

            self.view = lift_from_config(s, cfg.grid.build())

    def forward(self, images: Tensor) -> dict[str, Tensor]:
        f = self.neck(*self.backbone(images))
        y = F.interpolate(self.head(f), size=images.shape[-2:], mode="bilinear", align_corners=False)
        out = {"logits": y[:, : self.num_classes]}
        if self.depth:
            out["log_depth"] = y[:, self.num_classes]
        if self.view is not None:
            out["lift_depth"] = self.view.depth_distribution(upsample_for_lift(f, self.lift_upsample))
        return out


def pretrained_state(path: str | Path, parts: tuple[str, ...] | None = PRETRAINED_PARTS) -> tuple[dict, dict[str, Tensor]]:
    """The resolved config (a dict) and the weights of a ``radocc pretrain`` checkpoint: those of
    ``parts`` (default the backbone + neck), or of the whole :class:`SegmentationNet` (``None``)."""
    path = Path(path)
    ckpt = load_checkpoint_file(path, " (write one with `radocc pretrain`)")
    hp = ckpt.get("hyper_parameters", {}) if isinstance(ckpt, dict) else {}
    if hp.get("stage") != "pretrain" or "state_dict" not in ckpt:
        raise ValueError(f"{path}: not a `radocc pretrain` checkpoint (stage {hp.get('stage')!r}); ImageNet weights "
                         f"go in [student] backbone_weights instead")
    prefixes = tuple(f"model.{part}." for part in parts) if parts else ("model.",)
    state = {k[len("model."):]: v for k, v in ckpt["state_dict"].items() if k.startswith(prefixes)}
    return hp.get("config", {}), state


def load_pretrained(model: nn.Module, path: str | Path, where: str = "student") -> None:
    """Load a pretraining checkpoint's backbone + neck into ``model`` (a ``CameraStudent``, or a
    teacher's ``.camera``), and its lift (``view``) when both the checkpoint and the model have one.
    Refused, listing the first differing keys and shapes, unless every key of those parts of the model
    is in the checkpoint with the same shape and nothing is left over."""
    _, state = pretrained_state(path, PRETRAINED_PARTS + (LIFT_PART,))
    parts = PRETRAINED_PARTS
    if any(k.startswith(LIFT_PART + ".") for k in state) and isinstance(getattr(model, LIFT_PART, None), nn.Module):
        parts = parts + (LIFT_PART,)
    state = {k: v for k, v in state.items() if k.split(".", 1)[0] in parts}
    own = {k: v for k, v in model.state_dict().items() if k.split(".", 1)[0] in parts}
    parts_text = state_mismatches(own, state, where, limit=5)
    if parts_text:
        what = "backbone and lift do" if LIFT_PART in parts else "backbone does"
        raise ValueError(f"{path}: its {what} not match the {where}'s (pretrain with this preset's [student] "
                         f"backbone and neck_channels{', and its lift fields' if LIFT_PART in parts else ''}):\n  "
                         + "\n  ".join(parts_text))
    model.load_state_dict(state, strict=False)
