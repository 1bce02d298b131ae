"""``radocc pretrain``: the student's image backbone + neck trained on 2D semantic segmentation (and
optionally z-depth, and the student's lift depth) of the training split's camera images, with Lightning;
resumable, and the checkpoint holds its resolved config."""
from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import lightning as L
import torch
import torch.nn.functional as F
from torch import Tensor
from torch.utils.data import DataLoader

from radocc.data.pretrain import IGNORE, ImageSegDataset, check_pretrain_labels
from radocc.models import ModelConfig
from radocc.models.pretrain import SegmentationNet, check_lift_pretrainable
from radocc.ops.depth import patch_depth_bins


def pretrain_loss(out: dict[str, Tensor], batch: dict[str, Tensor], depth_range: tuple[float, float],
                  depth_weight: float, lift_depth_weight: float = 0.0, depth_step: float | None = None
                  ) -> dict[str, Tensor]:
    """``loss_seg``: cross-entropy over the pixels inside the image (label != -1); with a depth head,
    ``loss_depth``: L1 between predicted and true log z-depth at the pixels whose surface lies within
    ``depth_range`` (the student's depth bins), times ``depth_weight``; with a lift depth head,
    ``loss_lift_depth``: the student's depth loss (:func:`radocc.engine.module.depth_loss`) of its depth
    distribution against :func:`radocc.ops.depth.patch_depth_bins` (bins of ``depth_step``), times ``lift_depth_weight``;
    ``loss``: their sum."""
    losses = {"loss_seg": F.cross_entropy(out["logits"], batch["classes"], ignore_index=IGNORE)}
    if "lift_depth" in out and lift_depth_weight > 0:
        from radocc.engine.module import depth_loss

        if depth_step is None:
            raise ValueError("a lift depth loss needs the depth bins' step ([student] depth_step)")
        probs = out["lift_depth"]
        bins = patch_depth_bins(batch["depth"], tuple(probs.shape[-2:]), *depth_range, depth_step)
        losses["loss_lift_depth"] = lift_depth_weight * depth_loss(probs[:, None], bins[:, None])
    if "log_depth" in out and depth_weight > 0:
        d = batch["depth"]
        m = (d >= depth_range[0]) & (d <= depth_range[1])
        target = torch.log(torch.where(m, d, 1.0))  # sky (inf) and out-of-range pixels never reach the loss
        l1 = torch.where(m, (out["log_depth"] - target).abs(), 0.0)
        losses["loss_depth"] = depth_weight * l1.sum() / m.sum().clamp(min=1)
    losses["loss"] = sum(losses.values())
    return losses


def cosine_factor(step: int, warmup: int, total: int) -> float:
    """Linear warm-up from 0.1 over ``warmup`` steps, then cosine from 1 to 0 at ``total``."""
    if step < warmup:
        return 0.1 + 0.9 * step / max(1, warmup)
    return 0.5 * (1 + math.cos(math.pi * min(1.0, (step - warmup) / max(1, total - warmup))))


class PretrainModule(L.LightningModule):
    """Trains :class:`SegmentationNet`; its checkpoint's ``hyper_parameters`` are ``{"config", "stage":
    "pretrain"}``, so :func:`radocc.models.pretrain.load_pretrained` can tell it from a training run's."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.save_hyperparameters({"config": dataclasses.asdict(cfg), "stage": "pretrain"})
        self.model = SegmentationNet(cfg, depth=cfg.pretrain.depth_weight > 0, lift_depth=cfg.pretrain.lift_depth_weight > 0)

    def training_step(self, batch: dict, batch_idx: int) -> Tensor:
        s, p = self.cfg.student, self.cfg.pretrain
        losses = pretrain_loss(self.model(batch["image"]), batch, (s.depth_min, s.depth_max), p.depth_weight,
                               p.lift_depth_weight, s.depth_step)
        if not torch.isfinite(losses["loss"]):
            raise FloatingPointError(f"non-finite pretraining loss at step {self.global_step}: "
                                     f"{ {k: float(v.detach()) for k, v in losses.items()} }")
        self.log_dict({f"pretrain/{k}": v for k, v in losses.items()}, prog_bar=True, batch_size=len(batch["image"]))
        return losses["loss"]

    def configure_optimizers(self):
        p = self.cfg.pretrain
        opt = torch.optim.AdamW(self.model.parameters(), lr=p.lr, weight_decay=p.weight_decay)
        sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda k: cosine_factor(k, p.warmup_iters, p.steps))
        return {"optimizer": opt, "lr_scheduler": {"scheduler": sched, "interval": "step"}}


def pretrain(cfg: ModelConfig, index: str | Path | dict, out: str | Path, resume: bool = False,
             progress: bool = True, max_steps: int | None = None, callbacks: list | None = None) -> Path:
    """Pretrain ``cfg``'s backbone + neck on the index's training images; returns ``out/last.ckpt``.

    ``resume=True`` continues from ``out/last.ckpt``: the image order and augmentations are functions
    of (seed, step) (:class:`radocc.engine.run.StepSampler`), so the weights equal an uninterrupted
    run's. Refused before anything is written if the world lacks the label maps."""
    from lightning.pytorch.callbacks import ModelCheckpoint
    from lightning.pytorch.loggers import CSVLogger

    from radocc.data.index import load_index
    from radocc.engine.run import StepSampler, _atomic_checkpoint_io

    p = cfg.pretrain
    if max_steps is not None:
        p = dataclasses.replace(p, steps=max_steps)
        cfg = dataclasses.replace(cfg, pretrain=p)
    if p.steps < 1 or p.batch_size < 1:
        raise ValueError(f"[pretrain] steps and batch_size must be >= 1, got {p.steps} and {p.batch_size}")
    if p.depth_weight < 0 or p.lift_depth_weight < 0:
        raise ValueError(f"[pretrain] depth_weight and lift_depth_weight must be >= 0, got {p.depth_weight} and "
                         f"{p.lift_depth_weight}")
    depth = p.depth_weight > 0 or p.lift_depth_weight > 0
    if p.lift_depth_weight > 0:
        check_lift_pretrainable(cfg.student)
    idx = load_index(index) if not isinstance(index, dict) else index
    check_pretrain_labels(idx, "train", depth=depth)
    out = Path(out)
    L.seed_everything(p.seed, workers=True)
    ds = ImageSegDataset(idx, "train", tuple(cfg.student.image_size), train=p.augment, seed=p.seed,
                         sky=cfg.student.num_classes - 1, depth=depth)
    module = PretrainModule(cfg)
    last = out / "last.ckpt"
    start = 0
    if resume and last.exists():
        start = int(torch.load(last, map_location="cpu", weights_only=True).get("global_step", 0))
    sampler = StepSampler(len(ds), p.seed, p.batch_size, p.steps, start)
    loader = DataLoader(ds, batch_size=p.batch_size, sampler=sampler, num_workers=0, drop_last=True)
    ckpt_cb = ModelCheckpoint(dirpath=out, filename="last", every_n_train_steps=max(1, min(p.checkpoint_every, p.steps)),
                              save_top_k=1, enable_version_counter=False)
    trainer = L.Trainer(max_steps=p.steps, accelerator="auto", devices=1, callbacks=[ckpt_cb, *(callbacks or [])],
                        logger=CSVLogger(out, name="logs"), enable_progress_bar=progress,
                        log_every_n_steps=max(1, min(10, p.steps // 2)), enable_model_summary=False,
                        num_sanity_val_steps=0, plugins=[_atomic_checkpoint_io()], max_epochs=-1,
                        use_distributed_sampler=False)
    trainer.fit(module, loader, ckpt_path=str(last) if resume and last.exists() else None)
    trainer.save_checkpoint(last, weights_only=False)
    return last


@torch.no_grad()
def evaluate_pretrain(ckpt: str | Path, index: str | Path | dict, split: str = "val", progress: bool = True) -> dict:
    """Pixel IoU per class (Occ3D classes 0-16 and sky) of a pretraining checkpoint over a split's
    camera images at the preset's input size (no augmentation); mIoU over the classes present. With a
    lift depth head also ``lift_depth_within_1m``: the share (%) of the feature pixels with a surface in
    range whose most likely bin lies within 1 m of :func:`radocc.ops.depth.patch_depth_bins`' (``lift_depth_pixels`` of them)."""
    from tqdm import tqdm

    from radocc.data.index import load_index
    from radocc.engine.run import _tuples_to_lists
    from radocc.models.config import _build
    from radocc.models.pretrain import pretrained_state

    config, state = pretrained_state(ckpt, parts=None)
    cfg = _build(ModelConfig, _tuples_to_lists(config), f"{ckpt}:config")
    net = SegmentationNet(cfg, depth=cfg.pretrain.depth_weight > 0, lift_depth=cfg.pretrain.lift_depth_weight > 0)
    net.load_state_dict(state)
    net.eval()
    idx = load_index(index) if not isinstance(index, dict) else index
    lift = net.view is not None
    ds = ImageSegDataset(idx, split, tuple(cfg.student.image_size), sky=cfg.student.num_classes - 1, depth=lift)
    n, s = cfg.student.num_classes, cfg.student
    conf = torch.zeros(n, n, dtype=torch.long)
    near = pixels = 0
    for i in tqdm(range(len(ds)), desc=f"pretrain eval {split}", disable=not progress):
        item = ds[i]
        out = net(item["image"][None])
        pred = out["logits"][0].argmax(0)
        m = item["classes"] >= 0
        conf += torch.bincount(item["classes"][m] * n + pred[m], minlength=n * n).view(n, n)
        if lift:
            bins = patch_depth_bins(item["depth"][None], tuple(out["lift_depth"].shape[-2:]), s.depth_min,
                                      s.depth_max, s.depth_step)
            has = bins >= 0
            off = (out["lift_depth"].argmax(1) - bins).abs()[has].double() * s.depth_step
            near, pixels = near + int((off <= 1.0).sum()), pixels + int(has.sum())
    tp = conf.diag().double()
    union = conf.sum(0).double() + conf.sum(1).double() - tp
    present = conf.sum(1) > 0
    iou = torch.where(union > 0, tp / union.clamp(min=1) * 100, torch.nan)
    res = {"split": split, "images": len(ds), "miou": float(iou[present].mean()), "iou": iou.tolist(),
           "pixel_acc": float(tp.sum() / conf.sum().clamp(min=1) * 100)}
    if lift:
        res.update(lift_depth_within_1m=100.0 * near / max(1, pixels), lift_depth_pixels=pixels)
    return res
