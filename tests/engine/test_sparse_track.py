"""The paper's sparse track on the tiny world: a teacher on single-sweep point labels, the TPV student
(voxel CE + point Lovasz), RadOcc on it; two steps each, then lidarseg evaluation."""
import csv
import dataclasses

import pytest
import torch

from radocc.engine.module import OccupancyModule
from radocc.engine.run import evaluate, load_checkpoint, train
from radocc.models import TPVStudent, load_config
from radocc.models.config import TPVConfig
from radocc.ops.lovasz import lovasz_softmax


def _cfg(**train_kw):
    cfg = load_config("tiny")
    s = dataclasses.replace(cfg.student, image_size=(32, 88), neck_channels=16, context_channels=8, decoder_channels=8,
                            decoder_blocks=2, kind="tpv")
    tp = TPVConfig(channels=16, heads=2, layers=1, downsample=4, pillar_points=2, points=4, hybrid_points=2,
                   ffn_channels=16, hidden_channels=16)
    te = dataclasses.replace(cfg.teacher, lidar_channels=8, fusion_channels=8)
    tr = dataclasses.replace(cfg.train, workers=0, num_rays=256, warmup_iters=1, lr=2e-3, max_steps=2,
                             supervision="sparse", lambda_lovasz=1.0, **train_kw)
    return dataclasses.replace(cfg, student=s, teacher=te, train=tr, tpv=tp)


def test_point_lovasz_is_added_to_the_voxel_cross_entropy(tiny_world):
    from radocc.data.dataset import OccDataset, collate
    from radocc.engine.run import data_config

    cfg = _cfg()
    batch = collate([OccDataset(str(tiny_world / "index.json"), "train", data_config(cfg, "baseline", False))[0]])
    torch.manual_seed(0)
    m = OccupancyModule(cfg, "baseline").eval()
    assert isinstance(m.model, TPVStudent)
    m0 = OccupancyModule(dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, lambda_lovasz=0.0)), "baseline").eval()
    m0.load_state_dict(m.state_dict())
    with torch.no_grad():
        out = m(batch)
        inside = out["point_inside"][0]
        labels = batch["lidarseg_labels"][0][inside]
        ref = lovasz_softmax(out["point_logits"][0][inside][:, 1:17].softmax(1), labels - 1, ignore=-1)
        total, ce_only = m.training_step(batch, 0), m0.training_step(batch, 0)
    assert (labels > 0).sum() > 100 and 0 < float(ref) < 1
    assert float(total - ce_only) == pytest.approx(float(ref), rel=1e-5)


def test_sparse_track_teacher_tpv_baseline_and_radocc_train_and_evaluate(tiny_world, tmp_path):
    index = str(tiny_world / "index.json")
    cfg = _cfg()
    t_ckpt = train(cfg, index, "teacher", tmp_path / "teacher", progress=False)  # voxel CE on the points; no Lovasz
    b_ckpt = train(cfg, index, "baseline", tmp_path / "tpv", progress=False)
    d_ckpt = train(cfg, index, "distill", tmp_path / "tpv_radocc", teacher_ckpt=str(t_ckpt), progress=False)
    rows = list(csv.DictReader(open(next((tmp_path / "tpv_radocc").rglob("metrics.csv")))))
    for term in ("train/loss_lovasz", "train/loss_rdc", "train/loss_kl"):
        assert any(r.get(term) for r in rows), term
    ckpt_cfg, stage, _ = load_checkpoint(d_ckpt)
    assert ckpt_cfg.student.kind == "tpv" and stage == "distill"
    for ck in (b_ckpt, d_ckpt):
        r = evaluate(ck, index, "val", progress=False)
        assert 0.0 <= r["lidarseg_miou"] <= 100.0 and 0.0 <= r["miou"] <= 100.0


def test_sparse_track_refuses_samples_without_lidarseg_and_depth_supervision(tiny_world, tmp_path):
    import json

    idx = json.loads((tiny_world / "index.json").read_text())
    idx["splits"]["train"][0] = dict(idx["splits"]["train"][0], lidarseg=None)
    tok = idx["splits"]["train"][0]["token"]
    with pytest.raises(ValueError, match=f"(?s)training samples are bad.*{tok}: no lidarseg labels"):
        train(_cfg(), idx, "baseline", tmp_path / "x", progress=False)
    assert not (tmp_path / "x" / "last.ckpt").exists()
    with pytest.raises(ValueError, match="TPV student has none"):
        OccupancyModule(_cfg(lambda_depth=0.05), "baseline")
