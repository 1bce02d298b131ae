"""Renderer benchmark: the project's samplers against a naive Alg. 1 at the paper's scale.

Paper scale: Occ3D grid 200 x 200 x 16, 18 classes (17 rendered), 6 nuScenes cameras at 384 x 704,
80,000 rays, 0.2 m step. The naive path is the public code's way, kept here only as a baseline:
samples every step from the camera to the far plane, two ``grid_sample`` calls (density, semantics)
over all of them, dense (rays x samples x C) tensors, as fast as a straightforward version can be
(see ``naive_alg1``: channels-last semantics and a batch split across the threads made it 1.97x
faster than the version measured before 2026-12-16). Same process, same rays, same logits;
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


def naive_alg1(density, semantics, rays, grid: VoxelGrid, step: float, far: float, split: int | None = None):
    """Alg. 1 as public code writes it: grid_sample at every step to the far plane (B = 1), made as fast
    as these few lines allow without changing the mathematics (equal to the old form to 0 in depth and
    semantics, 2.4e-6 relative in the gradient: the same sums in another order).

    Two changes, found by profiling (grid_sampler_3d's backward was 66% of the time, its forward 18%):
    the semantic volume is made channels-last (the 17 values a corner holds are then adjacent instead of
    X*Y*Z apart), and the rays are split into ``split`` batch elements of an expanded (stride-0) volume,
    because PyTorch's CPU grid_sampler_3d runs one thread per batch element. Measured at 16,384 rays on
    this project's 2-core machine (2026-12-16, nothing else running; seconds, forward + backward):
    before 14.84; channels-last alone 14.47; split in 2 alone 11.00; both 7.52 (kept, 1.97x); both with
    one 18-channel call for density and semantics 8.36; both with a split in 4: 8.15. At 80,000 rays both
    took 47.2 s. The compositing sums the (C, R, N) samples without a permuted copy.
    """
    n = int(math.ceil(far / step))
    r = rays.origins.shape[0]
    if split is None:
        split = next(k for k in range(torch.get_num_threads(), 0, -1) if r % k == 0)
    t = (torch.arange(n, dtype=density.dtype) + 0.5) * step  # (N,)
    pts = rays.origins[:, None, :] + t[None, :, None] * rays.directions[:, None, :]  # (R, N, 3)
    lo, hi = grid.lower_tensor(), grid.upper_tensor()
    g = (pts - lo) / (hi - lo) * 2 - 1  # box faces at -1, 1 (align_corners=False)
    g = g.flip(-1).view(split, 1, r // split, n, 3)  # grid_sample wants (z, y, x) for (X, Y, Z) volumes
    dens = density[:, None].expand(split, -1, -1, -1, -1)
    sem_vol = semantics.contiguous(memory_format=torch.channels_last_3d).expand(split, -1, -1, -1, -1)
    sig = F.grid_sample(dens, g, mode="bilinear", padding_mode="zeros", align_corners=False).reshape(r, n)
    # grid_sample's zero padding leaves a half-voxel halo of density outside the box; DESIGN.md
    # says samples outside the grid carry none, so mask them (one multiply; keeps the maths equal).
    sig = sig * ((pts >= lo) & (pts < hi)).all(dim=-1)
    sem = F.grid_sample(sem_vol, g, mode="bilinear", padding_mode="zeros", align_corners=False)
    sem = sem.transpose(0, 1).reshape(semantics.shape[1], r, n)  # (C, R, N)
    tau = sig * step
    alpha = 1 - torch.exp(-tau)
    trans = torch.exp(-(torch.cumsum(tau, dim=1) - tau))
    w = trans * alpha
    depth = (w * t).sum(dim=1)
    rendered = (sem * w[None]).sum(dim=2).T  # (R, C)
    return depth, rendered, (r * n)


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
    ap.add_argument("--naive-repeats", type=int, default=2, help="the naive path varies most between runs: median of 2")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--json", type=str, default=None)
    ap.add_argument("--teacher", default=None,
                    help="also time early ray termination on this trained teacher's logits (with --index)")
    ap.add_argument("--index", default=None, help="world whose first val sample the --teacher row renders")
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
    if args.teacher:
        doc["early_termination"] = early_termination(args)
    report(doc, args.json)


def early_termination(args) -> dict:
    """The voxel sampler on a trained teacher's logits (random logits never terminate early): every
    pixel of one val sample's six augmented-size images, semantics with early_stop_eps 0 and 1e-4."""
    from radocc.data.dataset import OccDataset, collate
    from radocc.engine.module import predict_logits
    from radocc.engine.run import build_model, data_config, load_checkpoint
    from radocc.ops import rays_from_pixels, sample_pixels

    cfg, stage, state = load_checkpoint(args.teacher)
    model = build_model(cfg, stage, state)
    batch = collate([OccDataset(args.index, "val", data_config(cfg, stage, segments=False), train=False)[0]])
    logits = predict_logits(model, stage, batch).detach().requires_grad_(True)
    grid = cfg.grid.build()
    b, n = batch["K"].shape[:2]
    h, w = batch["images"].shape[-2:]
    bi, vi, pix = sample_pixels(b * n * h * w, b, n, h, w)
    rays = rays_from_pixels(bi, vi, pix, batch["K"], batch["cam2ego"], batch["img_aug"], batch["bda"])
    gd, gs = torch.randn(len(rays)), torch.randn(len(rays), logits.shape[1] - 1)
    rows = {}
    for eps in (0.0, 1e-4):
        def fn(eps=eps):
            density = density_from_logits(logits, "prob", voxel_size=grid.voxel_size[0])
            samples = make_samples(rays, grid, "voxel")
            out = render_samples(density, semantics_from_logits(logits), samples, eps)
            kept = int((out.transmittance >= eps).sum()) if eps > 0 else samples.num_samples
            return out.depth, out.semantics, kept
        t, peak, res = run(fn, logits, gd, gs, args.repeats)
        rows[f"{eps:g}"] = {"seconds": t, "rays_per_s": len(rays) / t, "peak_mb": peak / 2**20, "semantic_samples": res[3]}
    r0, r1 = rows["0"], rows["0.0001"]
    print(f"\nearly termination, trained teacher ({args.teacher}), {len(rays)} rays (every pixel), grid {grid.shape}:")
    print(f"  eps 0: {r0['seconds']:.3f} s, {r0['semantic_samples']} samples in the semantic sum; eps 1e-4: "
          f"{r1['seconds']:.3f} s, {r1['semantic_samples']} samples ({r0['seconds'] / r1['seconds']:.2f}x)")
    return {"rays": len(rays), "grid": grid.shape, "teacher": str(args.teacher), **{f"eps_{k}": v for k, v in rows.items()}}
    return doc


if __name__ == "__main__":
    main()
