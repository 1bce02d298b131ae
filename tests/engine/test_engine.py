"""Two-stage training on the tiny synthetic world (nerfstudio-style: every method trains a few steps)
and evaluation, one process vs two (torch.distributed, gloo)."""
import dataclasses
import json
import math

import pytest
import torch

from radocc.engine.module import OccupancyModule, lr_factor
from radocc.engine.run import evaluate, evaluate_distributed, load_checkpoint, results_table, train
from radocc.models import load_config


def _cfg():
    cfg = load_config("tiny")
    s = dataclasses.replace(cfg.student, image_size=(32, 88), neck_channels=16, context_channels=8, decoder_channels=8,
                            decoder_blocks=2, backbone="resnet18")
    t = dataclasses.replace(cfg.teacher, lidar_channels=8, fusion_channels=8)
    tr = dataclasses.replace(cfg.train, workers=0, num_rays=512, warmup_iters=2, lr=2e-3, max_steps=8)
    return dataclasses.replace(cfg, student=s, teacher=t, train=tr)



@pytest.fixture(scope="module")
def world(tiny_world):
    return tiny_world

def _losses(run_dir):
    import csv

    rows = list(csv.DictReader(open(next(run_dir.rglob("metrics.csv")))))
    return [float(r["train/loss_occ"]) for r in rows if r.get("train/loss_occ")]


@pytest.mark.slow
def test_teacher_baseline_and_distilled_student_train_and_evaluate(world, tmp_path):
    cfg = _cfg()
    cfg = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, max_steps=8))
    index = str(world / "index.json")
    t_ckpt = train(cfg, index, "teacher", tmp_path / "teacher", progress=False)
    b_ckpt = train(cfg, index, "baseline", tmp_path / "baseline", progress=False)
    d_ckpt = train(cfg, index, "distill", tmp_path / "distill", teacher_ckpt=str(t_ckpt), progress=False)
    for run in ("teacher", "baseline", "distill"):
        ckpt_cfg, stage, state = load_checkpoint(tmp_path / run / "last.ckpt")
        assert ckpt_cfg == cfg and stage == run and state
    # the distilled student's checkpoint holds no teacher weights
    assert not any(k.startswith("frozen_teacher") for k in torch.load(d_ckpt, weights_only=True)["state_dict"])
    rows = {name: evaluate(p, index, "val", progress=False) for name, p in
            (("baseline", b_ckpt), ("RadOcc", d_ckpt), ("teacher", t_ckpt))}
    for r in rows.values():
        assert 0.0 <= r["miou"] <= 100.0 and r["eval_mask"] == "camera" and r["voxels"] > 0
    table = results_table(rows)
    assert "mask_camera" in table and "| RadOcc |" in table and table.count("\n") >= 5
    # radocc vis on the same checkpoints: every figure is a real PNG
    from PIL import Image

    from radocc.cli import main

    assert main(["vis", "--teacher", str(t_ckpt), "--baseline", str(b_ckpt), "--radocc", str(d_ckpt), "--data", index,
                 "--runs", str(tmp_path), "--out", str(tmp_path / "vis")]) == 0
    names = sorted(p.name for p in (tmp_path / "vis").glob("*.png"))
    assert names == ["fig_3d.png", "fig_bev.png", "fig_ray_distributions.png", "fig_renders.png", "fig_segments.png",
                     "fig_training.png"]
    for n in names:
        with Image.open(tmp_path / "vis" / n) as im:
            assert im.size[0] > 300 and im.size[1] > 150
    # radocc diagnose: the reference's KL to itself is 0; every statistic is in range
    from radocc.engine.diagnose import diagnose

    d = diagnose({"teacher": str(t_ckpt), "baseline": str(b_ckpt), "radocc": str(d_ckpt)}, index, "val", num_rays=256,
                 max_samples=2)
    assert d["teacher"]["kl_to_teacher"] == pytest.approx(0.0, abs=1e-6) and d["baseline"]["kl_to_teacher"] > 0
    for name in ("teacher", "baseline", "radocc"):
        r = d[name]
        assert 0 <= r["class_acc"] <= 100 and r["depth_err"] >= 0 and 0 <= r["escaped"] <= 1
        assert 0 <= r["entropy"] <= math.log(200)
    assert d["_rays"]["rays"] == 512
    # radocc diagnose --balance: CE against itself is 1 / 1; a doubled weight doubles the ratio
    from radocc.engine.diagnose import loss_balance

    one = loss_balance(str(d_ckpt), str(t_ckpt), index, max_samples=1)
    two = loss_balance(str(d_ckpt), str(t_ckpt), index, {"lambda_rdc": 200.0, "kl_reduction": "bin"}, max_samples=1)
    assert set(one) == {"loss_occ", "loss_rdc", "loss_sad", "loss_kl"}
    assert one["loss_occ"]["grad_ratio"] == pytest.approx(1.0) and one["loss_occ"]["cos_classes"] == pytest.approx(1.0)
    assert two["loss_kl"]["grad_ratio"] == pytest.approx(one["loss_kl"]["grad_ratio"] / 17, rel=1e-4)
    assert 0 < two["loss_rdc"]["grad_ratio"] < 2 * one["loss_rdc"]["grad_ratio"]
    pushed = loss_balance(str(d_ckpt), str(t_ckpt), index, max_samples=1, classes=("driveable_surface",))
    assert pushed["loss_occ"]["push_driveable_surface"] == pytest.approx(1.0)
    assert pushed["loss_kl"]["grad_ratio"] == pytest.approx(one["loss_kl"]["grad_ratio"])
    assert all(math.isfinite(r["push_driveable_surface"]) for r in pushed.values())
    # through the parameters: the CE against itself is still 1 / 1 / 1, and each term is linear in its weight
    p1 = loss_balance(str(d_ckpt), str(t_ckpt), index, max_samples=1, classes=("driveable_surface",), through="params")
    p2 = loss_balance(str(d_ckpt), str(t_ckpt), index, {"lambda_kl": 20.0}, max_samples=1, classes=("driveable_surface",),
                      through="params")
    assert p1["loss_occ"]["grad_ratio"] == pytest.approx(1.0) and p1["loss_occ"]["cos_classes"] == pytest.approx(1.0)
    assert p1["loss_occ"]["push_driveable_surface"] == pytest.approx(1.0)
    assert p2["loss_kl"]["grad_ratio"] == pytest.approx(2 * p1["loss_kl"]["grad_ratio"], rel=1e-4)
    assert p2["loss_kl"]["push_driveable_surface"] == pytest.approx(2 * p1["loss_kl"]["push_driveable_surface"], rel=1e-4)
    assert p2["loss_rdc"]["push_driveable_surface"] == pytest.approx(p1["loss_rdc"]["push_driveable_surface"], rel=1e-6)
    with pytest.raises(ValueError, match="through"):
        loss_balance(str(d_ckpt), str(t_ckpt), index, max_samples=1, through="weights")
    # the occupancy-logit KD (the authors' Swin-B recipe's third term) is measured too, linear in its weight
    k1 = loss_balance(str(d_ckpt), str(t_ckpt), index, {"lambda_prob_kd": 10.0, "prob_kd_axis": "x"}, max_samples=1)
    k2 = loss_balance(str(d_ckpt), str(t_ckpt), index, {"lambda_prob_kd": 20.0, "prob_kd_axis": "x"}, max_samples=1)
    assert set(k1) == {"loss_occ", "loss_rdc", "loss_sad", "loss_kl", "loss_prob_kd"}
    assert k2["loss_prob_kd"]["grad_ratio"] == pytest.approx(2 * k1["loss_prob_kd"]["grad_ratio"], rel=1e-6)
    assert k2["loss_prob_kd"]["loss"] == pytest.approx(2 * k1["loss_prob_kd"]["loss"], rel=1e-6)
    assert k1["loss_kl"]["grad_ratio"] == pytest.approx(one["loss_kl"]["grad_ratio"], rel=1e-6)
    # --set ray_balance=1, typed by the CLI's parser, reweights RDC and the KL ray by ray and leaves SAD
    from radocc.commands.diagnose import _train_overrides

    over = _train_overrides(["ray_balance=1", "kl_reduction=bin"])
    assert over == {"ray_balance": 1.0, "kl_reduction": "bin"} and isinstance(over["ray_balance"], float)
    with pytest.raises(ValueError, match="KEY a \\[train\\] field"):
        _train_overrides(["ray_balanse=1"])
    flat = loss_balance(str(d_ckpt), str(t_ckpt), index, {"kl_reduction": "bin"}, max_samples=1)
    rb = loss_balance(str(d_ckpt), str(t_ckpt), index, over, max_samples=1)
    assert rb["loss_sad"]["grad_ratio"] == pytest.approx(flat["loss_sad"]["grad_ratio"], rel=1e-6)
    assert rb["loss_rdc"]["loss"] != pytest.approx(flat["loss_rdc"]["loss"], rel=1e-3)
    assert rb["loss_kl"]["loss"] != pytest.approx(flat["loss_kl"]["loss"], rel=1e-3)
    # radocc diagnose --reach: shares of the class's voxels, both from the same voxels
    from radocc.engine.diagnose import class_reach

    r = class_reach({"teacher": str(t_ckpt), "baseline": str(b_ckpt)}, index, "val", ("driveable_surface", "car"), max_samples=2)
    for name in ("teacher", "baseline"):
        drv = r[name]["driveable_surface"]
        assert drv["voxels"] > 0 and 0 <= drv["right"] + drv["free"] <= 1 and 0 <= drv["p_gt"] <= 1
    assert r["teacher"]["driveable_surface"]["voxels"] == r["baseline"]["driveable_surface"]["voxels"]
    # --ranges: the same voxels split by distance from the ego car; ranges covering the grid add up to the whole
    rr = class_reach({"baseline": str(b_ckpt)}, index, "val", ("driveable_surface", "car"), max_samples=2,
                     ranges=(0, 10, 1000))
    for cls in ("driveable_surface", "car"):
        whole, parts = rr["baseline"][cls], rr["baseline"][cls]["by_range"]
        assert list(parts) == ["0-10", "10-1000"] and whole["voxels"] == r["baseline"][cls]["voxels"]
        assert sum(v["voxels"] for v in parts.values()) == whole["voxels"]
        for key in ("right", "free", "p_gt"):
            assert sum(v[key] * v["voxels"] for v in parts.values()) == pytest.approx(whole[key] * whole["voxels"])
        assert sum(v["predicted"] for v in parts.values()) == whole["predicted"]
        assert 0 <= whole["on_free"] <= 1 - whole["precision"] + 1e-9
        for v in [whole, *parts.values()]:  # IoU = TP / (GT + predicted - TP) over the band's voxels
            tp = v["right"] * v["voxels"]
            assert v["iou"] == pytest.approx(tp / max(1.0, v["voxels"] + v["predicted"] - tp))
            assert 0 <= v["iou"] <= min(v["right"], v["precision"]) + 1e-9
    assert 0 < parts["0-10"]["voxels"] or 0 < parts["10-1000"]["voxels"]
    with pytest.raises(ValueError, match="ranges must be at least two ascending"):
        class_reach({"baseline": str(b_ckpt)}, index, "val", ("car",), ranges=(10, 5))


def test_loader_processes_change_the_speed_not_the_weights(world, tmp_path):
    # which is why the tiny preset loads in the training process and `radocc ablate` ignores
    # train.workers when it compares a cached run's config
    from radocc.commands.ablate import same_config

    cfg = _cfg()
    cfg = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, max_steps=3))
    two = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, workers=2))
    index = str(world / "index.json")
    a = load_checkpoint(train(cfg, index, "baseline", tmp_path / "w0", progress=False))[2]
    b = load_checkpoint(train(two, index, "baseline", tmp_path / "w2", progress=False))[2]
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    assert same_config(json.dumps(dataclasses.asdict(two)), cfg)
    other = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, lr=1e-4))
    assert not same_config(json.dumps(dataclasses.asdict(two)), other)


def test_init_from_starts_a_run_from_a_trained_student(world, tmp_path):
    cfg = _cfg()
    cfg = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, max_steps=2))
    index = str(world / "index.json")
    first = train(cfg, index, "baseline", tmp_path / "a", progress=False)
    # lr 0: the weights after 2 more steps are exactly the initial checkpoint's (BN statistics aside)
    still = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, init_from=str(first), lr=0.0))
    second = train(still, index, "baseline", tmp_path / "b", progress=False)
    a, b = load_checkpoint(first)[2], load_checkpoint(second)[2]
    params = [k for k in a if not any(s in k for s in ("running_", "num_batches"))]
    assert params and all(torch.equal(a[k], b[k]) for k in params)
    fresh = train(dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, lr=0.0)), index, "baseline", tmp_path / "c",
                  progress=False)
    assert not all(torch.equal(a[k], load_checkpoint(fresh)[2][k]) for k in params)
    # a teacher checkpoint cannot start a student
    t_ckpt = train(dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, max_steps=1)), index, "teacher",
                   tmp_path / "t", progress=False)
    wrong = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, init_from=str(t_ckpt)))
    with pytest.raises(ValueError, match="init_from is a 'teacher' checkpoint"):
        train(wrong, index, "baseline", tmp_path / "d", progress=False)


def test_distill_start_leaves_the_first_steps_to_the_baseline(world, tmp_path):
    from lightning.pytorch.callbacks import Callback

    class Grab(Callback):
        state = None

        def on_train_batch_end(self, trainer, pl_module, *args):
            if trainer.global_step == 2:
                self.state = {k: v.detach().clone() for k, v in pl_module.model.state_dict().items()}

    cfg = _cfg()
    cfg = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, max_steps=4, distill_start=0.5))
    index = str(world / "index.json")
    t_ckpt = train(dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, max_steps=1)), index, "teacher",
                   tmp_path / "t", progress=False)
    gb, gd = Grab(), Grab()
    train(cfg, index, "baseline", tmp_path / "b", progress=False, callbacks=[gb])
    train(cfg, index, "distill", tmp_path / "d", teacher_ckpt=str(t_ckpt), progress=False, callbacks=[gd])
    # the first half is the baseline's own run, bit for bit (the teacher's construction draws no numbers)
    assert gb.state and all(torch.equal(gb.state[k], gd.state[k]) for k in gb.state)
    import csv

    rows = list(csv.DictReader(open(next((tmp_path / "d").rglob("metrics.csv")))))
    logged = [int(r["step"]) for r in rows if r.get("train/loss_rdc")]
    assert logged and min(logged) >= 2
    with pytest.raises(ValueError, match="distill_start must be in"):
        OccupancyModule(dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, distill_start=1.0)), "distill",
                        load_and_build_teacher(t_ckpt))


def test_oracle_teacher_logits_are_the_labels():
    from radocc.engine.module import oracle_logits
    from radocc.ops import density_from_logits

    labels = torch.arange(32).remainder(18).view(1, 4, 4, 2)  # every class, free (17) included, whatever the RNG
    z = oracle_logits(labels, 18)
    assert torch.equal(z.argmax(1), labels) and set(z.unique().tolist()) == {-10.0, 10.0}
    # as a density: a labelled voxel is opaque within one 0.4 m voxel, a free one transparent
    alpha = 1 - torch.exp(-density_from_logits(z, "prob", -1, 0.4) * 0.4)
    assert alpha[labels != 17].min() > 0.999999 and alpha[labels == 17].max() < 1e-6


def test_oracle_teacher_trains(world, tmp_path):
    import csv

    cfg = _cfg()
    cfg = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, max_steps=2, teacher_source="labels"))
    index = str(world / "index.json")
    t_ckpt = train(dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, max_steps=1)), index, "teacher",
                   tmp_path / "t", progress=False)
    train(cfg, index, "distill", tmp_path / "d", teacher_ckpt=str(t_ckpt), progress=False)
    rows = list(csv.DictReader(open(next((tmp_path / "d").rglob("metrics.csv")))))
    rdc = [float(r["train/loss_rdc"]) for r in rows if r.get("train/loss_rdc")]
    assert rdc and all(math.isfinite(v) and v > 0 for v in rdc)


def test_bad_teacher_source_is_refused():
    cfg = _cfg()
    bad = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, teacher_source="gt"))
    from radocc.models import FusionTeacher

    with pytest.raises(ValueError, match="teacher_source must be"):
        OccupancyModule(bad, "distill", FusionTeacher(cfg))


def load_and_build_teacher(path):
    from radocc.engine.run import build_model

    tcfg, _, state = load_checkpoint(path)
    return build_model(tcfg, "teacher", state)


def test_loss_falls_when_each_stage_fits_one_batch(world):
    from radocc.data.dataset import OccDataset, collate
    from radocc.engine.run import data_config

    cfg = _cfg()
    ds = OccDataset(str(world / "index.json"), "train", data_config(cfg, "distill", segments=True), train=False)
    batch = collate([ds[0]])
    teacher_module = OccupancyModule(cfg, "teacher")
    for stage in ("teacher", "baseline", "distill"):
        torch.manual_seed(0)
        m = OccupancyModule(cfg, stage, teacher=teacher_module.model if stage == "distill" else None)
        opt = torch.optim.AdamW([p for p in m.model.parameters() if p.requires_grad], lr=2e-3)
        first = last = None
        for step in range(6):
            loss = m.training_step(batch, step)
            opt.zero_grad()
            loss.backward()
            opt.step()
            first = loss.item() if first is None else first
            last = loss.item()
        assert last < first, (stage, first, last)
        if stage == "distill":
            assert all(p.grad is None for p in teacher_module.model.parameters())
            assert not teacher_module.model.training


def test_two_process_evaluation_equals_one_process(world, tmp_path):
    cfg = _cfg()
    index = str(world / "index.json")
    ckpt = train(dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, max_steps=2)), index, "teacher",
                 tmp_path / "t", progress=False)
    one = evaluate(str(ckpt), index, "train", progress=False)
    two = evaluate_distributed(str(ckpt), index, "train", world=2)
    import math

    same = lambda a, b: a == b or (math.isnan(a) and math.isnan(b))  # noqa: E731
    assert two["voxels"] == one["voxels"] and same(two["miou"], one["miou"])
    assert two["iou"].keys() == one["iou"].keys() and all(same(two["iou"][k], one["iou"][k]) for k in one["iou"])
    assert two["lidarseg_miou"] == one["lidarseg_miou"]
    # the per-class lidarseg IoU beside its mean (the sparse track's Table 2 columns)
    assert one["lidarseg_iou"].keys() == two["lidarseg_iou"].keys() and len(one["lidarseg_iou"]) == 16
    vals = [v for v in one["lidarseg_iou"].values() if not math.isnan(v)]
    assert vals and one["lidarseg_miou"] == pytest.approx(sum(vals) / len(vals))


def test_learning_rate_recipe():
    t = _cfg().train
    t = dataclasses.replace(t, warmup_iters=200, warmup_ratio=0.001, max_steps=1000, step_at=0.8)
    assert lr_factor(0, t) == pytest.approx(0.001) and lr_factor(100, t) == pytest.approx(0.5005)
    assert lr_factor(500, t) == 1.0 and lr_factor(900, t) == pytest.approx(0.1)
    c = dataclasses.replace(t, schedule="cyclic")
    assert lr_factor(400, c) == pytest.approx(10.0) and lr_factor(1000, c) == pytest.approx(0.0)


def test_backbone_lr_mult_puts_the_image_layers_in_their_own_group():
    from radocc.engine.module import param_groups
    from radocc.models import CameraStudent, FusionTeacher

    cfg = _cfg()
    st = CameraStudent(cfg)
    one = param_groups(st, 1e-3)
    assert len(one) == 1 and all(a is b for a, b in zip(one[0]["params"], st.parameters()))  # the model's order
    rest, image = param_groups(st, 1e-3, 0.1)
    assert image["lr"] == pytest.approx(1e-4) and "lr" not in rest
    image_ids = {id(p) for n, p in st.named_parameters() if n.startswith(("backbone.", "neck."))}
    assert {id(p) for p in image["params"]} == image_ids
    assert len(rest["params"]) + len(image["params"]) == len(list(st.parameters()))
    te = FusionTeacher(cfg)
    _, timage = param_groups(te, 1e-3, 0.1)
    assert {id(p) for p in timage["params"]} == {id(p) for n, p in te.named_parameters()
                                                 if n.startswith(("camera.backbone.", "camera.neck."))}
    opt = torch.optim.AdamW(param_groups(st, 1e-3, 0.1), lr=1e-3)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: 0.5)
    assert [g["lr"] for g in opt.param_groups] == pytest.approx([5e-4, 5e-5])  # the schedule scales both
    del sched
    with pytest.raises(ValueError, match="backbone_lr_mult must be > 0"):
        param_groups(st, 1e-3, 0.0)


class NeedsUnpickling:
    """Any non-tensor class: loading it would run arbitrary unpickling code."""


def test_checkpoints_that_need_unpickling_are_refused(tmp_path):
    bad = tmp_path / "evil.ckpt"
    torch.save({"obj": NeedsUnpickling()}, bad)
    with pytest.raises(ValueError, match="weights_only"):
        load_checkpoint(bad)
    with pytest.raises(FileNotFoundError):
        load_checkpoint(tmp_path / "none.ckpt")


def test_voxelised_lidarseg_takes_the_majority_class_and_ignores_label_0():
    from radocc.classes import FREE
    from radocc.engine.module import voxelise_lidarseg
    from radocc.ops import VoxelGrid

    grid = VoxelGrid((-2.0, -2.0, -1.0), (2.0, 2.0, 1.0), (1.0, 1.0, 1.0))
    pts = torch.tensor([[0.5, 0.5, 0.5], [0.6, 0.4, 0.2], [0.9, 0.9, 0.9],  # voxel (2, 2, 1): 4, 4, 11
                        [-1.5, -1.5, -0.5], [-1.4, -1.5, -0.5],               # voxel (0, 0, 0): 0 (ignored), 7
                        [-1.2, 1.5, 0.5],                                     # voxel (0, 3, 1): only label 0
                        [5.0, 0.0, 0.0]])                                     # outside the grid
    lab = torch.tensor([4, 4, 11, 0, 7, 0, 3])
    target, mask = voxelise_lidarseg(pts, lab, grid)
    assert mask.sum() == 2 and target[2, 2, 1] == 4 and target[0, 0, 0] == 7
    assert not mask[0, 3, 1] and target[0, 3, 1] == FREE


def test_sparse_supervision_is_cross_entropy_at_the_point_voxels(world):
    import torch.nn.functional as F

    from radocc.data.dataset import OccDataset, collate
    from radocc.engine.module import voxelise_lidarseg
    from radocc.engine.run import data_config

    cfg = _cfg()
    cfg = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, supervision="sparse"))
    batch = collate([OccDataset(str(world / "index.json"), "train", data_config(cfg, "baseline", False))[0]])
    torch.manual_seed(0)
    m = OccupancyModule(cfg, "baseline")
    loss = m.training_step(batch, 0)
    target, mask = voxelise_lidarseg(batch["lidarseg_points"][0], batch["lidarseg_labels"][0], cfg.grid.build())
    logits = m(batch)["logits"][0]
    ref = F.cross_entropy(logits[:, mask].T, target[mask])
    assert mask.sum() > 100 and loss.item() == pytest.approx(ref.item(), rel=1e-5)


def test_class_balance_weights_favour_rare_classes(world):
    from radocc.classes import FREE
    from radocc.engine.run import class_weights

    w = class_weights(str(world / "index.json"), _cfg())
    assert w.shape == (18,) and w.mean().item() == pytest.approx(1.0, abs=1e-6)
    assert w[FREE] == w.min()  # free is the commonest class inside mask_camera
    assert w.max() / w.min() > 1.5


def test_segment_affinity_matrix_is_the_cosine_similarity_of_segment_means():
    from radocc.vis.demo_figures import segment_affinity_matrix

    sem = torch.tensor([[1.0, 0, 0], [1.0, 0, 0], [0, 1.0, 0], [0, 0.5, 0.5], [9.0, 9.0, 9.0]])
    seg = torch.tensor([0, 0, 1, 1, -1])  # the last pixel has no segment
    ids, A = segment_affinity_matrix(sem, seg)
    assert ids.tolist() == [0, 1]
    assert A[0, 0] == pytest.approx(1.0) and A[0, 1] == pytest.approx(0.0)
    assert A[1, 1] == pytest.approx(1.0, abs=1e-6)
    sem2 = torch.tensor([[1.0, 1.0, 0], [1.0, 1.0, 0], [0, 1.0, 0], [0, 1.0, 0], [0.0, 0.0, 0.0]])
    _, B = segment_affinity_matrix(sem2, seg)
    assert B[0, 1] == pytest.approx(1 / 2**0.5, abs=1e-6)


def test_epochs_set_the_run_length():
    from radocc.engine.run import steps_for_epochs

    assert steps_for_epochs(28130, 24, 4, 8) == 24 * 879  # Occ3D train on 8 GPUs x 4: drop the partial batch
    assert steps_for_epochs(48, 2, 1, 1) == 96
    with pytest.raises(ValueError, match="do not fill one batch"):
        steps_for_epochs(3, 1, 4, 1)
    for preset in ("r50", "swinb"):
        assert load_config(preset).train.epochs == 24


def test_depth_supervision_adds_the_bevdet_depth_loss_on_lidar_targets(world):
    from radocc.data.dataset import OccDataset, collate
    from radocc.engine.module import depth_loss, depth_targets, occupancy_loss, select_mask
    from radocc.engine.run import data_config

    cfg = _cfg()
    cfg = dataclasses.replace(cfg, student=dataclasses.replace(cfg.student, lift_upsample=2),
                              train=dataclasses.replace(cfg.train, lambda_depth=0.05))
    batch = collate([OccDataset(str(world / "index.json"), "train", data_config(cfg, "baseline", False))[0]])
    torch.manual_seed(0)
    m = OccupancyModule(cfg, "baseline")
    loss = m.training_step(batch, 0)
    out = m(batch)
    assert out["depth"].shape[-2:] == (4, 12)  # 32 x 88 at stride 16, upsampled x2
    bins = depth_targets(batch, cfg.student, (4, 12))
    assert bins.shape == (1, 6, 4, 12) and 0.2 < float((bins >= 0).float().mean()) <= 1.0
    ref = occupancy_loss(out["logits"], batch["semantics"], select_mask(batch, "camera")) + 0.05 * depth_loss(out["depth"], bins)
    assert loss.item() == pytest.approx(ref.item(), rel=1e-5)


def test_depth_oracle_student_lifts_with_the_lidar_bins_in_training_and_evaluation(world):
    """A ``[student] depth_oracle`` student gets the keyframe LiDAR's bins at its lift's feature pixels
    from every engine path (the module's forward, ``predict_logits``), and they change its output."""
    from radocc.data.dataset import OccDataset, collate
    from radocc.engine.module import depth_targets, predict_logits, student_inputs
    from radocc.engine.run import data_config

    cfg = _cfg()
    cfg = dataclasses.replace(cfg, student=dataclasses.replace(cfg.student, depth_oracle=True),
                              train=dataclasses.replace(cfg.train, lambda_depth=0.05))
    batch = collate([OccDataset(str(world / "index.json"), "train", data_config(cfg, "baseline", False))[0]])
    torch.manual_seed(0)
    m = OccupancyModule(cfg, "baseline")
    inp = student_inputs(m.model, batch)
    assert torch.equal(inp["depth_bins"], depth_targets(batch, cfg.student, (2, 6)))  # 32 x 88 at stride 16
    assert 0.2 < float((inp["depth_bins"] >= 0).float().mean()) < 1.0
    assert torch.isfinite(m.training_step(batch, 0))
    m.eval()
    z = predict_logits(m.model, "baseline", batch)
    with torch.no_grad():
        assert torch.equal(z, m(batch)["logits"])
        no_oracle = m.model(**{**inp, "depth_bins": torch.full_like(inp["depth_bins"], -1)})["logits"]
    assert (z - no_oracle).abs().max() > 1e-4


def test_stereo_student_reads_the_previous_keyframe_in_training_and_evaluation(world):
    """A ``[student] stereo`` student's samples carry the previous keyframe (its images and its ego pose
    in the current frame, the world's car having moved) though it fuses no history volume; the engine
    passes them on in training and evaluation, and the matching uses them."""
    from radocc.data.dataset import OccDataset, collate
    from radocc.engine.module import predict_logits
    from radocc.engine.run import data_config

    cfg = _cfg()
    cfg = dataclasses.replace(cfg, student=dataclasses.replace(cfg.student, stereo=True))
    ds = OccDataset(str(world / "index.json"), "train", data_config(cfg, "baseline", False))
    batch = collate([ds[1]])  # the first frame of a scene is its own previous frame
    assert batch["history_images"].shape == (1, 1, 6, 3, 32, 88)
    assert float(batch["history_poses"][0, 0, :3, 3].norm()) > 0.5
    torch.manual_seed(0)
    m = OccupancyModule(cfg, "baseline")
    assert torch.isfinite(m.training_step(batch, 0))
    torch.nn.init.normal_(m.model.view.stereo_branch[-1].weight, std=0.1)
    m.eval()
    z = predict_logits(m.model, "baseline", batch)
    with torch.no_grad():
        assert torch.equal(z, m(batch)["logits"])
        moved = m(batch)["depth"]
        still = m({**batch, "history_poses": torch.eye(4).expand(1, 1, 4, 4).clone()})["depth"]
    assert (moved - still).abs().max() > 1e-3


def test_voxel_lovasz_is_one_minus_iou_on_hard_predictions_and_joins_the_lss_loss(world):
    from radocc.data.dataset import OccDataset, collate
    from radocc.engine.module import occupancy_loss, select_mask, voxel_lovasz
    from radocc.engine.run import data_config
    from radocc.ops.lovasz import lovasz_softmax

    # hard predictions on 2 x 2 x 1 voxels, 3 classes; the masked-out voxel is wrong and must not count
    target = torch.tensor([0, 1, 1, 2]).view(1, 2, 2, 1)
    pred = torch.tensor([0, 1, 2, 0]).view(1, 2, 2, 1)
    logits = 100.0 * torch.nn.functional.one_hot(pred, 3).permute(0, 4, 1, 2, 3).double()
    mask = torch.tensor([True, True, True, False]).view(1, 2, 2, 1)
    # in the mask: class 0 IoU 1, class 1 IoU 1/2, class 2 absent from the labels (not averaged)
    assert voxel_lovasz(logits, target, mask).item() == pytest.approx(((1 - 1) + (1 - 0.5)) / 2)
    assert voxel_lovasz(logits, target).item() == pytest.approx(((1 - 0.5) + (1 - 0.5) + (1 - 0.0)) / 3)

    cfg = _cfg()
    cfg = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, lambda_lovasz=0.5))
    batch = collate([OccDataset(str(world / "index.json"), "train", data_config(cfg, "baseline", False))[0]])
    torch.manual_seed(0)
    m = OccupancyModule(cfg, "baseline")
    loss = m.training_step(batch, 0)
    out = m(batch)
    mask = select_mask(batch, "camera")
    sel = mask.bool()
    ref_lov = lovasz_softmax(out["logits"].softmax(1).movedim(1, -1)[sel], batch["semantics"][sel])
    ref = occupancy_loss(out["logits"], batch["semantics"], mask) + 0.5 * ref_lov
    assert loss.item() == pytest.approx(ref.item(), rel=1e-5)


def test_depth_quality_by_hand():
    from radocc.engine.diagnose import depth_quality

    depths = torch.arange(1.0, 5.0, 0.5)  # 8 bins, centres 1.25 ... 4.75
    bins = torch.tensor([0, 3, 7, -1])
    sharp = torch.nn.functional.one_hot(bins.clamp(min=0), 8).double()
    q = depth_quality(sharp, bins, depths, 0.5)
    assert q["pixels"] == 3 and q["p_true"] == pytest.approx(1.0) and q["within_1m"] == 1.0
    assert q["abs_rel"] == pytest.approx(0.0) and q["bce"] == pytest.approx(0.0, abs=1e-9)
    flat = torch.full((4, 8), 1 / 8, dtype=torch.float64)
    q = depth_quality(flat, bins, depths, 0.5)
    assert q["bce"] == pytest.approx(math.log(8) + 7 * math.log(8 / 7))  # the uniform guess's depth loss
    assert q["p_true"] == pytest.approx(1 / 8)
    # argmax = bin 0 (first of ties): off by 0, 1.5 and 3.5 m; E[d] = 3 m against 1.25, 2.75, 4.75
    assert q["within_1m"] == pytest.approx(1 / 3) and q["within_2m"] == pytest.approx(2 / 3)
    assert q["abs_rel"] == pytest.approx((1.75 / 1.25 + 0.25 / 2.75 + 1.75 / 4.75) / 3)
    assert depth_quality(flat, torch.full((4,), -1), depths, 0.5)["pixels"] == 0
    # by class: lidarseg 4 = car (sharp right), 15 = manmade (uniform), 0 = no class, 16 has only a no-target pixel
    from radocc.engine.diagnose import depth_quality_by_class

    probs = torch.cat([sharp[:2], flat[:2]])
    per = depth_quality_by_class(probs, torch.tensor([0, 3, 7, -1]), torch.tensor([4, 4, 15, 16]), depths, 0.5)
    assert set(per) == {"car", "manmade"}
    assert per["car"]["pixels"] == 2 and per["car"]["within_1m"] == 1.0
    assert per["manmade"]["pixels"] == 1 and per["manmade"]["p_true"] == pytest.approx(1 / 8)


def test_reach_counts_by_hand():
    from radocc.engine.diagnose import reach_counts

    logits = torch.zeros(3, 2, 2, 1)  # classes 0, 1 and free (2)
    logits[2] = 1.0  # free wins everywhere ...
    logits[0, 0, 0, 0] = 3.0  # ... except at (0, 0), class 0
    sem = torch.tensor([[0, 0], [0, 1]]).view(2, 2, 1)
    mask = torch.tensor([[True, True], [False, True]]).view(2, 2, 1)
    c = reach_counts(logits, sem, mask, [0, 1])
    p_right = math.exp(3) / (math.exp(3) + 1 + math.e)
    p_free = 1 / (2 + math.e)  # softmax(0, 0, 1)[0]
    torch.testing.assert_close(c[:4, 0], torch.tensor([2.0, 1.0, 1.0, p_right + p_free], dtype=torch.float64))
    torch.testing.assert_close(c[:4, 1], torch.tensor([1.0, 0.0, 1.0, p_free], dtype=torch.float64))
    torch.testing.assert_close(c[4:], torch.tensor([[1.0, 0.0], [0.0, 0.0]], dtype=torch.float64))  # (0, 0) said 0, rightly
    # the precision side: voxels predicted as a class that are another class or free in the labels
    sem = torch.tensor([[0, 2], [2, 1]]).view(2, 2, 1)  # 2 = free
    logits[1, 0, 1, 0] = logits[1, 1, 0, 0] = logits[1, 1, 1, 0] = 3.0  # class 1 said at (0, 1), (1, 0), (1, 1)
    mask = torch.ones(2, 2, 1, dtype=torch.bool)
    c = reach_counts(logits, sem, mask, [0, 1])
    torch.testing.assert_close(c[4:, 1], torch.tensor([3.0, 2.0], dtype=torch.float64))  # 3 said, 2 of them free
    assert c[1, 1] == 1.0  # precision 1 / 3


def test_class_push_by_hand():
    from radocc.engine.diagnose import class_push

    torch.manual_seed(0)
    logits = torch.randn(3, 2, 2, 1, dtype=torch.float64, requires_grad=True)  # classes 0, 1 and free (2)
    sem = torch.tensor([[0, 0], [1, 2]]).view(2, 2, 1)
    mask = torch.tensor([[True, False], [True, True]]).view(2, 2, 1)
    # the gradient of -sum log p_y over the masked voxels: each voxel gains |e_y - p|^2
    nll = -(logits.log_softmax(0).gather(0, sem[None]) * mask[None]).sum()
    (g,) = torch.autograd.grad(nll, logits)
    p = logits.detach().softmax(0)
    gain = ((torch.nn.functional.one_hot(sem, 3).permute(3, 0, 1, 2) - p) ** 2).sum(0)
    c = class_push(g, logits.detach(), sem, mask, [0, 1])
    torch.testing.assert_close(c, torch.tensor([[1.0, 1.0], [float(gain[0, 0, 0]), float(gain[1, 0, 0])]], dtype=torch.float64))
    # descending a loss that favours free lowers log p(label) on labelled voxels: a negative push
    (g_free,) = torch.autograd.grad(-logits.log_softmax(0)[2].sum(), logits)
    assert (class_push(g_free, logits.detach(), sem, mask, [0, 1])[1] < 0).all()
    # a gradient on other voxels only pushes nothing; an absent class has no voxels
    assert class_push(g * (sem != 0), logits.detach(), sem, mask, [0, 1])[1, 0] == 0
    assert class_push(g, logits.detach(), sem, mask, [5]).tolist() == [[0.0], [0.0]]


def test_lift_upsample_reaches_more_voxels(world):
    from radocc.engine.diagnose import lift_reach

    cfg = _cfg()
    r = lift_reach(cfg, str(world / "index.json"), "train", (1, 4), max_samples=2)
    assert set(r) == {1, 4}
    assert all(0 <= v <= 1 for v in r[1].values()) and r[4]["driveable_surface"] > r[1]["driveable_surface"]


def test_fused_adamw_clips_as_lightning_does_and_steps_like_the_default(world, tmp_path):
    """[train] fused_optimizer: Lightning's bf16 plugin refuses to clip for a fused optimizer, so the module clips
    itself, to the norm Lightning's clip gives; a step equals the default AdamW's up to rounding; bf16 trains."""
    cfg = _cfg()
    index = str(world / "index.json")

    def run(name, steps, **kw):
        c = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, max_steps=steps, **kw))
        return load_checkpoint(train(c, index, "baseline", tmp_path / name, progress=False))[2]

    default, fused = run("default", 1), run("fused", 1, fused_optimizer=True)
    floats = [k for k in default if default[k].is_floating_point()]
    assert max(float((default[k] - fused[k]).abs().max()) for k in floats) < 1e-6
    bf16 = run("bf16", 2, fused_optimizer=True, precision="bf16-mixed", grad_clip=0.05)
    import lightning as L

    L.seed_everything(cfg.train.seed)  # as train() does before it builds the module: the run's initial weights
    start = OccupancyModule(cfg, "baseline").model.state_dict()
    assert all(torch.isfinite(bf16[k]).all() for k in floats)
    assert max(float((bf16[k] - start[k]).abs().max()) for k in floats if not k.startswith("backbone")) > 1e-4

    m = OccupancyModule(dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, precision="bf16-mixed",
                                                                           fused_optimizer=True)), "baseline")
    opt = m.configure_optimizers()["optimizer"]
    params = [p for g in opt.param_groups for p in g["params"]]
    for i, p in enumerate(params):
        p.grad = torch.full_like(p, 0.01 * (i % 3 + 1))
    m.configure_gradient_clipping(opt, 0.5, "norm")
    # the norm of 11 M float32 gradients is itself good to ~1e-4 (torch's clip computes it so too)
    assert float(torch.linalg.vector_norm(torch.stack([p.grad.double().norm() for p in params]))) == pytest.approx(0.5, rel=1e-3)
