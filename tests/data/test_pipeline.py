"""Index building and the sample pipeline, on the synthetic world and on a nuScenes-layout folder
that carries the real Occ3D label file."""
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from radocc.classes import FREE
from radocc.data.augment import image_aug_matrix
from radocc.data.cameras import CAMERA_NAMES
from radocc.data.dataset import DataConfig, OccDataset, collate
from radocc.data.index import build_index, load_index
from radocc.data.synth import PRESETS, VERSION, synthesize
from radocc.ops import VoxelGrid, density_from_labels, pixel_to_ray, rays_from_pixels, render_volume
from radocc.segments.maps import warp_segment_map

MINI = PRESETS["mini"].grid


@pytest.fixture(scope="module")
def synth_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("synth_pipe")
    synthesize(root, scenes=2, frames=3, seed=5, progress=False)
    return root


@pytest.fixture(scope="module")
def real_labels_root(tmp_path_factory, occ3d_sample):
    """A one-scene nuScenes-layout folder on the Occ3D grid whose labels are the real Occ3D file."""
    root = tmp_path_factory.mktemp("real_layout")
    synthesize(root, scenes=1, frames=2, seed=1, preset="occ3d", image=(36, 64), lidar_azimuths=180, progress=False)
    src = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "occ3d-sample" / "labels.npz"
    for f in (root / "gts").rglob("labels.npz"):
        shutil.copyfile(src, f)
    return root


def test_index_lists_every_sample_with_its_files_and_split(synth_root, tmp_path):
    index = build_index(synth_root, VERSION, out=tmp_path / "index.json", progress=False)
    assert {k: len(v) for k, v in index["splits"].items()} == {"train": 3, "val": 3}
    rec = index["splits"]["train"][1]
    assert set(rec["cams"]) == set(CAMERA_NAMES)
    assert np.array(rec["cams"]["CAM_FRONT"]["K"]).shape == (3, 3)
    assert np.array(rec["cams"]["CAM_FRONT"]["cam2ego"]).shape == (4, 4)
    assert rec["prev"] and rec["next"] and rec["lidarseg"] and rec["occ3d"].endswith("labels.npz")
    assert len(rec["lidar"]["sweeps"]) == 1  # the previous keyframe's LiDAR
    assert load_index(tmp_path / "index.json")["splits"]["val"][0]["scene"] == "scene-0001"


def test_missing_files_are_reported_and_their_samples_skipped(synth_root, tmp_path):
    broken = tmp_path / "broken"
    shutil.copytree(synth_root, broken)
    img = sorted((broken / "samples" / "CAM_BACK").glob("*.jpg"))[0]
    img.unlink()
    labels = sorted((broken / "gts" / "scene-0001").rglob("labels.npz"))[0]
    labels.unlink()
    index = build_index(broken, VERSION, progress=False)
    reasons = sorted(m["reason"] for m in index["missing"])
    assert reasons == ["Occ3D labels missing", "camera image missing"]
    assert sum(len(v) for v in index["splits"].values()) == 4


def _class_map(root, rec, cam):
    inst = np.load(root / "instances" / cam / f"{Path(rec['cams'][cam]['file']).stem}.npy")
    return np.where(inst >= 0, inst % 32, -1)


def _project(p_ego, K, cam2ego, img_aug=None, bda=None):
    if bda is not None:
        p_ego = p_ego @ torch.linalg.inv(bda)[:3, :3].T
    e2c = torch.linalg.inv(cam2ego)
    pc = p_ego @ e2c[:3, :3].T + e2c[:3, 3]
    uvw = pc @ K.T
    if img_aug is not None:
        uvw = uvw @ img_aug.T
    return uvw[:, :2] / uvw[:, 2:3], pc[:, 2]


def test_augmented_projection_lands_on_the_same_class(synth_root):
    """A LiDAR point through the augmented matrices hits the augmented image where that class is."""
    index = build_index(synth_root, VERSION, progress=False)
    ds = OccDataset(index, "train", DataConfig(grid=MINI, input_size=(64, 176), lidar=True), train=True, seed=1)
    agree = total = 0
    for i in range(len(ds)):
        s = ds[i]
        rec = ds.samples[i]
        pts = s["lidarseg_points"]
        for c, cam in enumerate(CAMERA_NAMES):
            cls = torch.from_numpy(_class_map(synth_root, rec, cam))
            warped = warp_segment_map(cls, s["img_aug"][c], (64, 176))
            uv0, z = _project(pts @ torch.linalg.inv(s["bda"])[:3, :3].T, s["K"][c], s["cam2ego"][c])  # un-augmented
            uv1, _ = _project(pts, s["K"][c], s["cam2ego"][c], s["img_aug"][c], s["bda"])
            ok = (z > 0.5) & (uv0[:, 0] >= 0) & (uv0[:, 0] < cls.shape[1]) & (uv0[:, 1] >= 0) & (uv0[:, 1] < cls.shape[0])
            ok &= (uv1[:, 0] >= 0) & (uv1[:, 0] < 176) & (uv1[:, 1] >= 0) & (uv1[:, 1] < 64)
            # the augmented projection is the augmentation of the original one, to float precision
            h0 = torch.cat([uv0[ok], torch.ones(int(ok.sum()), 1)], 1) @ s["img_aug"][c].T
            assert (h0[:, :2] / h0[:, 2:] - uv1[ok]).abs().max() < 1e-2
            # and the class there is the same, away from class borders (nearest sampling of a
            # downscaled image moves a border by up to a pixel)
            pad = torch.nn.functional.pad(cls[None, None].float(), (1, 1, 1, 1), mode="replicate")[0, 0]
            win = torch.stack([pad[1 + dy : 1 + dy + cls.shape[0], 1 + dx : 1 + dx + cls.shape[1]]
                               for dy in (-1, 0, 1) for dx in (-1, 0, 1)])
            interior = (win == win[4]).all(0)[uv0[ok, 1].long(), uv0[ok, 0].long()]
            a = cls[uv0[ok, 1].long(), uv0[ok, 0].long()]
            b = warped[uv1[ok, 1].long(), uv1[ok, 0].long()]
            agree += (a == b)[interior].sum().item()
            total += interior.sum().item()
    assert total > 2000
    assert agree / total > 0.995, agree / total


def test_bev_flips_keep_labels_and_points_aligned(synth_root):
    index = build_index(synth_root, VERSION, progress=False)
    cfg = DataConfig(grid=MINI, input_size=(64, 176))
    plain = OccDataset(index, "val", cfg, train=False)
    aug = OccDataset(index, "val", cfg, train=True, seed=2)
    flipped_seen = set()
    for i in range(len(plain)):
        a, b = plain[i], aug[i]
        flipped_seen.add((b["bda"][0, 0].item(), b["bda"][1, 1].item()))
        (ia, ina), (ib, inb) = MINI.voxel_index(a["lidarseg_points"]), MINI.voxel_index(b["lidarseg_points"])
        both = ina & inb
        la = a["semantics"][ia[both, 0], ia[both, 1], ia[both, 2]]
        lb = b["semantics"][ib[both, 0], ib[both, 1], ib[both, 2]]
        # the same points carry the same voxel labels with or without the flips (a point exactly on
        # a voxel face may fall on the other side of it once mirrored)
        assert both.sum() > 1000 and (la == lb).float().mean() > 0.999
        assert (a["semantics"] != FREE).sum() == (b["semantics"] != FREE).sum()
    assert len(flipped_seen) > 1


def _first_hit_voxel(labels, rays, grid):
    out = render_volume(density_from_labels(labels[None]), None, rays, grid)
    w = out.weights
    best = torch.zeros(len(rays), dtype=torch.long)
    top = torch.full((len(rays),), -1.0)
    top = top.scatter_reduce(0, out.samples.ray_indices, w, reduce="amax")
    is_top = w >= top[out.samples.ray_indices] - 1e-12
    best[out.samples.ray_indices[is_top]] = out.samples.index[is_top]
    return best, out.escaped < 0.5


def _check_rays_hit_same_voxels(ds, grid, n_check=3):
    agree = total = 0
    for i in range(min(n_check, len(ds))):
        s = ds[i]
        g = torch.Generator().manual_seed(i)
        b = torch.zeros(3000, dtype=torch.long)
        v = torch.randint(0, 6, (3000,), generator=g)
        h, w = ds.cfg.input_size
        pix = torch.stack([torch.rand(3000, generator=g) * w, torch.rand(3000, generator=g) * h], -1)
        rays_aug = rays_from_pixels(b, v, pix, s["K"][None], s["cam2ego"][None], s["img_aug"][None], s["bda"][None])
        hit_aug, ok_aug = _first_hit_voxel(s["semantics"], rays_aug, grid)
        # the original pixel each augmented pixel came from, through the un-augmented labels
        p = torch.cat([pix, torch.ones(3000, 1)], 1)
        src = (p[:, None, :] @ torch.linalg.inv(s["img_aug"][v]).transpose(1, 2))[:, 0]
        src = src[:, :2] / src[:, 2:]
        o, d = pixel_to_ray(src, s["K"][v], s["cam2ego"][v])
        from radocc.ops import Rays

        rays_orig = Rays(o, d, b, v)
        fx, fy = s["bda"][0, 0] < 0, s["bda"][1, 1] < 0
        lab0 = s["semantics"]
        if fx:
            lab0 = lab0.flip(0)
        if fy:
            lab0 = lab0.flip(1)
        hit0, ok0 = _first_hit_voxel(lab0, rays_orig, grid)
        X, Y, Z = grid.shape
        ix, iy, iz = hit0 // (Y * Z), (hit0 // Z) % Y, hit0 % Z
        ix = X - 1 - ix if fx else ix
        iy = Y - 1 - iy if fy else iy
        mapped = (ix * Y + iy) * Z + iz
        both = ok_aug & ok0
        agree += (mapped[both] == hit_aug[both]).sum().item()
        total += both.sum().item()
    return agree, total


def test_augmented_rays_hit_the_voxels_of_their_source_pixels(synth_root):
    index = build_index(synth_root, VERSION, progress=False)
    ds = OccDataset(index, "train", DataConfig(grid=MINI, input_size=(64, 176), lidar=False), train=True, seed=3)
    agree, total = _check_rays_hit_same_voxels(ds, MINI)
    assert total > 3000 and agree / total > 0.995, agree / total


def test_real_occ3d_labels_folder_through_the_pipeline(real_labels_root, occ3d_sample):
    index = build_index(real_labels_root, VERSION, progress=False)
    grid = VoxelGrid.occ3d()
    cfg = DataConfig(grid=grid, input_size=(32, 56), lidar=True)
    plain = OccDataset(index, "train", cfg, train=False)
    s = plain[0]
    assert torch.equal(s["semantics"], torch.from_numpy(occ3d_sample["semantics"]).long())
    assert torch.equal(s["mask_camera"], torch.from_numpy(occ3d_sample["mask_camera"]).bool())
    aug = OccDataset(index, "train", cfg, train=True, seed=4)
    agree, total = _check_rays_hit_same_voxels(aug, grid, n_check=1)
    assert total > 1000 and agree / total > 0.995, agree / total


def test_sample_fields_history_segments_and_collate(synth_root):
    index = build_index(synth_root, VERSION, progress=False)
    cfg = DataConfig(grid=MINI, input_size=(64, 176), history=2, sweeps=1, segments="instance")
    ds = OccDataset(index, "train", cfg, train=True)
    s = ds[2]
    assert s["images"].shape == (6, 3, 64, 176) and s["img_aug"].shape == (6, 3, 3)
    assert s["history_images"].shape == (2, 6, 3, 64, 176) and s["history_poses"].shape == (2, 4, 4)
    assert s["semantics"].shape == MINI.shape and s["mask_camera"].dtype == torch.bool
    assert s["segments"].shape == (6, 64, 176) and s["segments"].min() >= -1
    assert s["points"].shape[1] == 5 and (s["points"][:, 4] > 0).any()  # a sweep with a time lag
    assert s["lidarseg_labels"].max() <= 16 and len(s["lidarseg_labels"]) == len(s["lidarseg_points"])
    # a zero-motion history is the identity; the first frame of a scene repeats itself
    first = ds[0]
    assert torch.allclose(first["history_poses"], torch.eye(4).expand(2, 4, 4), atol=1e-6)
    eval_ds = OccDataset(index, "train", cfg, train=False)
    e = eval_ds[1]
    assert torch.equal(e["bda"], torch.eye(4))
    assert torch.allclose(e["img_aug"][0], torch.from_numpy(image_aug_matrix(176 / 264, (0.0, 0.0), False, 0.0, 176, 64)).float())
    batch = collate([ds[0], ds[1]])
    assert batch["images"].shape == (2, 6, 3, 64, 176) and len(batch["points"]) == 2


def test_each_pass_draws_new_augmentations_reproducibly(synth_root):
    index = build_index(synth_root, VERSION, progress=False)
    ds = OccDataset(index, "train", DataConfig(grid=MINI, input_size=(32, 88), lidar=False), train=True, seed=4)
    a0, a0_again, a1 = ds[(0, 1)], ds[(0, 1)], ds[(1, 1)]
    assert torch.equal(a0["img_aug"], a0_again["img_aug"]) and torch.equal(a0["images"], a0_again["images"])
    assert not torch.equal(a0["img_aug"], a1["img_aug"])  # epoch 1 draws another augmentation of sample 1
    assert torch.equal(ds[1]["img_aug"], a0["img_aug"])  # a plain index is epoch 0


def test_training_sampler_yields_epoch_and_index_and_resumes_in_place():
    from radocc.engine.run import StepSampler

    full = list(StepSampler(5, seed=2, batch_size=2, total_steps=6))
    assert len(full) == 12 and [e for e, _ in full] == [0] * 5 + [1] * 5 + [2] * 2
    assert sorted(i for e, i in full if e == 0) == list(range(5))  # each epoch is a permutation
    assert list(StepSampler(5, seed=2, batch_size=2, total_steps=6, start_step=4)) == full[8:]


def test_train_config_sets_the_image_rescale_and_rotation_ranges(synth_root):
    """``[train] image_scale = [1, 1]`` and ``image_rotate_deg = [0, 0]``: every training image is the eval resize,
    horizontally flipped or not (the flip stays on); the preset's ranges give rescaled, rotated images; a bad range
    is refused."""
    import dataclasses

    from radocc.data.augment import AugConfig
    from radocc.engine.run import data_config
    from radocc.models.config import load_config

    cfg = load_config("tiny")
    index = build_index(synth_root, VERSION, progress=False)
    plain = OccDataset(index, "train", data_config(cfg, "baseline", segments=False), train=False)[0]["img_aug"]
    base = plain[0, :2, :2]
    assert torch.allclose(base, torch.diag(base.diagonal()))  # a resize, no rotation
    flat = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, image_scale=(1.0, 1.0), image_rotate_deg=(0.0, 0.0)))
    ds = OccDataset(index, "train", data_config(flat, "baseline", segments=False), train=True, seed=3)
    flips = set()
    for e in range(4):
        a = ds[(e, 0)]["img_aug"]
        for v in range(a.shape[0]):
            assert torch.allclose(a[v, :2, :2].abs(), base.abs(), atol=1e-6)  # the eval scale, no rotation
            assert torch.allclose(a[v, 1, 2], plain[v, 1, 2], atol=1e-4)  # the same rows: the horizon stays put
            flips.add(bool(a[v, 0, 0] < 0))
    assert flips == {True, False}
    aug = OccDataset(index, "train", data_config(cfg, "baseline", segments=False), train=True, seed=3)[(0, 0)]["img_aug"]
    assert not torch.allclose(aug[:, :2, :2].abs(), base.abs().expand(aug.shape[0], 2, 2), atol=1e-3)
    with pytest.raises(ValueError, match="scale range"):
        AugConfig(scale=(1.1, 0.9))
    with pytest.raises(ValueError, match="scale range"):
        AugConfig(scale=(0.0, 1.0))
    with pytest.raises(ValueError, match="rotation range"):
        AugConfig(rotate_deg=(5.0, -5.0))
