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
