"""Vectorised ray casting against a world's primitives and ground plane (torch, chunked)."""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from radocc.classes import OCC3D_CLASSES
from radocc.data.synth.world import ALBEDO, Primitive, World

_GROUND_ALBEDO = torch.tensor([ALBEDO.get(n, (0.5, 0.5, 0.5)) for n in OCC3D_CLASSES], dtype=torch.float64)


@dataclass
class PrimTable:
    """Primitives as tensors (float64) for casting and inside tests."""

    box_c: Tensor
    box_h: Tensor  # half sizes
    box_cos: Tensor
    box_sin: Tensor
    box_cls: Tensor
    box_inst: Tensor
    box_alb: Tensor
    ell_c: Tensor
    ell_r: Tensor
    ell_cls: Tensor
    ell_inst: Tensor
    ell_alb: Tensor

    @classmethod
    def build(cls, prims: list[Primitive]) -> "PrimTable":
        boxes = [p for p in prims if p.kind == "box"]
        ells = [p for p in prims if p.kind == "ellipsoid"]
        f = lambda xs, d=3: torch.tensor(np.array(xs, dtype=np.float64).reshape(-1, d))  # noqa: E731
        return cls(
            f([p.center for p in boxes]), f([p.size / 2 for p in boxes]),
            torch.tensor([np.cos(p.yaw) for p in boxes], dtype=torch.float64),
            torch.tensor([np.sin(p.yaw) for p in boxes], dtype=torch.float64),
            torch.tensor([p.cls for p in boxes], dtype=torch.long), torch.tensor([p.instance for p in boxes], dtype=torch.long),
            f([p.albedo for p in boxes]),
            f([p.center for p in ells]), f([p.size for p in ells]),
            torch.tensor([p.cls for p in ells], dtype=torch.long), torch.tensor([p.instance for p in ells], dtype=torch.long),
            f([p.albedo for p in ells]),
        )


@dataclass
class Hits:
    """Per ray: distance (inf on a miss), class (-1 miss), instance (0 ground, -1 miss), albedo, normal, point."""

    t: Tensor
    cls: Tensor
    inst: Tensor
    albedo: Tensor
    normal: Tensor
    point: Tensor


def _to_local(v: Tensor, cos: Tensor, sin: Tensor) -> Tensor:
    """Rotate (R, 3) vectors by -yaw for each of P boxes -> (R, P, 3)."""
    x, y, z = v[:, None, 0], v[:, None, 1], v[:, None, 2]
    return torch.stack([cos * x + sin * y, -sin * x + cos * y, z.expand(-1, cos.shape[0])], dim=-1)


def cast(world: World, prims: PrimTable, origins: Tensor, dirs: Tensor, chunk: int = 8192, t_eps: float = 1e-4) -> Hits:
    """Closest hit of each ray (float64 (R, 3) origins and unit directions, global frame)."""
    outs = []
    for s in range(0, origins.shape[0], chunk):
        o, d = origins[s : s + chunk], dirs[s : s + chunk]
        r = o.shape[0]
        best_t = torch.full((r,), torch.inf, dtype=torch.float64)
        best_cls = torch.full((r,), -1, dtype=torch.long)
        best_inst = torch.full((r,), -1, dtype=torch.long)
        best_alb = torch.zeros(r, 3, dtype=torch.float64)
        best_n = torch.zeros(r, 3, dtype=torch.float64)
        # ground plane z = 0 (class from the raster)
        tg = torch.where(d[:, 2] < -1e-9, -o[:, 2] / d[:, 2].clamp(max=-1e-9), torch.full_like(o[:, 2], torch.inf))
        hit = torch.isfinite(tg) & (tg > t_eps)
        best_t = torch.where(hit, tg, best_t)
        best_n[hit] = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
        best_inst = torch.where(hit, torch.zeros_like(best_inst), best_inst)
        if hit.any():
            pg = o[hit] + tg[hit, None] * d[hit]
            gcls = torch.from_numpy(world.ground_class(pg[:, :2].numpy()).astype(np.int64))
            best_cls[hit] = gcls
            best_alb[hit] = _GROUND_ALBEDO[gcls]
        if prims.box_c.shape[0]:
            bc, cs, sn = prims.box_c, prims.box_cos, prims.box_sin
            c_local = torch.stack([cs * bc[:, 0] + sn * bc[:, 1], -sn * bc[:, 0] + cs * bc[:, 1], bc[:, 2]], -1)
            ol = _to_local(o, cs, sn) - c_local[None]
            dl = _to_local(d, prims.box_cos, prims.box_sin)
            inv = 1.0 / torch.where(dl.abs() < 1e-12, torch.full_like(dl, 1e-12), dl)
            t0 = (-prims.box_h[None] - ol) * inv
            t1 = (prims.box_h[None] - ol) * inv
            tmin, tmax = torch.minimum(t0, t1), torch.maximum(t0, t1)
            t_in, axis = tmin.max(dim=-1)
            t_out = tmax.min(dim=-1).values
            ok = (t_in <= t_out) & (t_in > t_eps)
            tb = torch.where(ok, t_in, torch.full_like(t_in, torch.inf))
            tbest, j = tb.min(dim=1)
            better = tbest < best_t
            if better.any():
                rows = torch.nonzero(better).squeeze(1)
                jj = j[rows]
                ax = axis[rows, jj]
                sign = -torch.sign(dl[rows, jj, ax])
                n_local = torch.zeros(rows.numel(), 3, dtype=torch.float64)
                n_local[torch.arange(rows.numel()), ax] = sign
                c, s_ = prims.box_cos[jj], prims.box_sin[jj]
                n = torch.stack([c * n_local[:, 0] - s_ * n_local[:, 1], s_ * n_local[:, 0] + c * n_local[:, 1], n_local[:, 2]], -1)
                best_t[rows] = tbest[rows]
                best_cls[rows] = prims.box_cls[jj]
                best_inst[rows] = prims.box_inst[jj]
                best_alb[rows] = prims.box_alb[jj]
                best_n[rows] = n
        if prims.ell_c.shape[0]:
            ol = (o[:, None] - prims.ell_c[None]) / prims.ell_r[None]
            dl = d[:, None] / prims.ell_r[None]
            a = (dl * dl).sum(-1)
            b = 2 * (ol * dl).sum(-1)
            c2 = (ol * ol).sum(-1) - 1
            disc = b * b - 4 * a * c2
            te = (-b - torch.sqrt(disc.clamp(min=0))) / (2 * a)
            te = torch.where((disc >= 0) & (te > t_eps), te, torch.full_like(te, torch.inf))
            tbest, j = te.min(dim=1)
            better = tbest < best_t
            if better.any():
                rows = torch.nonzero(better).squeeze(1)
                jj = j[rows]
                p = o[rows] + tbest[rows, None] * d[rows]
                n = torch.nn.functional.normalize((p - prims.ell_c[jj]) / prims.ell_r[jj] ** 2, dim=-1)
                best_t[rows] = tbest[rows]
                best_cls[rows] = prims.ell_cls[jj]
                best_inst[rows] = prims.ell_inst[jj]
                best_alb[rows] = prims.ell_alb[jj]
                best_n[rows] = n
        pts = o + torch.where(torch.isfinite(best_t), best_t, torch.zeros_like(best_t))[:, None] * d
        outs.append(Hits(best_t, best_cls, best_inst, best_alb, best_n, pts))
    return Hits(*[torch.cat([getattr(h, k) for h in outs]) for k in ("t", "cls", "inst", "albedo", "normal", "point")])


def inside(world: World, prims: PrimTable, points: Tensor, chunk: int = 65536) -> Tensor:
    """Class of the solid each (N, 3) global point is in (17 = free); below z = 0 is ground."""
    from radocc.classes import FREE

    out = []
    for s in range(0, points.shape[0], chunk):
        p = points[s : s + chunk]
        cls = torch.full((p.shape[0],), FREE, dtype=torch.long)
        below = p[:, 2] < 0
        if below.any():
            cls[below] = torch.from_numpy(world.ground_class(p[below, :2].numpy()).astype(np.int64))
        if prims.ell_c.shape[0]:
            q = ((p[:, None] - prims.ell_c[None]) / prims.ell_r[None]).pow(2).sum(-1) <= 1.0
            anyq = q.any(1)
            cls[anyq] = prims.ell_cls[q[anyq].float().argmax(1)]
        if prims.box_c.shape[0]:
            rel = p[:, None] - prims.box_c[None]
            x = prims.box_cos * rel[..., 0] + prims.box_sin * rel[..., 1]
            y = -prims.box_sin * rel[..., 0] + prims.box_cos * rel[..., 1]
            q = (x.abs() <= prims.box_h[:, 0]) & (y.abs() <= prims.box_h[:, 1]) & (rel[..., 2].abs() <= prims.box_h[:, 2])
            anyq = q.any(1)
            # the last box in list order wins (things are added after stuff)
            last = q.shape[1] - 1 - q.flip(1).float().argmax(1)
            cls[anyq] = prims.box_cls[last[anyq]]
        out.append(cls)
    return torch.cat(out) if out else torch.zeros(0, dtype=torch.long)


def inside_lattice(world: World, prims: list[Primitive], ego2global: np.ndarray, axes: list[np.ndarray]) -> np.ndarray:
    """Class of the solid at every point of a lattice given in the ego frame (17 = free).

    ``axes`` are the sorted x, y, z coordinates (ego frame) of the lattice. Each primitive only
    tests the lattice points inside its own bounding box; the ground is everything below z = 0
    (global), with the raster's class. Later primitives win where solids overlap.
    """
    from radocc.classes import FREE

    ax, ay, az = axes
    cls = np.full((len(ax), len(ay), len(az)), FREE, np.uint8)
    R, t = ego2global[:3, :3], ego2global[:3, 3]
    below = az + t[2] < 0  # ego has yaw only: global z = ego z + t_z
    if below.any():
        X, Y = np.meshgrid(ax, ay, indexing="ij")
        g = np.stack([X, Y], -1).reshape(-1, 2) @ R[:2, :2].T + t[:2]
        gc = world.ground_class(g).reshape(len(ax), len(ay))
        cls[:, :, below] = gc[:, :, None]
    Rinv = R.T
    for p in prims:
        c_ego = Rinv @ (p.center - t)
        if p.kind == "box":
            yaw_ego = p.yaw - math.atan2(R[1, 0], R[0, 0])
            hx, hy = p.size[0] / 2, p.size[1] / 2
            ext = np.array([abs(math.cos(yaw_ego)) * hx + abs(math.sin(yaw_ego)) * hy,
                            abs(math.sin(yaw_ego)) * hx + abs(math.cos(yaw_ego)) * hy, p.size[2] / 2])
        else:
            ext = np.asarray(p.size, float)
        sl = []
        for a, arr in enumerate(axes):
            i0, i1 = np.searchsorted(arr, c_ego[a] - ext[a]), np.searchsorted(arr, c_ego[a] + ext[a], side="right")
            sl.append(slice(i0, i1))
        if any(s_.stop <= s_.start for s_ in sl):
            continue
        X, Y, Z = np.meshgrid(ax[sl[0]] - c_ego[0], ay[sl[1]] - c_ego[1], az[sl[2]] - c_ego[2], indexing="ij")
        if p.kind == "box":
            cy, sy = math.cos(yaw_ego), math.sin(yaw_ego)
            lx, ly = cy * X + sy * Y, -sy * X + cy * Y
            m = (np.abs(lx) <= p.size[0] / 2) & (np.abs(ly) <= p.size[1] / 2) & (np.abs(Z) <= p.size[2] / 2)
        else:
            r = np.asarray(p.size, float)
            m = (X / r[0]) ** 2 + (Y / r[1]) ** 2 + (Z / r[2]) ** 2 <= 1.0
        view = cls[sl[0], sl[1], sl[2]]
        view[m] = p.cls
    return cls
