"""Training with Lightning and evaluation over a split (one process or torch.distributed)."""
from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path

import torch
from torch.utils.data import DataLoader

from radocc.data.dataset import DataConfig, OccDataset, collate
from radocc.engine.module import OccupancyModule, predict_at_points, predict_logits, select_mask
from radocc.metrics import LidarSegMetric, OccupancyMetric
from radocc.models import CameraStudent, FusionTeacher, ModelConfig
from radocc.models.config import _build

COLUMNS = ("others", "barrier", "bicycle", "bus", "car", "construction_vehicle", "motorcycle", "pedestrian", "traffic_cone",
           "trailer", "truck", "driveable_surface", "other_flat", "sidewalk", "terrain", "manmade", "vegetation")


def data_config(cfg: ModelConfig, stage: str, segments: bool) -> DataConfig:
    return DataConfig(grid=cfg.grid.build(), input_size=tuple(cfg.student.image_size), history=cfg.student.history,
                      lidar=True, segments=cfg.train.segments if segments else None)


def load_checkpoint(path: str | Path) -> tuple[ModelConfig, str, dict]:
    """Config, stage and model weights of a radocc checkpoint (loaded with weights_only=True)."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: checkpoint not found")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:
        raise ValueError(f"{path}: refused: not loadable with weights_only=True ({type(err).__name__}); "
                         f"radocc never unpickles arbitrary objects") from err
    hp = ckpt.get("hyper_parameters", {})
    if "config" not in hp or "stage" not in hp:
        raise ValueError(f"{path}: not a radocc checkpoint (no config/stage inside)")
    cfg = _build(ModelConfig, _tuples_to_lists(hp["config"]), f"{path}:config")
    state = {k[len("model."):]: v for k, v in ckpt["state_dict"].items() if k.startswith("model.")}
    return cfg, hp["stage"], state


def _tuples_to_lists(d):
    if isinstance(d, dict):
        return {k: _tuples_to_lists(v) for k, v in d.items()}
    if isinstance(d, tuple):
        return list(d)
    return d


def build_model(cfg: ModelConfig, stage: str, state: dict | None = None) -> torch.nn.Module:
    model = FusionTeacher(cfg) if stage == "teacher" else CameraStudent(cfg)
    if state is not None:
        missing, unexpected = model.load_state_dict(state, strict=False)
        if missing or unexpected:
            raise ValueError(f"checkpoint does not fit the {stage} model: missing {missing[:5]}, unexpected {unexpected[:5]}")
    return model.eval()


def train(cfg: ModelConfig, index: str, stage: str, out: str | Path, teacher_ckpt: str | None = None,
          max_steps: int | None = None, resume: bool = False, devices: int = 1, progress: bool = True) -> Path:
    """Train one stage; returns the path of the last checkpoint (config inside)."""
    import lightning as L
    from lightning.pytorch.callbacks import ModelCheckpoint
    from lightning.pytorch.loggers import CSVLogger, TensorBoardLogger

    out = Path(out)
    t = cfg.train
    if max_steps is not None:
        cfg = dataclasses.replace(cfg, train=dataclasses.replace(t, max_steps=max_steps))
        t = cfg.train
    L.seed_everything(t.seed, workers=True)
    teacher = None
    if stage == "distill":
        if teacher_ckpt is None:
            raise ValueError("stage 'distill' needs --teacher CKPT")
        tcfg, tstage, tstate = load_checkpoint(teacher_ckpt)
        if tstage != "teacher":
            raise ValueError(f"{teacher_ckpt}: is a {tstage!r} checkpoint, not a teacher")
        if tcfg.grid != cfg.grid or tcfg.student.num_classes != cfg.student.num_classes:
            raise ValueError(f"{teacher_ckpt}: teacher grid/classes {tcfg.grid}/{tcfg.student.num_classes} do not match "
                             f"the student's {cfg.grid}/{cfg.student.num_classes}")
        teacher = build_model(tcfg, "teacher", tstate)
    module = OccupancyModule(cfg, stage, teacher)
    ds = OccDataset(index, "train", data_config(cfg, stage, segments=stage == "distill" and t.lambda_sad > 0), train=True,
                    seed=t.seed)
    loader = DataLoader(ds, batch_size=t.batch_size, shuffle=True, num_workers=t.workers, collate_fn=collate,
                        persistent_workers=t.workers > 0, drop_last=True)
    ckpt_cb = ModelCheckpoint(dirpath=out, filename="last", save_last=False, every_n_train_steps=max(1, min(100, t.max_steps)),
                              save_top_k=1, enable_version_counter=False)
    trainer = L.Trainer(max_steps=t.max_steps, accelerator="auto", devices=devices,
                        strategy="ddp" if devices > 1 else "auto", gradient_clip_val=t.grad_clip, callbacks=[ckpt_cb],
                        logger=[CSVLogger(out, name="logs"), TensorBoardLogger(out, name="tb")], enable_progress_bar=progress,
                        log_every_n_steps=10, enable_model_summary=False, num_sanity_val_steps=0, deterministic=False)
    last = out / "last.ckpt"
    trainer.fit(module, loader, ckpt_path=str(last) if resume and last.exists() else None)
    trainer.save_checkpoint(last)
    return last


def evaluate(ckpt: str | Path, index: str, split: str = "val", eval_mask: str | None = None, rank: int = 0,
             world: int = 1, progress: bool = True) -> dict:
    """Occ3D mIoU (+ lidarseg mIoU) of a checkpoint over a split. With ``world > 1`` (torch.distributed
    initialised), each rank takes samples rank, rank + world, ... (none twice, none dropped) and the
    confusion matrices are all-reduced."""
    from tqdm import tqdm

    cfg, stage, state = load_checkpoint(ckpt)
    model = build_model(cfg, stage, state)
    mask_name = eval_mask or cfg.train.eval_mask
    ds = OccDataset(index, split, data_config(cfg, stage, segments=False), train=False)
    occ, seg = OccupancyMetric(), LidarSegMetric()
    grid = cfg.grid.build()
    for i in tqdm(range(rank, len(ds), world), desc=f"eval {split}", disable=not progress or rank != 0):
        batch = collate([ds[i]])
        logits = predict_logits(model, stage, batch)
        occ.update(logits.argmax(1), batch["semantics"], select_mask(batch, mask_name))
        if "lidarseg_points" in batch:
            seg.update(predict_at_points(logits[0], batch["lidarseg_points"][0], grid), batch["lidarseg_labels"][0])
    occ.all_reduce()
    seg.all_reduce()
    res = occ.compute()
    return {"stage": stage, "split": split, "metric": "Occ3D mIoU", "eval_mask": mask_name, "loss_mask": cfg.train.loss_mask,
            "miou": res["miou"], "iou": res["iou"], "voxels": res["voxels"], "lidarseg_miou": seg.compute()["miou"],
            "samples": len(ds)}


def results_table(rows: dict[str, dict]) -> str:
    """Markdown table in the paper's column order; header names the metric and the masks."""
    first = next(iter(rows.values()))
    head = (f"Occ3D mIoU (%) on {first['split']}, voxels in mask_{first['eval_mask']} (loss mask: mask_{first['loss_mask']})\n\n"
            "| Method | mIoU | " + " | ".join(COLUMNS) + " | lidarseg mIoU |\n|" + " --- |" * (len(COLUMNS) + 3) + "\n")
    lines = []
    for name, r in rows.items():
        vals = " | ".join("-" if r["iou"][c] != r["iou"][c] else f"{r['iou'][c]:.2f}" for c in COLUMNS)
        lines.append(f"| {name} | {r['miou']:.2f} | {vals} | {r['lidarseg_miou']:.2f} |")
    return head + "\n".join(lines) + "\n"


def _dist_worker(rank: int, world: int, port: int, args: tuple, out_path: str) -> None:
    import torch.distributed as dist

    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    dist.init_process_group("gloo", rank=rank, world_size=world)
    torch.set_num_threads(1)
    res = evaluate(*args, rank=rank, world=world, progress=False)
    if rank == 0:
        Path(out_path).write_text(json.dumps(res))
    dist.destroy_process_group()


def evaluate_distributed(ckpt: str, index: str, split: str = "val", world: int = 2, port: int = 29533) -> dict:
    """Run :func:`evaluate` in ``world`` CPU processes (gloo) and return rank 0's result."""
    import tempfile

    import torch.multiprocessing as mp

    with tempfile.TemporaryDirectory() as tmp:
        out = str(Path(tmp) / "res.json")
        mp.spawn(_dist_worker, args=(world, port, (ckpt, index, split), out), nprocs=world, join=True)
        return json.loads(Path(out).read_text())
