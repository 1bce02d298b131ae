"""[train] coarse_image_size / coarse_until: progressive resizing, the first part of a student's steps on smaller
images with the pixel transform rescaled with them; the teacher stage ignores it."""
import dataclasses

import pytest
import torch

from radocc.engine.module import OccupancyModule, coarse_batch, occupancy_loss
from radocc.models import load_config
from radocc.ops.rays import resize_images


def _cfg(**train_kw):
    cfg = load_config("tiny")
    s = dataclasses.replace(cfg.student, image_size=(32, 88), neck_channels=16, context_channels=8, decoder_channels=8,
                            decoder_blocks=2, backbone="resnet18")
    te = dataclasses.replace(cfg.teacher, lidar_channels=8, fusion_channels=8)
    tr = dataclasses.replace(cfg.train, workers=0, num_rays=256, warmup_iters=1, lambda_lovasz=0.0, lambda_depth=0.0,
                             max_steps=8, **train_kw)
    return dataclasses.replace(cfg, student=s, teacher=te, train=tr)


def _jitter(module, scale=0.05):
    """Noise on every weight: a fresh model's zero-started heads give near-constant logits, which would make
    losses of different inputs agree."""
    with torch.no_grad():
        for p in module.parameters():
            p.add_(scale * torch.randn_like(p))


@pytest.fixture(scope="module")
def batch(tiny_world):
    from radocc.data.dataset import OccDataset, collate
    from radocc.engine.run import data_config

    ds = OccDataset(str(tiny_world / "index.json"), "train", data_config(_cfg(), "teacher", True), train=True)
    return collate([ds[0]])


def test_coarse_batch_resizes_images_transform_and_segments(batch):
    c = coarse_batch(batch, (16, 44))
    assert c["images"].shape == (1, 6, 3, 16, 44) and c["segments"].shape == (1, 6, 16, 44)
    scale = torch.diag(torch.tensor([44 / 88, 16 / 32, 1.0]))
    torch.testing.assert_close(c["img_aug"], scale @ batch["img_aug"])
    # a 2x reduction of the bilinear kind averages each 2 x 2 block
    torch.testing.assert_close(c["images"][0, 0, :, 3, 5], batch["images"][0, 0, :, 6:8, 10:12].mean((-1, -2)))
    # segment ids are picked, not blended: nearest keeps the top-left pixel of each block
    assert torch.equal(c["segments"], batch["segments"][:, :, ::2, ::2])
    for key in ("K", "cam2ego", "bda", "semantics", "points"):
        assert c[key] is batch[key], key


def test_student_step_trains_on_coarse_images_until_the_switch(batch):
    torch.manual_seed(0)
    coarse = OccupancyModule(_cfg(coarse_image_size=(16, 44), coarse_until=0.5), "baseline").eval()
    _jitter(coarse)
    full = OccupancyModule(_cfg(coarse_image_size=(16, 44), coarse_until=0.1), "baseline").eval()  # int(0.8) = 0 steps
    full.load_state_dict(coarse.state_dict())
    sizes, forward = [], coarse.model.forward

    def spy(_f):
        return lambda **kw: sizes.append(tuple(kw["images"].shape[-2:])) or _f(**kw)

    coarse.model.forward, full.model.forward = spy(forward), spy(full.model.forward)
    with torch.no_grad():
        loss_coarse, loss_full = coarse.training_step(batch, 0), full.training_step(batch, 0)
        images, aug = resize_images(batch["images"], batch["img_aug"], (16, 44))
        logits = forward(images=images, K=batch["K"], cam2ego=batch["cam2ego"], img_aug=aug, bda=batch["bda"])["logits"]
    assert sizes[:2] == [(16, 44), (32, 88)]
    assert float(loss_coarse) == pytest.approx(float(occupancy_loss(logits, batch["semantics"], batch["mask_camera"])),
                                               rel=1e-5)
    assert abs(float(loss_coarse) - float(loss_full)) > 1e-4


def test_teacher_ignores_it_and_refusals(batch):
    torch.manual_seed(0)
    a = OccupancyModule(_cfg(coarse_image_size=(16, 44), coarse_until=0.5), "teacher").eval()
    b = OccupancyModule(_cfg(), "teacher").eval()
    b.load_state_dict(a.state_dict())
    with torch.no_grad():
        assert float(a.training_step(batch, 0)) == pytest.approx(float(b.training_step(batch, 0)), rel=1e-6)
    with pytest.raises(ValueError, match=r"coarse_until must be in \[0, 1\)"):
        OccupancyModule(_cfg(coarse_image_size=(16, 44), coarse_until=1.0), "baseline")
    for size in ((0, 0), (16.5, 44)):
        with pytest.raises(ValueError, match="needs a coarse_image_size of two whole numbers"):
            OccupancyModule(_cfg(coarse_until=0.5, coarse_image_size=size), "baseline")
