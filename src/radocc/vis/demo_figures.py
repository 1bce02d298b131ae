"""The demo's figures: rendered depth/semantics of teacher and student, ray termination
distributions (paper Fig. 3), GT vs predicted occupancy in BEV, training curves."""
from __future__ import annotations

import csv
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


def demo_figures(out: Path, ckpts: dict, index: str, sample: int = 0) -> list[Path]:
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
    ds = OccDataset(index, "val", data_config(cfg, "teacher", segments=False), train=False)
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
    from radocc.ops import packed_to_padded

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
    # 4. training curves
    fig, ax = plt.subplots(figsize=(7, 3.5))
    for name in ("teacher", "baseline", "radocc"):
        f = next((out / name).rglob("metrics.csv"), None)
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
