"""Renderer benchmark: the project's samplers against a naive Alg. 1 at the paper's scale.

Paper scale: Occ3D grid 200 x 200 x 16, 18 classes (17 rendered), 6 nuScenes cameras at 384 x 704,
80,000 rays, 0.2 m step. The naive path is the public code's way, kept here only as a baseline:
samples every step from the camera to the far plane, two ``grid_sample`` calls (density, semantics)
over all of them, dense (rays x samples x C) tensors. Same process, same rays, same logits;
forward + backward to the logits. Peak memory is resident memory above the level before each run.

    python benchmarks/render.py [--rays 4096 16384 80000] [--json out.json]
"""
from __future__ import annotations

import argparse
import math
import statistics
import sys
import time
from pathlib import Path

import torch
import torch.nn.functional as F

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import PeakMemory, release_memory, report  # noqa: E402

from radocc.data.cameras import nuscenes_rig  # noqa: E402
from radocc.ops import (  # noqa: E402
    VoxelGrid,
    density_from_logits,
    make_samples,
    rays_from_pixels,
    render_samples,
    sample_pixels,
    semantics_from_logits,
)


def naive_alg1(density, semantics, rays, grid: VoxelGrid, step: float, far: float):
    """Alg. 1 as public code writes it: grid_sample at every step to the far plane (B = 1)."""
    n = int(math.ceil(far / step))
    t = (torch.arange(n, dtype=density.dtype) + 0.5) * step  # (N,)
    pts = rays.origins[:, None, :] + t[None, :, None] * rays.directions[:, None, :]  # (R, N, 3)
    lo, hi = grid.lower_tensor(), grid.upper_tensor()
    g = (pts - lo) / (hi - lo) * 2 - 1  # box faces at -1, 1 (align_corners=False)
    g = g.flip(-1).view(1, 1, pts.shape[0], n, 3)  # grid_sample wants (z, y, x) for (X, Y, Z) volumes
    sig = F.grid_sample(density[:, None], g, mode="bilinear", padding_mode="zeros", align_corners=False)
    # grid_sample's zero padding leaves a half-voxel halo of density outside the box; DESIGN.md
    # says samples outside the grid carry none, so mask them (one multiply; keeps the maths equal).
    sig = sig.view(pts.shape[0], n) * ((pts >= lo) & (pts < hi)).all(dim=-1)
    sem = F.grid_sample(semantics, g, mode="bilinear", padding_mode="zeros", align_corners=False)
    sem = sem.view(semantics.shape[1], pts.shape[0], n).permute(1, 2, 0)  # (R, N, C)
    tau = sig * step
    alpha = 1 - torch.exp(-tau)
    trans = torch.exp(-(torch.cumsum(tau, dim=1) - tau))
    w = trans * alpha
    depth = (w * t).sum(dim=1)
    rendered = (w[..., None] * sem).sum(dim=1)
    return depth, rendered, (pts.shape[0] * n)


def project_path(logits, rays, grid, sampler, step, eps=0.0):
    density = density_from_logits(logits, "prob", voxel_size=grid.voxel_size[0])
    semantics = semantics_from_logits(logits)
    samples = make_samples(rays, grid, sampler, step)
    out = render_samples(density, semantics, samples, eps)
    return out.depth, out.semantics, samples.num_samples


def naive_path(logits, rays, grid, step, far):
    density = density_from_logits(logits, "prob", voxel_size=grid.voxel_size[0])
    semantics = semantics_from_logits(logits)
    return naive_alg1(density, semantics, rays, grid, step, far)


def run(fn, logits, gd, gs, repeats):
    times, peaks, result = [], [], None
    for _ in range(repeats):
        logits.grad = None
        release_memory()
        with PeakMemory() as mem:
            t0 = time.perf_counter()
            depth, sem, n_samples = fn()
            loss = (depth * gd).sum() + (sem * gs).sum()
            loss.backward()
            dt = time.perf_counter() - t0
        times.append(dt)
        peaks.append(mem.peak_bytes)
        result = (depth.detach(), sem.detach(), logits.grad.clone(), n_samples)
        del depth, sem, loss
    return statistics.median(times), max(peaks), result


def rel_err(a, b):
    return float((a - b).abs().max() / b.abs().max().clamp(min=1e-12))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rays", type=int, nargs="+", default=[4096, 16384, 80000])
    ap.add_argument("--step", type=float, default=0.2)
    ap.add_argument("--far", type=float, default=60.0, help="naive path's far plane (m)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--naive-repeats", type=int, default=1)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--json", type=str, default=None)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    grid = VoxelGrid.occ3d()
    H, W = 384, 704
    K, cam2ego = nuscenes_rig(H, W)
    K, cam2ego = K[None], cam2ego[None]
    logits = (torch.randn(1, 18, *grid.shape) * 2.0).requires_grad_(True)
    results = []
    print(f"grid {grid.shape}, 18 classes, 6 cameras {H}x{W}, step {args.step} m, naive far {args.far} m, "
          f"{torch.get_num_threads()} threads")
    for n_rays in args.rays:
        gen = torch.Generator().manual_seed(n_rays)
        b, v, pix = sample_pixels(n_rays, 1, 6, H, W, generator=gen)
        rays = rays_from_pixels(b, v, pix, K, cam2ego)
        gd = torch.randn(n_rays)
        gs = torch.randn(n_rays, 17)
        row = {"rays": n_rays}
        paths = {
            "voxel": lambda: project_path(logits, rays, grid, "voxel", args.step),
            "uniform": lambda: project_path(logits, rays, grid, "uniform", args.step),
        }
        out = {}
        for name, fn in paths.items():
            t, peak, res = run(fn, logits, gd, gs, args.repeats)
            out[name] = res
            row[name] = {"seconds": t, "rays_per_s": n_rays / t, "peak_mb": peak / 2**20, "samples": res[3]}
        t, peak, res = run(lambda: naive_path(logits, rays, grid, args.step, args.far), logits, gd, gs,
                           args.naive_repeats)
        out["naive"] = res
        row["naive"] = {"seconds": t, "rays_per_s": n_rays / t, "peak_mb": peak / 2**20, "samples": res[3]}
        nd, ns, ng, _ = out["naive"]
        ud, us, ug, _ = out["uniform"]
        row["uniform_vs_naive_rel_err"] = {"depth": rel_err(ud, nd), "semantics": rel_err(us, ns),
                                           "grad": rel_err(ug, ng)}
        row["samples_outside_box_naive"] = 1 - out["uniform"][3] / out["naive"][3]
        for name in ("uniform", "voxel"):
            row[f"speedup_{name}_vs_naive"] = row["naive"]["seconds"] / row[name]["seconds"]
            row[f"memory_ratio_{name}_vs_naive"] = row[name]["peak_mb"] / max(row["naive"]["peak_mb"], 1e-9)
        results.append(row)
        print(f"\n{n_rays} rays")
        print(f"  {'path':8s} {'rays/s':>10s} {'s (fwd+bwd)':>12s} {'peak MB':>9s} {'samples':>11s} {'speedup':>8s} {'mem ratio':>9s}")
        for name in ("naive", "uniform", "voxel"):
            r = row[name]
            sp = row.get(f"speedup_{name}_vs_naive", 1.0)
            mr = row.get(f"memory_ratio_{name}_vs_naive", 1.0)
            print(f"  {name:8s} {r['rays_per_s']:10.0f} {r['seconds']:12.3f} {r['peak_mb']:9.0f} {r['samples']:11d} {sp:8.2f}x {mr:9.3f}")
        e = row["uniform_vs_naive_rel_err"]
        print(f"  uniform vs naive max rel. error: depth {e['depth']:.2e}, semantics {e['semantics']:.2e}, "
              f"grad {e['grad']:.2e}; naive samples outside the box: {100 * row['samples_outside_box_naive']:.0f}%")
    doc = {"benchmark": "render", "grid": grid.shape, "step": args.step, "far": args.far,
           "threads": torch.get_num_threads(), "torch": torch.__version__, "results": results}
    report(doc, args.json)
    return doc


if __name__ == "__main__":
    main()
