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



@pytest.fixture(scope="session")
def make_world(tmp_path_factory):
    """Builds a tiny synthetic world with its index.json in a fresh temporary folder:
    ``make_world(name, scenes=2, frames=2, seed=11) -> Path``."""
    from radocc.data.index import build_index
    from radocc.data.synth import VERSION, synthesize

    def make(name: str, *, scenes: int = 2, frames: int = 2, seed: int = 11) -> Path:
        root = tmp_path_factory.mktemp(name)
        synthesize(root, scenes=scenes, frames=frames, seed=seed, progress=False)
        build_index(root, VERSION, out=root / "index.json", progress=False)
        return root

    return make


@pytest.fixture(scope="session")
def tiny_world(make_world):
    """2 scenes x 2 frames (seed 11), built once for the engine and ablate tests (read-only there)."""
    return make_world("tiny_world")
