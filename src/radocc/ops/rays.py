"""Camera rays in the ego frame: generation from camera matrices, random sampling, box clipping.

Frames (DESIGN.md): cameras are OpenCV (x right, y down, z forward); ``cam2ego`` (4, 4) maps camera
to ego points; ``K`` (3, 3) intrinsics of the original image; ``img_aug`` (3, 3) maps original-image
pixels to augmented-image pixels (BEVDet's post_rot/post_tran in homogeneous form); ``bda`` (4, 4)
maps ego points to BEV-augmented ego points. A ray made here for augmented pixel (u, v) is the ray
that pixel of the augmented image sees, expressed in the BEV-augmented ego frame, so a rendered
pixel is the augmented image's pixel. Pixel centres are at integer + 0.5.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor

from radocc.ops.grid import VoxelGrid, float32_geometry

__all__ = [
    "Rays",
    "pixel_to_ray",
    "generate_rays",
    "sample_pixels",
    "rays_from_pixels",
    "ray_aabb_intersect",
    "scale_image_grid",
]


@dataclass
class Rays:
    """A flat set of R rays.

    Attributes:
        origins: (R, 3) float, ego frame, metres.
        directions: (R, 3) float, unit length, ego frame.
        batch: (R,) int64, which batch element (volume) each ray belongs to.
        view: (R,) int64, camera index within its batch element, or -1 when unknown.
        pixels: (R, 2) float, (u, v) of the augmented-image pixel centre, or None.
    """

    origins: Tensor
    directions: Tensor
    batch: Tensor
    view: Tensor
    pixels: Tensor | None = None

    def __len__(self) -> int:
        return self.origins.shape[0]

    def __post_init__(self) -> None:
        r = self.origins.shape[0]
        if self.origins.shape != (r, 3) or self.directions.shape != (r, 3):
            raise ValueError(
                f"Rays: origins and directions must be (R, 3), got {tuple(self.origins.shape)} "
                f"and {tuple(self.directions.shape)}"
            )
        if self.batch.shape != (r,) or self.view.shape != (r,):
            raise ValueError(f"Rays: batch and view must be (R,) = ({r},)")

    def to(self, device) -> "Rays":
        """The same rays on another device."""
        pix = None if self.pixels is None else self.pixels.to(device)
        return Rays(self.origins.to(device), self.directions.to(device), self.batch.to(device),
                    self.view.to(device), pix)


def _check_camera(K: Tensor, cam2ego: Tensor, img_aug: Tensor | None, bda: Tensor | None):
    if K.shape[-2:] != (3, 3):
        raise ValueError(f"K must be (..., 3, 3), got {tuple(K.shape)}")
    if cam2ego.shape[-2:] != (4, 4):
        raise ValueError(f"cam2ego must be (..., 4, 4), got {tuple(cam2ego.shape)}")
    if img_aug is not None and img_aug.shape[-2:] != (3, 3):
        raise ValueError(f"img_aug must be (..., 3, 3), got {tuple(img_aug.shape)}")
    if bda is not None and bda.shape[-2:] != (4, 4):
        raise ValueError(f"bda must be (..., 4, 4), got {tuple(bda.shape)}")
    for name, m in (("K", K), ("img_aug", img_aug)):
        if m is not None:
            if not torch.isfinite(m).all():
                raise ValueError(f"{name} contains NaN or inf")
            if (torch.linalg.det(m.double()).abs() < 1e-12).any():
                raise ValueError(f"{name} is singular")


def pixel_to_ray(
    pixels: Tensor,
    K: Tensor,
    cam2ego: Tensor,
    img_aug: Tensor | None = None,
    bda: Tensor | None = None,
) -> tuple[Tensor, Tensor]:
    """Rays through augmented-image pixels, in the (BEV-augmented) ego frame.

    Args:
        pixels: (..., 2) (u, v) in the augmented image, pixel units (centres at +0.5).
        K: (..., 3, 3) intrinsics of the original image, broadcastable to ``pixels[..., 0]``.
        cam2ego: (..., 4, 4) camera-to-ego transform.
        img_aug: (..., 3, 3) original->augmented pixel transform, or None for identity.
        bda: (..., 4, 4) BEV augmentation on ego points, or None for identity.
    Returns:
        origins: (..., 3) ray origins (camera centres) in metres.
        directions: (..., 3) unit directions.
    """
    ones = torch.ones_like(pixels[..., :1])
    p = torch.cat([pixels, ones], dim=-1).unsqueeze(-1)  # (..., 3, 1)
    if img_aug is not None:
        p = torch.linalg.solve(img_aug, p)
    d_cam = torch.linalg.solve(K, p)  # (..., 3, 1), z = 1 in camera frame
    rot, trans = cam2ego[..., :3, :3], cam2ego[..., :3, 3]
    d = (rot @ d_cam).squeeze(-1)
    o = trans.expand_as(d)
    if bda is not None:
        brot, btrans = bda[..., :3, :3], bda[..., :3, 3]
        o = (brot @ o.unsqueeze(-1)).squeeze(-1) + btrans
        d = (brot @ d.unsqueeze(-1)).squeeze(-1)
    return o.contiguous(), torch.nn.functional.normalize(d, dim=-1)


def generate_rays(
    K: Tensor,
    cam2ego: Tensor,
    height: int,
    width: int,
    img_aug: Tensor | None = None,
    bda: Tensor | None = None,
) -> tuple[Tensor, Tensor]:
    """Rays of every pixel centre of every view.

    Args:
        K: (B, N, 3, 3) intrinsics; cam2ego: (B, N, 4, 4); img_aug: (B, N, 3, 3) or None;
        bda: (B, 4, 4) or None. ``height, width`` are the augmented image size.
    Returns:
        origins, directions: (B, N, H, W, 3), ego frame, unit directions.
    """
    _check_camera(K, cam2ego, img_aug, bda)
    B, N = K.shape[:2]
    v, u = torch.meshgrid(
        torch.arange(height, device=K.device, dtype=K.dtype) + 0.5,
        torch.arange(width, device=K.device, dtype=K.dtype) + 0.5,
        indexing="ij",
    )
    pix = torch.stack([u, v], dim=-1).view(1, 1, height * width, 2)

    def per_pixel(m: Tensor | None) -> Tensor | None:
        return None if m is None else m.unsqueeze(2)

    b = None if bda is None else bda[:, None, None]
    o, d = pixel_to_ray(pix, per_pixel(K), per_pixel(cam2ego), per_pixel(img_aug), b)
    return o.view(B, N, height, width, 3), d.view(B, N, height, width, 3)


def sample_pixels(
    num_rays: int,
    batch_size: int,
    num_views: int,
    height: int,
    width: int,
    mask: Tensor | None = None,
    generator: torch.Generator | None = None,
    device=None,
) -> tuple[Tensor, Tensor, Tensor]:
    """Draw ``num_rays`` distinct pixels uniformly across all views of a batch (paper: 80,000).

    Args:
        mask: optional (B, N, H, W) bool; only True pixels are drawn. If fewer than ``num_rays``
            pixels are allowed, all of them are returned.
    Returns:
        batch: (R,) int64; view: (R,) int64; pixels: (R, 2) float (u, v) pixel centres.
    """
    total = batch_size * num_views * height * width
    if mask is not None:
        if mask.shape != (batch_size, num_views, height, width):
            raise ValueError(
                f"mask must be (B, N, H, W) = {(batch_size, num_views, height, width)}, "
                f"got {tuple(mask.shape)}"
            )
        candidates = torch.nonzero(mask.reshape(-1).to(torch.bool)).squeeze(1)
        device = mask.device
    else:
        candidates = None
    n_cand = total if candidates is None else candidates.numel()
    if num_rays >= n_cand:
        flat = torch.arange(n_cand, device=device)
    else:
        flat = torch.randperm(n_cand, generator=generator, device="cpu")[:num_rays].to(device)
        flat, _ = torch.sort(flat)
    if candidates is not None:
        flat = candidates[flat]
    u = flat % width
    rest = flat // width
    v = rest % height
    rest = rest // height
    view = rest % num_views
    batch = rest // num_views
    pixels = torch.stack([u, v], dim=-1).float() + 0.5
    return batch, view, pixels


def rays_from_pixels(
    batch: Tensor,
    view: Tensor,
    pixels: Tensor,
    K: Tensor,
    cam2ego: Tensor,
    img_aug: Tensor | None = None,
    bda: Tensor | None = None,
) -> Rays:
    """Rays for a set of sampled pixels (see :func:`sample_pixels`).

    Args:
        batch, view: (R,) int64; pixels: (R, 2) float; K: (B, N, 3, 3); cam2ego: (B, N, 4, 4);
        img_aug: (B, N, 3, 3) or None; bda: (B, 4, 4) or None.
    """
    _check_camera(K, cam2ego, img_aug, bda)
    pixels = pixels.to(K.dtype)
    o, d = pixel_to_ray(
        pixels,
        K[batch, view],
        cam2ego[batch, view],
        None if img_aug is None else img_aug[batch, view],
        None if bda is None else bda[batch],
    )
    return Rays(o, d, batch, view, pixels)


def scale_image_grid(img_aug: Tensor | None, image_hw: tuple[int, int], scale: float,
                     batch_shape: tuple[int, int] | None = None) -> tuple[Tensor | None, tuple[int, int]]:
    """A coarser pixel grid over the same (augmented) images, for rendering at a lower resolution.

    The grid has ``(round(H * scale), round(W * scale))`` pixels (at least 1 each) spanning the whole
    image; its pixel (u', v') is the image region around ``((u' + 0.5) W / W', (v' + 0.5) H / H')``.
    Rays, LiDAR pixel maps and masks made with the returned ``img_aug`` and size are those of the
    coarse grid (the authors' ``render_size``: their Swin-B config renders a quarter of the camera per
    side). ``scale = 1`` returns the inputs unchanged.

    Args:
        img_aug: (B, N, 3, 3) original-image -> augmented-image pixels, or None (identity).
        image_hw: (H, W) of the augmented images.
        scale: grid size per side as a fraction of the image, in (0, 1].
        batch_shape: (B, N), needed only when ``img_aug`` is None and ``scale != 1``.
    Returns:
        img_aug: (B, N, 3, 3) original-image -> grid pixels (a new tensor unless ``scale == 1``);
        (H', W'): the grid's size.
    Raises:
        ValueError if ``scale`` is not in (0, 1].
    """
    if not 0.0 < scale <= 1.0:
        raise ValueError(f"render scale must be in (0, 1], got {scale}")
    if scale == 1.0:
        return img_aug, tuple(image_hw)
    h, w = image_hw
    hs, ws = max(1, round(h * scale)), max(1, round(w * scale))
    if img_aug is None and batch_shape is None:
        raise ValueError("scale_image_grid: img_aug None needs batch_shape (B, N)")
    return _rescaled_aug(img_aug, (h, w), (hs, ws), batch_shape), (hs, ws)


@float32_geometry  # a teacher or a progressive-resizing step resizes inside the bf16 forward: the transform stays float32
def _rescaled_aug(img_aug: Tensor | None, hw: tuple[int, int], new_hw: tuple[int, int], batch_shape, dtype=None,
                  device=None) -> Tensor:
    """``diag(W'/W, H'/H, 1) @ img_aug``: original-image pixels -> pixels of the same image at (H', W');
    ``img_aug`` None is the identity of ``batch_shape`` (of ``dtype`` / ``device``)."""
    if img_aug is None:
        img_aug = torch.eye(3, dtype=dtype, device=device).expand(*batch_shape, 3, 3)
    (h, w), (hs, ws) = hw, new_hw
    s = torch.diag(torch.tensor([ws / w, hs / h, 1.0], dtype=img_aug.dtype, device=img_aug.device))
    return s @ img_aug


def resize_images(images: Tensor, img_aug: Tensor | None, size: tuple[int, int]) -> tuple[Tensor, Tensor | None]:
    """Camera images resized to ``size``, with the pixel transform that goes with them.

    Bilinear, ``align_corners=False`` and no antialiasing: the resampling of the data pipeline's warp
    (``grid_sample`` at the new pixels' centres), so a 2x reduction averages each 2 x 2 block and equals
    loading the original images at ``size`` directly. For a model trained at another camera size than
    the batch's (a teacher at 96 x 264 beside a 192 x 528 student). Same size: the inputs unchanged.

    Args:
        images: (..., C, H, W) augmented images (any leading dims, e.g. (B, N)).
        img_aug: (..., 3, 3) original-image -> augmented-image pixels, or None (identity).
        size: (H', W') wanted.
    Returns:
        images: (..., C, H', W'); img_aug: (..., 3, 3) original-image -> resized pixels (``diag(W'/W, H'/H, 1)``
        applied after ``img_aug``; the identity's when ``img_aug`` is None).
    Raises:
        ValueError if ``size`` is not two positive ints or images has fewer than 3 dims.
    """
    hs, ws = (int(v) for v in size)
    if hs < 1 or ws < 1 or images.dim() < 3:
        raise ValueError(f"resize_images needs (..., C, H, W) images and a positive (H, W), got {tuple(images.shape)} "
                         f"and {tuple(size)}")
    h, w = images.shape[-2:]
    if (h, w) == (hs, ws):
        return images, img_aug
    flat = images.reshape(-1, *images.shape[-3:])
    out = F.interpolate(flat, size=(hs, ws), mode="bilinear", align_corners=False, antialias=False)
    aug = _rescaled_aug(img_aug, (h, w), (hs, ws), images.shape[:-3], images.dtype, images.device)
    return out.reshape(*images.shape[:-2], hs, ws), aug


def ray_depth_scale(rays: Rays, cam2ego: Tensor, bda: Tensor | None = None) -> Tensor:
    """(R,) metres along each unit ray per metre of camera z-depth: 1 / cos(angle to the optical axis).

    Args:
        rays: rays with ``batch`` and ``view`` set (as :func:`rays_from_pixels` makes them).
        cam2ego: (B, N, 4, 4); bda: (B, 4, 4) or None. The optical axis is the camera's z axis in the
            (BEV-augmented) ego frame; ``img_aug`` acts on pixels and does not move it.
    """
    if (rays.view < 0).any():
        raise ValueError("ray_depth_scale needs rays with their camera (view >= 0)")
    axis = cam2ego[rays.batch, rays.view, :3, 2]
    if bda is not None:
        axis = (bda[rays.batch, :3, :3] @ axis.unsqueeze(-1)).squeeze(-1)
    return 1.0 / (rays.directions * axis).sum(-1).clamp(min=1e-6)


def ray_aabb_intersect(
    origins: Tensor, directions: Tensor, grid: VoxelGrid, near: float = 0.0, far: float | Tensor = float("inf")
) -> tuple[Tensor, Tensor, Tensor]:
    """Clip rays to the grid box (slab method).

    Args:
        origins, directions: (R, 3).
        near: distance limit; far: distance limit, a float or an (R,) tensor (one per ray).
    Returns:
        t_near, t_far: (R,) distances along each ray where it is inside the box, within
            [near, far]; hit: (R,) bool, whether that interval is non-empty.
    """
    lo = grid.lower_tensor(origins.device, origins.dtype)
    hi = grid.upper_tensor(origins.device, origins.dtype)
    with torch.no_grad():
        inv = 1.0 / directions  # +-inf where a component is 0
        t0 = (lo - origins) * inv
        t1 = (hi - origins) * inv
        tmin = torch.minimum(t0, t1)
        tmax = torch.maximum(t0, t1)
        # A zero component inside the slab gives (-inf, inf); outside it, nan from 0*inf: handle.
        par = directions == 0
        inside = (origins >= lo) & (origins <= hi)
        tmin = torch.where(par, torch.where(inside, -torch.inf, torch.inf), tmin)
        tmax = torch.where(par, torch.where(inside, torch.inf, -torch.inf), tmax)
        t_near = tmin.amax(dim=-1).clamp(min=near)
        t_far = tmax.amin(dim=-1).clamp(max=far)
        hit = t_far > t_near
    return t_near, t_far, hit
