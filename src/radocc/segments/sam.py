"""Segment Anything (``segment-anything``): automatic masks resolved to one segment map per image.

The checkpoint is a path the user gives (nothing is downloaded). Official checkpoints:
``sam_vit_b_01ec64.pth``, ``sam_vit_l_0b3195.pth``, ``sam_vit_h_4b8939.pth``.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from radocc.segments.maps import masks_to_segment_map

MODEL_TYPES = ("vit_b", "vit_l", "vit_h")


class SamSegmenter:
    """SAM's automatic mask generator -> int32 (H, W) segment maps (small masks over large).

    Args:
        checkpoint: path to a SAM checkpoint (.pth).
        model_type: ``vit_b``, ``vit_l`` or ``vit_h``, matching the checkpoint.
        device: torch device.
        **generator_kwargs: passed to ``SamAutomaticMaskGenerator`` (points_per_side,
            pred_iou_thresh, stability_score_thresh, min_mask_region_area, ...).
    """

    def __init__(self, checkpoint: str | Path | None, model_type: str = "vit_b", device: str = "cpu", *,
                 model=None, **generator_kwargs) -> None:
        from segment_anything import SamAutomaticMaskGenerator, sam_model_registry

        if model is None:
            if model_type not in MODEL_TYPES:
                raise ValueError(f"SAM model_type must be one of {MODEL_TYPES}, got {model_type!r}")
            if checkpoint is None or not Path(checkpoint).is_file():
                raise FileNotFoundError(
                    f"SAM checkpoint not found: {checkpoint}. Download one of the official checkpoints "
                    f"(e.g. sam_vit_b_01ec64.pth for vit_b) and pass its path; radocc downloads nothing."
                )
            try:
                model = sam_model_registry[model_type](checkpoint=str(checkpoint))
            except RuntimeError as err:  # wrong model_type for the weights: size mismatches
                raise ValueError(f"{checkpoint}: does not load as SAM {model_type} ({err.__class__.__name__}: "
                                 f"{str(err)[:200]})") from err
        self.model = model.to(device).eval()
        self.generator = SamAutomaticMaskGenerator(self.model, **generator_kwargs)

    @classmethod
    def from_model(cls, model, **generator_kwargs) -> "SamSegmenter":
        """Wrap an already built SAM model (e.g. a randomly initialised one in tests)."""
        return cls(None, model=model, **generator_kwargs)

    def __call__(self, image: np.ndarray) -> np.ndarray:
        """(H, W, 3) uint8 RGB image -> int32 (H, W) segment map (-1 where no mask)."""
        img = np.asarray(image)
        if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
            raise ValueError(f"SAM needs a (H, W, 3) uint8 RGB image, got {img.dtype} {img.shape}")
        masks = self.generator.generate(img)
        return masks_to_segment_map([m["segmentation"] for m in masks], shape=img.shape[:2])
