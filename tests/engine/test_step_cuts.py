"""Two cheaper training steps for students: [train] cameras_per_step (k of the sample's cameras a step, the voxel
losses restricted to what those cameras see) and [train] coarse_image_size / coarse_until (progressive resizing: the
first part of the steps on smaller images, the pixel transform rescaled with them). The teacher stage ignores both;
the camera draw is a function of (seed, step)."""
import dataclasses

import pytest
import torch

from radocc.engine.module import (OccupancyModule, camera_subset, coarse_batch, draw_cameras, occupancy_loss,
                                  render_grid, segments_on_grid)
from radocc.models import load_config
from radocc.ops.rays import resize_images
from radocc.ops.visibility import voxels_in_view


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
    losses of different inputs or over different voxels agree."""
    with torch.no_grad():
        for p in module.parameters():
            p.add_(scale * torch.randn_like(p))


@pytest.fixture(scope="module")
def batch(tiny_world):
    from radocc.data.dataset import OccDataset, collate
    from radocc.engine.run import data_config

    ds = OccDataset(str(tiny_world / "index.json"), "train", data_config(_cfg(), "teacher", True), train=True)
    return collate([ds[0]])


def test_draw_is_a_sorted_subset_fixed_by_seed_and_step():
    a = draw_cameras(6, 3, 0, 5)
    assert a.tolist() == sorted(set(a.tolist())) and len(a) == 3 and 0 <= int(a.min()) and int(a.max()) < 6
    assert torch.equal(a, draw_cameras(6, 3, 0, 5))
    draws = {tuple(draw_cameras(6, 2, 0, s).tolist()) for s in range(40)}
    assert len(draws) > 8  # steps draw different pairs (15 possible)
    assert {c for d in draws for c in d} == set(range(6))
    for bad in (0, 7):
        with pytest.raises(ValueError, match="cameras_per_step must be in 1..6"):
            draw_cameras(6, bad, 0, 0)


def test_subset_slices_every_per_camera_field_and_marks_their_voxels(batch):
    grid = _cfg().grid.build()
    cams = torch.tensor([1, 4])
    sub = camera_subset(batch, cams, grid)
    for key in ("images", "K", "cam2ego", "img_aug", "segments"):
        assert sub[key].shape[1] == 2 and torch.equal(sub[key], batch[key][:, [1, 4]]), key
    for key in ("bda", "semantics", "mask_camera", "points"):
        assert sub[key] is batch[key], key
    one = [voxels_in_view(grid, batch["K"][:, [c]], batch["cam2ego"][:, [c]], batch["img_aug"][:, [c]], batch["bda"],
                          tuple(batch["images"].shape[-2:])) for c in (1, 4)]
    assert torch.equal(sub["view_mask"], one[0] | one[1])
    everything = camera_subset(batch, torch.arange(6), grid)["view_mask"]
    assert 0 < int(sub["view_mask"].sum()) < int(everything.sum())
    # the six cameras see most of what mask_camera holds (its remainder: voxels seen only by their corners)
    m = batch["mask_camera"]
    assert float((everything & m).sum() / m.sum()) > 0.85


def test_student_step_trains_on_the_drawn_cameras_and_their_voxels(batch):
    torch.manual_seed(0)
    cfg = _cfg(cameras_per_step=2)
    m = OccupancyModule(cfg, "baseline").eval()  # eval: batch norm as a fixed function, so two forwards agree
    _jitter(m)
    cams = draw_cameras(6, 2, cfg.train.seed, 0)
    sub = camera_subset(batch, cams, cfg.grid.build())
    seen = []
    forward = m.model.forward
    m.model.forward = lambda **kw: seen.append(kw["images"].shape[1]) or forward(**kw)
    with torch.no_grad():
        loss = m.training_step(batch, 0)
        logits = forward(images=sub["images"], K=sub["K"], cam2ego=sub["cam2ego"], img_aug=sub["img_aug"],
                         bda=sub["bda"])["logits"]
    assert seen == [2]
    ref = occupancy_loss(logits, batch["semantics"], batch["mask_camera"] & sub["view_mask"])
    assert float(loss) == pytest.approx(float(ref), rel=1e-5)
    unrestricted = occupancy_loss(logits, batch["semantics"], batch["mask_camera"])
    assert abs(float(unrestricted) - float(ref)) > 1e-3


def test_teacher_ignores_cameras_per_step_and_refusals(batch):
    torch.manual_seed(0)
    a = OccupancyModule(_cfg(cameras_per_step=2), "teacher").eval()
    b = OccupancyModule(_cfg(), "teacher").eval()
    b.load_state_dict(a.state_dict())
    with torch.no_grad():
        assert float(a.training_step(batch, 0)) == pytest.approx(float(b.training_step(batch, 0)), rel=1e-6)
    with pytest.raises(ValueError, match="cameras_per_step must be >= 0"):
        OccupancyModule(_cfg(cameras_per_step=-1), "baseline")
    cfg = _cfg(cameras_per_step=2)
    with pytest.raises(ValueError, match="TPV student"):
        OccupancyModule(dataclasses.replace(cfg, student=dataclasses.replace(cfg.student, kind="tpv")), "baseline")


def test_distiller_step_sees_the_teacher_on_every_camera_and_kd_on_the_drawn_voxels(batch):
    from radocc.distill import prob_kd_loss
    from radocc.models import FusionTeacher

    torch.manual_seed(0)
    cfg = _cfg(cameras_per_step=3, lambda_rdc=0.0, lambda_sad=0.0, lambda_kl=0.0, lambda_prob_kd=1.0)
    teacher = FusionTeacher(cfg).eval()
    _jitter(teacher)
    m = OccupancyModule(cfg, "distill", teacher=teacher).eval()
    _jitter(m)
    sub = camera_subset(batch, draw_cameras(6, 3, cfg.train.seed, 0), cfg.grid.build())
    with torch.no_grad():
        loss = m.training_step(batch, 0)
        t_logits = teacher(batch["points"], images=batch["images"], K=batch["K"], cam2ego=batch["cam2ego"],
                           img_aug=batch["img_aug"], bda=batch["bda"])["logits"]
        s_logits = m.model(images=sub["images"], K=sub["K"], cam2ego=sub["cam2ego"], img_aug=sub["img_aug"],
                           bda=sub["bda"])["logits"]
    mask = batch["mask_camera"] & sub["view_mask"]
    ref = occupancy_loss(s_logits, batch["semantics"], mask) + prob_kd_loss(t_logits, s_logits, mask=sub["view_mask"])
    assert float(loss) == pytest.approx(float(ref), rel=1e-5)
    whole = occupancy_loss(s_logits, batch["semantics"], mask) + prob_kd_loss(t_logits, s_logits)
    assert abs(float(whole) - float(ref)) > 1e-4


def test_coarse_batch_resizes_images_and_transform_keeps_segments_whole(batch):
    c = coarse_batch(batch, (16, 44))
    assert c["images"].shape == (1, 6, 3, 16, 44)
    scale = torch.diag(torch.tensor([44 / 88, 16 / 32, 1.0]))
    torch.testing.assert_close(c["img_aug"], scale @ batch["img_aug"])
    # a 2x reduction of the bilinear kind averages each 2 x 2 block
    torch.testing.assert_close(c["images"][0, 0, :, 3, 5], batch["images"][0, 0, :, 6:8, 10:12].mean((-1, -2)))
    # segment maps stay whole; on the coarse render grid each pixel takes the full image's segment under its
    # centre: coarse pixel i spans full pixels 2i, 2i + 1 and its centre, 2i + 1, falls at the start of the second
    img_aug, hw = render_grid(c, 1.0)
    assert hw == (16, 44)
    assert torch.equal(segments_on_grid(c["segments"], hw), batch["segments"][:, :, 1::2, 1::2])
    assert not torch.equal(batch["segments"][:, :, ::2, ::2], batch["segments"][:, :, 1::2, 1::2])  # the rule matters
    for key in ("K", "cam2ego", "bda", "semantics", "points", "segments"):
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


def test_coarse_distiller_step_gives_each_ray_the_full_images_segment_under_its_centre(batch):
    from radocc.models import FusionTeacher

    torch.manual_seed(0)
    cfg = _cfg(coarse_image_size=(16, 44), coarse_until=0.5, render_scale=1.0)  # RDC + RSC, SAD on
    assert cfg.train.lambda_sad > 0
    teacher = FusionTeacher(cfg).eval()
    m = OccupancyModule(cfg, "distill", teacher=teacher).eval()
    seen, forward = [], m.distill.forward
    m.distill.forward = lambda *a, **kw: seen.append((a[4], kw["segments"])) or forward(*a, **kw)
    with torch.no_grad():
        loss = m.training_step(batch, 0)
    hw, segments = seen[0]
    assert hw == (16, 44) and torch.isfinite(loss)
    assert torch.equal(segments, batch["segments"][:, :, 1::2, 1::2])


def test_teacher_ignores_coarse_images_and_refusals(batch):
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
