"""The two distillation recipes (the paper's text, the authors' code): LiDAR-pixel rays, recipes as
config files, EMA, the student's rendering supervision; each recipe trains for two steps."""
import csv
import dataclasses
import math

import pytest
import torch

from radocc.engine.module import (OccupancyModule, lidar_pixel_maps, oracle_logits, render_grid, rendered_distillation,
                                  segments_on_grid)
from radocc.engine.run import data_config, load_checkpoint, train
from radocc.models.config import apply_recipe, load_config, load_recipe, recipe_names

from test_engine import _cfg  # noqa: E402  (tests/engine is on sys.path)


@pytest.fixture(scope="module")
def world(tiny_world):
    return tiny_world


def _batch(world, cfg, i=0, train=True):
    from radocc.data.dataset import OccDataset, collate

    ds = OccDataset(str(world / "index.json"), "train", data_config(cfg, "distill", segments=False), train=train, seed=3)
    return collate([ds[(0, i)] if train else ds[i]])


def _rows(run_dir):
    return list(csv.DictReader(open(next(run_dir.rglob("metrics.csv")))))


def test_lidar_rays_land_on_returns_and_the_labels_render_the_lidar_depth(world):
    cfg = dataclasses.replace(_cfg(), train=dataclasses.replace(_cfg().train, ray_pixels="lidar", num_rays=0))
    batch = _batch(world, cfg)  # augmented: img_aug and bda are not the identity
    assert not torch.allclose(batch["img_aug"], torch.eye(3).expand_as(batch["img_aug"]))
    depth, cls = lidar_pixel_maps(batch, (1.0, 45.0))
    assert depth.shape == batch["images"].shape[:2] + batch["images"].shape[-2:]
    assert 0 < int((depth > 0).sum()) and bool(((depth == 0) | ((depth >= 1) & (depth < 45))).all())
    assert bool(((cls > 0) <= (depth > 0)).all())  # a class only where there is a return
    # every drawn ray's pixel has a return, and num_rays = 0 draws all of them
    rd = rendered_distillation(dataclasses.replace(cfg, train=dataclasses.replace(
        cfg.train, lambda_sad=0.0, lambda_kl=0.0, lambda_rdc=1.0)))
    rd.keep_renders = True
    labels = oracle_logits(batch["semantics"], 18)  # the labels as a model: hard surfaces
    from radocc.engine.module import rendered_losses

    rendered_losses(rd, cfg, batch, labels, labels.clone(), torch.Generator().manual_seed(0))
    rays = rd.last.rays
    px = rays.pixels.long()
    at = depth[rays.batch, rays.view, px[:, 1], px[:, 0]]
    assert len(rays) == int((depth > 0).sum()) and bool((at > 0).all())
    # each ray passes through the return its pixel holds: at that z-depth along the ray lies a LiDAR point
    # (off by at most the pixel's footprint, ~1/88 of the distance at this image width)
    from radocc.ops import ray_depth_scale

    scale = ray_depth_scale(rays, batch["cam2ego"], batch["bda"])
    p = rays.origins + (at * scale)[:, None] * rays.directions
    nearest = torch.cdist(p, batch["lidarseg_points"][0]).min(1).values
    assert bool((nearest <= 0.03 * at).all()), (nearest / at).max()
    # the label volume (the ideal teacher), rendered on those rays, ends at the returns up to its voxels
    # (0.4 x 0.4 x 0.8 m): in front of them, within about a voxel on objects and buildings
    z = rd.last.teacher.depth / scale
    c = cls[rays.batch, rays.view, px[:, 1], px[:, 0]]
    hit = rd.last.teacher.escaped < 0.5
    assert hit.float().mean() > 0.7
    err = (z - at)[hit]
    assert (err < 0.1).float().mean() > 0.95  # never behind the surface (the voxel face comes first)
    objects = ((c[hit] >= 1) & (c[hit] <= 10)) | (c[hit] >= 15)
    assert objects.sum() > 100 and err[objects].abs().median() < 0.45, err[objects].abs().median()


def test_a_render_scale_draws_the_lidar_rays_on_a_coarse_grid(world):
    # the authors' Swin-B config renders a quarter of the camera per side: the LiDAR pixel maps, the rays and
    # the segments are those of the coarse grid
    from radocc.engine.module import rendered_losses
    from radocc.ops import ray_depth_scale
    from radocc.ops.depth import pixel_maps_from_points

    cfg = dataclasses.replace(_cfg(), train=dataclasses.replace(_cfg().train, ray_pixels="lidar", num_rays=0,
                                                                 render_scale=0.5, lambda_sad=0.0, lambda_kl=0.0))
    batch = _batch(world, cfg)
    H, W = batch["images"].shape[-2:]
    depth, cls = lidar_pixel_maps(batch, (1.0, 45.0), 0.5)
    hw = (round(H * 0.5), round(W * 0.5))
    assert depth.shape[-2:] == hw and cls.shape == depth.shape
    # the same maps as pooling the image's projections into the grid's patches (another code path)
    pts, lab = batch["lidarseg_points"][0], batch["lidarseg_labels"][0]
    d2, c2 = pixel_maps_from_points(pts, lab, batch["K"][0], batch["cam2ego"][0], batch["img_aug"][0], batch["bda"][0],
                                    (H, W), feat_hw=hw)
    d2 = torch.where((d2 >= 1) & (d2 < 45), d2, torch.zeros_like(d2))
    assert torch.allclose(depth[0], d2) and torch.equal(cls[0], torch.where(d2 > 0, c2, torch.zeros_like(c2)))
    full = lidar_pixel_maps(batch, (1.0, 45.0))[0]
    assert 0 < int((depth > 0).sum()) < int((full > 0).sum())
    given = lidar_pixel_maps(batch, (1.0, 45.0), 0.5, render_grid(batch, 0.5))  # the caller's grid: the same maps
    assert torch.equal(given[0], depth) and torch.equal(given[1], cls)
    rd = rendered_distillation(dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, lambda_rdc=1.0)))
    rd.keep_renders = True
    labels = oracle_logits(batch["semantics"], 18)
    rendered_losses(rd, cfg, batch, labels, labels.clone(), torch.Generator().manual_seed(0))
    rays = rd.last.rays
    px = rays.pixels.long()
    assert bool((px[:, 0] < hw[1]).all()) and bool((px[:, 1] < hw[0]).all())
    at = depth[rays.batch, rays.view, px[:, 1], px[:, 0]]
    assert len(rays) == int((depth > 0).sum()) and bool((at > 0).all())
    # each ray passes by the return it holds, within the grid pixel's footprint (twice the image pixel's)
    p = rays.origins + (at * ray_depth_scale(rays, batch["cam2ego"], batch["bda"]))[:, None] * rays.directions
    nearest = torch.cdist(p, pts).min(1).values
    assert bool((nearest <= 0.06 * at).all()), (nearest / at).max()
    # a grid pixel takes the segment its centre falls in: on a 4 x 6 map of ids, a 2 x 3 grid reads rows 1, 3 and
    # columns 1, 3, 5
    ids = torch.arange(24).view(1, 1, 4, 6)
    assert torch.equal(segments_on_grid(ids, (2, 3)), ids[..., [1, 3], :][..., [1, 3, 5]])
    assert segments_on_grid(ids, (4, 6)) is ids
    assert apply_recipe(load_config("tiny"), "authors_swinb").train.render_scale == 0.25
    assert apply_recipe(load_config("tiny"), "authors_r50").train.render_scale == 1.0
    bad = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, render_scale=0.0))
    with pytest.raises(ValueError, match=r"render_scale must be in \(0, 1\], got 0.0"):
        OccupancyModule(bad, "baseline")


def test_ray_pixels_lidar_on_a_sample_without_lidar_names_it(world):
    cfg = _cfg()
    batch = _batch(world, cfg, train=False)
    batch.pop("lidarseg_points"), batch.pop("lidarseg_labels")
    batch["points"] = [torch.zeros(0, 5)]
    with pytest.raises(ValueError, match=f"sample {batch['token'][0]} has no LiDAR return at 1-45 m"):
        lidar_pixel_maps(batch, (1.0, 45.0))
    bad = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, ray_pixels="lidr"))
    with pytest.raises(ValueError, match="ray_pixels must be one of"):
        OccupancyModule(bad, "baseline")


def test_recipes_are_config_files_checked_like_presets(tmp_path, monkeypatch):
    assert recipe_names() == ["authors_r50", "authors_swinb", "paper"]
    cfg = apply_recipe(load_config("tiny"), "authors_swinb")
    t = cfg.train
    assert cfg.recipe == "authors_swinb" and t.rdc_variant == "authors" and t.rdc_temperature == 10.0
    assert (t.sampler, t.density, t.ray_pixels, t.num_rays, t.prob_kd_axis) == ("fixed", "softplus", "lidar", 0, "x")
    assert t.lr == load_config("tiny").train.lr  # a recipe leaves the preset's optimisation alone
    paper = apply_recipe(load_config("tiny"), "paper")
    assert paper.train == load_config("tiny").train  # the paper's text is the default
    with pytest.raises(ValueError, match=r"unknown recipe 'author'; known: \['authors_r50', 'authors_swinb', 'paper'\]"):
        apply_recipe(cfg, "author")
    # a preset that includes a recipe: the recipe's [train] first, the preset's own fields win
    preset = tmp_path / "p.toml"
    preset.write_text('recipe = "authors_r50"\n[train]\nlambda_kl = 3.0\n')
    p = load_config(preset)
    assert p.recipe == "authors_r50" and p.train.lambda_kl == 3.0 and p.train.rdc_variant == "authors"
    preset.write_text('recipe = "nope"\n')
    with pytest.raises(ValueError, match="unknown recipe 'nope'"):
        load_config(preset)
    # a recipe field [train] does not know is refused, naming it
    import radocc.models.config as config

    (tmp_path / "recipes").mkdir()
    (tmp_path / "recipes" / "mine.toml").write_text("[train]\nlambda_rdcc = 1.0\n")
    monkeypatch.setattr(config, "RECIPES_DIR", tmp_path / "recipes")
    with pytest.raises(ValueError, match=r"unknown field\(s\) \['lambda_rdcc'\]"):
        load_recipe("mine")


def test_radocc_train_refuses_an_unknown_recipe_before_training(world, tmp_path):
    from radocc.cli import main

    assert main(["train", "--config", "tiny", "--recipe", "authors_r5", "--data", str(world / "index.json"),
                 "--stage", "baseline", "--out", str(tmp_path / "x")]) == 2  # refused before anything trains
    assert not (tmp_path / "x").exists()


@pytest.mark.slow
def test_each_recipe_trains_two_steps_and_records_itself(world, tmp_path):
    index = str(world / "index.json")
    base = _cfg()
    t_ckpt = train(dataclasses.replace(base, train=dataclasses.replace(base.train, max_steps=1)), index, "teacher",
                   tmp_path / "t", progress=False)
    expect = {"paper": {"loss_rdc", "loss_sad", "loss_kl"}, "authors_r50": {"loss_rdc", "loss_kl"},
              "authors_swinb": {"loss_rdc", "loss_kl", "loss_prob_kd"}}
    for name, terms in expect.items():
        cfg = apply_recipe(base, name)
        cfg = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, max_steps=2, ema_decay=0.5
                                                                 if cfg.train.ema_decay else 0.0))
        last = train(cfg, index, "distill", tmp_path / name, teacher_ckpt=str(t_ckpt), progress=False)
        ckpt_cfg, stage, _ = load_checkpoint(last)
        assert ckpt_cfg.recipe == name and stage == "distill"
        rows = _rows(tmp_path / name)
        logged = {k[len("train/"):] for r in rows for k, v in r.items() if k.startswith("train/loss_") and v}
        assert terms <= logged, (name, logged)
        assert ("loss_sad" in logged) == (name == "paper")
        vals = [float(v) for r in rows for k, v in r.items() if k == "train/loss" and v]
        assert vals and all(math.isfinite(v) for v in vals)


@pytest.mark.slow
def test_ema_checkpoints_hold_the_moving_average_of_the_weights(world, tmp_path):
    import lightning as L

    class Record(L.Callback):
        seen = []

        def on_train_batch_end(self, trainer, module, *args):
            self.seen.append({k: v.detach().clone() for k, v in module.state_dict().items()})

    cfg = _cfg()
    cfg = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, max_steps=4, ema_decay=0.5))
    last = train(cfg, str(world / "index.json"), "baseline", tmp_path / "ema", progress=False, callbacks=[Record()])
    avg = None
    for w in Record.seen:  # torch.optim.swa_utils' EMA: the first update copies, then decay * avg + (1 - decay) * w
        avg = dict(w) if avg is None else {k: (0.5 * avg[k] + 0.5 * w[k]) if w[k].is_floating_point() else w[k]
                                           for k in w}
    ckpt = torch.load(last, weights_only=True)
    assert len(Record.seen) == 4 and "current_model_state" in ckpt
    key = next(k for k in ckpt["state_dict"] if k.startswith("model.") and k.endswith("weight"))
    torch.testing.assert_close(ckpt["state_dict"][key], avg[key], rtol=1e-5, atol=1e-6)
    assert not torch.allclose(ckpt["state_dict"][key], Record.seen[-1][key])  # not the raw weights
    _, _, state = load_checkpoint(last)  # what evaluation loads: the average
    torch.testing.assert_close(state[key[len("model."):]], avg[key], rtol=1e-5, atol=1e-6)


def test_the_students_render_supervision_needs_no_teacher(world):
    cfg = _cfg()
    cfg = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, lambda_render_depth=0.5, lambda_render_sem=0.5,
                                                             ray_pixels="lidar", num_rays=256))
    batch = _batch(world, cfg)
    torch.manual_seed(0)
    m = OccupancyModule(cfg, "baseline")
    losses = rendered_distillation(cfg)  # the module's own: no teacher terms on a baseline
    assert m.distill is not None and not m.distill.needs_teacher and losses.needs_teacher
    from radocc.engine.module import rendered_losses

    out = rendered_losses(m.distill, cfg, batch, None, m(batch)["logits"], torch.Generator().manual_seed(0))
    assert set(out) == {"loss_render_depth", "loss_render_sem"}
    assert all(torch.isfinite(v) and v > 0 for v in out.values())
    loss = m.training_step(batch, 0)
    assert torch.isfinite(loss)
