import os
from pathlib import Path

import numpy as np
import pytest
import torch

torch.set_num_threads(2)

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
OCC3D_SAMPLE = SHARED / "data" / "occ3d-sample" / "labels.npz"


@pytest.fixture(scope="session")
def occ3d_sample():
    """The real Occ3D-nuScenes label file from ../shared (required in CI, skipped elsewhere)."""
    if not OCC3D_SAMPLE.exists():
        if os.environ.get("CI"):
            pytest.fail(f"{OCC3D_SAMPLE} is missing in CI")
        pytest.skip(f"{OCC3D_SAMPLE} not present")
    with np.load(OCC3D_SAMPLE) as d:
        return {k: d[k] for k in d.files}
