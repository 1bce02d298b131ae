"""warp_image: its whole-pixel path (crop and mirror by indexing) against the grid_sample warp it replaces."""
import numpy as np
import pytest
import torch

from radocc.data.augment import AugConfig, image_aug_matrix, sample_image_aug, warp_image, warp_image_bilinear


def _img(c=3, h=12, w=20, seed=0):
    return torch.rand(c, h, w, generator=torch.Generator().manual_seed(seed))


@pytest.mark.parametrize("flip", [False, True])
def test_identity_and_flip_are_the_image_and_its_mirror(flip):
    img = _img()
    A = torch.from_numpy(image_aug_matrix(1.0, (0.0, 0.0), flip, 0.0, 20, 12))
    out = warp_image(img, A, (12, 20))
    assert torch.equal(out, img.flip(-1) if flip else img)
    assert out.data_ptr() != img.data_ptr()  # a new tensor, as grid_sample's
    # the bilinear warp is the same function: at pixel centres its weights are 1 and 0, up to its float32 grid
    assert torch.allclose(out, warp_image_bilinear(img, A, (12, 20)), atol=1e-4)


@pytest.mark.parametrize("flip", [False, True])
def test_integer_crop(flip):
    img = _img(h=16, w=30)
    A = torch.from_numpy(image_aug_matrix(1.0, (7.0, 4.0), flip, 0.0, 20, 12))
    out = warp_image(img, A, (12, 20))
    crop = img[:, 4:16, 7:27]
    assert torch.equal(out, crop.flip(-1) if flip else crop)  # by hand: rows 4..15, columns 7..26
    assert torch.allclose(out, warp_image_bilinear(img, A, (12, 20)), atol=1e-4)


@pytest.mark.parametrize("scale,crop,rot", [(1.05, (0.0, 0.0), 0.0),   # rescale
                                            (1.0, (0.5, 0.0), 0.0),    # half-pixel shift
                                            (1.0, (0.0, 0.0), 3.0),    # rotation
                                            (1.0, (12.0, 0.0), 0.0)])  # crop past the image: zeros there
def test_other_matrices_take_the_bilinear_path(scale, crop, rot):
    img = _img()
    A = torch.from_numpy(image_aug_matrix(scale, crop, False, rot, 20, 12))
    assert torch.equal(warp_image(img, A, (12, 20)), warp_image_bilinear(img, A, (12, 20)))


def test_the_study_presets_augmentation_is_whole_pixels():
    """No rescale or rotation (configs/study*.toml): every sampled matrix takes the indexing path."""
    rng = np.random.default_rng(0)
    img = _img(h=24, w=66)
    for _ in range(8):
        A = torch.from_numpy(sample_image_aug(rng, (24, 66), (24, 66), AugConfig(scale=(1.0, 1.0), rotate_deg=(0.0, 0.0))))
        out = warp_image(img, A, (24, 66))
        assert torch.equal(out, img) or torch.equal(out, img.flip(-1))
