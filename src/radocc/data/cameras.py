"""A nuScenes-like six-camera rig (names, headings, mounting, intrinsics), for synthesis and tests.

Values approximate nuScenes' calibrated_sensor records (image 1600 x 900); :func:`nuscenes_rig`
scales the intrinsics to any image size. OpenCV camera frame (x right, y down, z forward).
"""
from __future__ import annotations

import math

import torch
from torch import Tensor

__all__ = ["CAMERA_NAMES", "nuscenes_rig", "camera_to_ego"]

CAMERA_NAMES = (
    "CAM_FRONT",
    "CAM_FRONT_RIGHT",
    "CAM_FRONT_LEFT",
    "CAM_BACK",
    "CAM_BACK_LEFT",
    "CAM_BACK_RIGHT",
)

# name: (x, y, z) mounting in ego (m), yaw (deg, about ego z; 0 = forward, + = left), fx (px, 1600x900)
_RIG = {
    "CAM_FRONT": ((1.70, 0.02, 1.51), 0.0, 1266.4),
    "CAM_FRONT_RIGHT": ((1.55, -0.49, 1.50), -55.0, 1260.8),
    "CAM_FRONT_LEFT": ((1.52, 0.49, 1.51), 55.0, 1272.6),
    "CAM_BACK": ((0.03, 0.00, 1.57), 180.0, 809.2),
    "CAM_BACK_LEFT": ((1.04, 0.48, 1.56), 110.0, 1256.7),
    "CAM_BACK_RIGHT": ((1.03, -0.48, 1.59), -110.0, 1259.5),
}
_W0, _H0 = 1600, 900


def camera_to_ego(position: tuple[float, float, float], yaw_deg: float, pitch_deg: float = 0.0) -> Tensor:
    """(4, 4) cam2ego for an OpenCV camera at ``position`` looking along ego heading ``yaw``.

    Pitch > 0 tilts the optical axis down.
    """
    yaw, pitch = math.radians(yaw_deg), math.radians(pitch_deg)
    fwd = torch.tensor(
        [math.cos(yaw) * math.cos(pitch), math.sin(yaw) * math.cos(pitch), -math.sin(pitch)],
        dtype=torch.float64,
    )
    left = torch.tensor([-math.sin(yaw), math.cos(yaw), 0.0], dtype=torch.float64)
    down = torch.linalg.cross(left, fwd)  # fwd x left is up, so left x fwd is down
    right = -left
    m = torch.eye(4, dtype=torch.float64)
    m[:3, 0], m[:3, 1], m[:3, 2] = right, down, fwd
    m[:3, 3] = torch.tensor(position, dtype=torch.float64)
    return m.float()


def nuscenes_rig(height: int = 900, width: int = 1600) -> tuple[Tensor, Tensor]:
    """K (6, 3, 3) and cam2ego (6, 4, 4) for an image of ``height x width`` (resized, not cropped)."""
    sx, sy = width / _W0, height / _H0
    Ks, Ts = [], []
    for name in CAMERA_NAMES:
        pos, yaw, f = _RIG[name]
        Ks.append(
            torch.tensor(
                [[f * sx, 0.0, 0.5 * _W0 * sx], [0.0, f * sy, 0.5 * _H0 * sy], [0.0, 0.0, 1.0]]
            )
        )
        Ts.append(camera_to_ego(pos, yaw))
    return torch.stack(Ks), torch.stack(Ts)
