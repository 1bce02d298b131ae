"""Figures, written headless with matplotlib's Agg backend."""
from __future__ import annotations

from pathlib import Path
from typing import Sequence

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from radocc.classes import PALETTE  # noqa: E402


def colorize(classes: np.ndarray) -> np.ndarray:
    """(..., ) class indices -> (..., 3) uint8 RGB in the paper's palette."""
    return np.asarray(PALETTE, dtype=np.uint8)[classes]


def camera_grid_figure(
    depth: np.ndarray, classes: np.ndarray, names: Sequence[str], out: Path, title: str = "", max_depth: float = 50.0
) -> None:
    """Six views: rendered depth (top) and rendered class (bottom) per camera."""
    n = depth.shape[0]
    fig, axes = plt.subplots(2, n, figsize=(3.2 * n, 4.2), squeeze=False)
    for i in range(n):
        im = axes[0, i].imshow(depth[i], cmap="turbo", vmin=0, vmax=max_depth)
        axes[0, i].set_title(names[i], fontsize=8)
        axes[1, i].imshow(colorize(classes[i]))
        for ax in axes[:, i]:
            ax.set_xticks([])
            ax.set_yticks([])
    fig.colorbar(im, ax=axes[0].tolist(), fraction=0.02, label="depth (m)")
    if title:
        fig.suptitle(title, fontsize=9)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110, bbox_inches="tight")
    plt.close(fig)


def bev_classes(semantics: np.ndarray) -> np.ndarray:
    """(X, Y, Z) labels -> (X, Y) class of the highest occupied voxel of each column (17 = none)."""
    occ = semantics != 17
    top = np.where(occ.any(-1), occ.shape[-1] - 1 - np.argmax(occ[..., ::-1], axis=-1), -1)
    cls = np.take_along_axis(semantics, np.clip(top, 0, None)[..., None], -1)[..., 0]
    return np.where(top >= 0, cls, 17)


def synth_frame_figure(images: dict, lidar_ego: np.ndarray, lidar_cls: np.ndarray, semantics: np.ndarray,
                       mask_camera: np.ndarray, extent: tuple, out: Path, title: str = "") -> None:
    """Six camera images, LiDAR in BEV coloured by class, GT occupancy in BEV (and inside mask_camera)."""
    order = ["CAM_FRONT_LEFT", "CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_BACK_LEFT", "CAM_BACK", "CAM_BACK_RIGHT"]
    fig = plt.figure(figsize=(15, 7.5))
    gs = fig.add_gridspec(3, 6, height_ratios=[1, 1, 2.6])
    for i, cam in enumerate(order):
        ax = fig.add_subplot(gs[i // 3, (i % 3) * 2 : (i % 3) * 2 + 2])
        ax.imshow(images[cam])
        ax.set_title(cam, fontsize=8)
        ax.axis("off")
    x0, x1, y0, y1 = extent
    ax = fig.add_subplot(gs[2, 0:2])
    keep = (lidar_ego[:, 0] > x0) & (lidar_ego[:, 0] < x1) & (lidar_ego[:, 1] > y0) & (lidar_ego[:, 1] < y1)
    ax.scatter(-lidar_ego[keep, 1], lidar_ego[keep, 0], s=0.3, c=colorize(lidar_cls[keep]) / 255.0)
    ax.set_xlim(-y1, -y0)
    ax.set_ylim(x0, x1)
    ax.set_aspect("equal")
    ax.set_title("LIDAR_TOP (BEV, ego frame, x up)", fontsize=8)
    for j, (name, sem) in enumerate((("GT occupancy (BEV, top voxel)", semantics),
                                     ("GT inside mask_camera", np.where(mask_camera > 0, semantics, 17)))):
        ax = fig.add_subplot(gs[2, 2 + 2 * j : 4 + 2 * j])
        bev = colorize(bev_classes(sem))  # (X, Y, 3), x forward
        ax.imshow(np.flip(np.transpose(bev, (0, 1, 2)), (0, 1)), extent=(-y1, -y0, x0, x1))
        ax.set_title(name, fontsize=8)
        ax.set_aspect("equal")
    if title:
        fig.suptitle(title, fontsize=10)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=100, bbox_inches="tight")
    plt.close(fig)


def ablation_figure(summary: dict, out: Path, title: str = "", teacher: dict | None = None,
                    baseline: str = "baseline") -> dict[str, list[float]]:
    """An ablation table as a dot plot: mean over seeds (square) with the sample std, each seed a dot.

    ``summary`` is :func:`radocc.commands.ablate.summarize`'s second value: variant -> {"miou_mean",
    "miou_std", "lidarseg_mean", "lidarseg_std", "miou": [per seed], "lidarseg": [per seed], ...}; the
    means and stds are drawn as the table computed them. Two panels, Occ3D mIoU and lidarseg mIoU, each zoomed to its values (a bar
    from zero would hide differences of tenths); the ``baseline`` variant's mean is a dashed line and its mean +- 2 std
    (the issue's bar for a gain) a shaded band; ``teacher`` ({"miou", "lidarseg"}) adds the teacher's
    value as a dotted line. Returns, per panel, the means as drawn (read back from the axes), in the
    order of ``summary``.
    """
    names = list(summary)
    fig, axes = plt.subplots(1, 2, figsize=(11, 0.36 * len(names) + 1.4), sharey=True, squeeze=False)
    drawn: dict[str, list[float]] = {}
    y = np.arange(len(names))[::-1]
    for ax, key, label in zip(axes[0], ("miou", "lidarseg"), ("Occ3D mIoU (%)", "lidarseg mIoU (%)")):
        means = [summary[n][f"{key}_mean"] for n in names]
        stds = [summary[n][f"{key}_std"] if summary[n][f"{key}_std"] == summary[n][f"{key}_std"] else 0.0
                for n in names]  # one seed: no spread to draw
        i = names.index(baseline) if baseline in summary else None
        if i is not None and means[i] == means[i]:
            bm, bs = means[i], stds[i]
            ax.axvline(bm, color="0.3", ls="--", lw=1)
            ax.axvspan(bm - 2 * bs, bm + 2 * bs, color="0.5", alpha=0.2, lw=0)
        if teacher is not None:
            ax.axvline(teacher[key], color="tab:red", ls=":", lw=1.2, label="teacher")
        for yi, n in zip(y, names):
            v = [x for x in summary[n].get(key, []) if x == x]
            ax.plot(v, [yi] * len(v), ".", color="0.35" if n == baseline else "tab:blue", ms=5, alpha=0.7)
        line = ax.errorbar(means, y, xerr=stds, fmt="s", color="k", ms=5, capsize=3, lw=1)
        ax.set_xlabel(label)
        ax.grid(axis="x", alpha=0.3)
        drawn[key] = [float(x) for x in line.lines[0].get_xdata()]
    axes[0, 0].set_yticks(y)
    axes[0, 0].set_yticklabels([f"{n} ({len(summary[n].get('miou', []))})" for n in names], fontsize=8)
    axes[0, 0].set_ylim(-0.6, len(names) - 0.4)
    legend = f"mean ± sample std over seeds (dots: seeds; band: {baseline} ± 2 std" + ("; dotted: teacher)" if teacher else ")")
    fig.suptitle(f"{title}: {legend}" if title else legend, fontsize=9)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return drawn
