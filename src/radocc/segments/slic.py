"""SLIC superpixels (scikit-image): the paper's "super pixel" segment row (Table 5)."""
from __future__ import annotations

import numpy as np


def slic_segments(image: np.ndarray, n_segments: int = 100, compactness: float = 10.0, sigma: float = 1.0) -> np.ndarray:
    """(H, W, 3) RGB image (uint8 or float in [0, 1]) -> int32 (H, W) superpixel ids from 0."""
    from skimage.segmentation import slic

    img = np.asarray(image)
    if img.ndim != 3 or img.shape[2] != 3:
        raise ValueError(f"image must be (H, W, 3), got shape {img.shape}")
    if img.dtype == np.uint8:
        img = img.astype(np.float32) / 255.0
    seg = slic(img, n_segments=n_segments, compactness=compactness, sigma=sigma, start_label=0, channel_axis=-1)
    return seg.astype(np.int32)
