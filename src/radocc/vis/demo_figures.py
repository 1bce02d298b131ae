"""The demo's figures (also ``radocc vis``): rendered depth/semantics of teacher and students, ray
termination distributions (paper Fig. 3), segments and their affinity matrices (paper Fig. 4), GT vs
predicted occupancy in BEV and in 3D, training curves. Colours follow the paper's class palette."""
from __future__ import annotations

import csv
import dataclasses
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

from radocc.vis.figures import bev_classes, colorize  # noqa: E402


def _render_views(logits, batch, grid):
    from radocc.ops import Rays, density_from_logits, generate_rays, render_volume, semantics_from_logits

    h, w = batch["images"].shape[-2:]
    o, d = generate_rays(batch["K"], batch["cam2ego"], h, w, batch["img_aug"], batch["bda"])
    n = o.numel() // 3
    rays = Rays(o.reshape(-1, 3), d.reshape(-1, 3), torch.zeros(n, dtype=torch.long), torch.zeros(n, dtype=torch.long))
    with torch.no_grad():
        out = render_volume(density_from_logits(logits, voxel_size=grid.voxel_size[0]), semantics_from_logits(logits), rays, grid)
    depth = out.depth.view(6, h, w).numpy()
    cls = out.semantics.argmax(-1).view(6, h, w).numpy()
    return depth, cls, out, rays


def segment_affinity_matrix(semantics: torch.Tensor, segments: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
    """Rendered semantics (P, C) of every pixel of one view and its segment map (P,) -> segment ids
    (M,) and the (M, M) affinity sum_r C_ijr = cosine similarity of the segments' mean semantics."""
    from radocc.distill.rsc import segment_embeddings

    seg = segments.reshape(-1).long()
    emb, _ = segment_embeddings(semantics, seg, torch.zeros_like(seg))
    e = torch.nn.functional.normalize(emb, dim=-1, eps=1e-8)
    return torch.unique(seg[seg >= 0]).numpy(), (e @ e.t()).numpy()


def fig_segments(path: Path, batch: dict, renders: dict, view: int = 0) -> Path:
    """Paper Fig. 4: one camera image, its segments, and the segment affinity matrices of the
    teacher and both students (with |teacher - student|)."""
    h, w = batch["images"].shape[-2:]
    seg = batch["segments"][0, view]
    mats = {}
    for k, r in renders.items():
        sem = r[2].semantics.float().softmax(-1).view(6, h * w, -1)[view]
        ids, mats[k] = segment_affinity_matrix(sem, seg)
    fig, axes = plt.subplots(1, 6, figsize=(20, 3.6), gridspec_kw={"width_ratios": [2.2, 2.2, 1, 1, 1, 1]})
    mean, std = torch.tensor([0.485, 0.456, 0.406])[:, None, None], torch.tensor([0.229, 0.224, 0.225])[:, None, None]
    axes[0].imshow((batch["images"][0, view] * std + mean).clamp(0, 1).permute(1, 2, 0).numpy())
    axes[0].set_title("camera image")
    rng = np.random.default_rng(0)
    lut = rng.uniform(0.2, 1.0, size=(int(seg.max()) + 2, 3))
    shown = np.where(seg.numpy()[..., None] >= 0, lut[seg.numpy().clip(min=0)], 0.0)
    axes[1].imshow(shown)
    axes[1].set_title(f"segments (instance masks), M = {len(ids)}")
    for ax, (k, title) in zip(axes[2:5], (("teacher", "teacher"), ("baseline", "baseline"), ("radocc", "RadOcc"))):
        ax.imshow(mats[k], vmin=0, vmax=1, cmap="viridis")
        ax.set_title(f"{title} affinity")
    diff = {k: float(np.abs(mats[k] - mats["teacher"]).mean()) for k in ("baseline", "radocc")}
    axes[5].imshow(np.abs(mats["radocc"] - mats["teacher"]), vmin=0, vmax=1, cmap="magma")
    axes[5].set_title(f"|T - RadOcc| (mean {diff['radocc']:.3f};\nbaseline {diff['baseline']:.3f})", fontsize=9)
    for ax in axes:
        ax.set_xticks([])
        ax.set_yticks([])
    fig.suptitle("segment-guided affinities (paper Fig. 4): cosine similarity of the segments' rendered semantics")
    fig.savefig(path, dpi=90, bbox_inches="tight")
    plt.close(fig)
    return path


def fig_3d(path: Path, panels: list[tuple[str, np.ndarray]], mask: np.ndarray, grid, max_points: int = 12000) -> Path:
    """Occupied voxels (inside ``mask``) as 3D points coloured by class, one panel per volume."""
    from radocc.vis.figures import colorize

    fig = plt.figure(figsize=(5 * len(panels), 4.5))
    lo, vs = np.array(grid.lower), np.array(grid.voxel_size)
    for i, (name, sem) in enumerate(panels):
        ax = fig.add_subplot(1, len(panels), i + 1, projection="3d")
        idx = np.argwhere((sem != 17) & mask)
        if len(idx) > max_points:
            idx = idx[np.random.default_rng(0).choice(len(idx), max_points, replace=False)]
        xyz = lo + (idx + 0.5) * vs
        ax.scatter(xyz[:, 0], xyz[:, 1], xyz[:, 2], c=colorize(sem[tuple(idx.T)]) / 255.0, s=1.5, marker="s", linewidths=0)
        ax.set_title(name)
        ax.set_xlim(grid.lower[0], grid.upper[0])
        ax.set_ylim(grid.lower[1], grid.upper[1])
        ax.set_zlim(grid.lower[2], grid.lower[2] + (grid.upper[0] - grid.lower[0]) / 4)
        ax.view_init(elev=35, azim=-120)
        ax.set_axis_off()
    fig.suptitle("occupancy in 3D, voxels inside mask_camera")
    fig.savefig(path, dpi=90, bbox_inches="tight")
    plt.close(fig)
    return path


def demo_figures(out: Path, ckpts: dict, index: str, sample: int = 0, runs_root: Path | None = None) -> list[Path]:
    """Write the figures for checkpoints ``{"teacher", "baseline", "radocc"}`` on val sample ``sample``;
    training curves come from ``runs_root/<name>/**/metrics.csv`` (default: ``out``)."""
    from radocc.data.dataset import OccDataset, collate
    from radocc.engine.module import predict_logits
    from radocc.engine.run import build_model, data_config, load_checkpoint

    out = Path(out)
    figs = []
    models = {}
    for name in ("teacher", "baseline", "radocc"):
        cfg, stage, state = load_checkpoint(ckpts[name])
        models[name] = (build_model(cfg, stage, state), stage)
    grid = cfg.grid.build()
    ds = OccDataset(index, "val", dataclasses.replace(data_config(cfg, "teacher", segments=False), segments="instance"),
                    train=False)
    batch = collate([ds[sample]])
    logits = {k: predict_logits(m, s, batch) for k, (m, s) in models.items()}
    # 1. rendered depth and semantics, teacher vs students
    renders = {k: _render_views(v, batch, grid) for k, v in logits.items()}
    fig, axes = plt.subplots(7, 6, figsize=(16, 11))
    mean, std = torch.tensor([0.485, 0.456, 0.406])[:, None, None], torch.tensor([0.229, 0.224, 0.225])[:, None, None]
    for c in range(6):
        axes[0, c].imshow((batch["images"][0, c] * std + mean).clamp(0, 1).permute(1, 2, 0).numpy())
        for r, k in enumerate(("teacher", "baseline", "radocc")):
            axes[1 + 2 * r, c].imshow(renders[k][0][c], cmap="turbo", vmin=0, vmax=25)
            axes[2 + 2 * r, c].imshow(colorize(np.where(renders[k][2].escaped.view(6, *renders[k][0].shape[1:])[c].numpy() < 0.5,
                                                         renders[k][1][c], 17)))
    for r, lab in enumerate(["image", "teacher depth", "teacher sem.", "baseline depth", "baseline sem.", "RadOcc depth", "RadOcc sem."]):
        axes[r, 0].set_ylabel(lab, fontsize=8)
    for ax in axes.ravel():
        ax.set_xticks([])
        ax.set_yticks([])
    fig.suptitle("rendered depth (0-25 m) and semantics, held-out sample")
    figs.append(out / "fig_renders.png")
    fig.savefig(figs[-1], dpi=90, bbox_inches="tight")
    plt.close(fig)
    # 2. ray termination distributions along a few rays (paper Fig. 3)

    fig, axes = plt.subplots(1, 4, figsize=(16, 3.2))
    rays_idx = np.linspace(len(renders["teacher"][3]) * 0.55, len(renders["teacher"][3]) * 0.95, 4).astype(int)
    for ax, r in zip(axes, rays_idx):
        for k, color in (("teacher", "k"), ("baseline", "tab:blue"), ("radocc", "tab:red")):
            o = renders[k][2]
            m = o.samples.ray_indices == r
            ax.plot(o.samples.t_points[m].numpy(), o.weights[m].numpy(), color=color, label=k)
        ax.set_xlabel("distance along the ray (m)")
    axes[0].set_ylabel("weight w_i")
    axes[0].legend(fontsize=8)
    fig.suptitle("ray termination distributions, teacher vs students")
    figs.append(out / "fig_ray_distributions.png")
    fig.savefig(figs[-1], dpi=90, bbox_inches="tight")
    plt.close(fig)
    # 3. GT vs predictions in BEV (inside mask_camera)
    fig, axes = plt.subplots(1, 4, figsize=(14, 3.8))
    m = batch["mask_camera"][0].numpy()
    panels = [("ground truth", batch["semantics"][0].numpy())] + [(k, logits[k].argmax(1)[0].numpy()) for k in ("teacher", "baseline", "radocc")]
    for ax, (name, sem) in zip(axes, panels):
        ax.imshow(np.flip(colorize(bev_classes(np.where(m > 0, sem, 17))), (0, 1)))
        ax.set_title(name)
        ax.axis("off")
    figs.append(out / "fig_bev.png")
    fig.savefig(figs[-1], dpi=90, bbox_inches="tight")
    plt.close(fig)
    figs.append(fig_3d(out / "fig_3d.png", panels, m > 0, grid))
    figs.append(fig_segments(out / "fig_segments.png", batch, renders))
    # 4. training curves
    fig, ax = plt.subplots(figsize=(7, 3.5))
    for name in ("teacher", "baseline", "radocc"):
        run_dir = (runs_root or out) / name
        f = next(run_dir.rglob("metrics.csv"), None) if run_dir.exists() else None
        if f is None:
            continue
        rows = [r for r in csv.DictReader(open(f)) if r.get("train/loss_occ")]
        ax.plot([int(r["step"]) for r in rows], [float(r["train/loss_occ"]) for r in rows], label=name)
    ax.set_xlabel("step")
    ax.set_ylabel("occupancy loss")
    ax.legend()
    figs.append(out / "fig_training.png")
    fig.savefig(figs[-1], dpi=90, bbox_inches="tight")
    plt.close(fig)
    return figs
