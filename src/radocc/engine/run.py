"""Training with Lightning and evaluation over a split (one process or torch.distributed)."""
from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path

import torch
from torch.utils.data import DataLoader

from radocc.data.augment import AugConfig
from radocc.data.dataset import DataConfig, OccDataset, collate
from radocc.engine.module import OccupancyModule, predict_at_points, predict_logits, select_mask
from radocc.metrics import LidarSegMetric, OccupancyMetric
from radocc.models import FusionTeacher, ModelConfig, build_student
from radocc.models.config import _build

COLUMNS = ("others", "barrier", "bicycle", "bus", "car", "construction_vehicle", "motorcycle", "pedestrian", "traffic_cone",
           "trailer", "truck", "driveable_surface", "other_flat", "sidewalk", "terrain", "manmade", "vegetation")


def data_config(cfg: ModelConfig, stage: str, segments: bool) -> DataConfig:
    aug = AugConfig(scale=tuple(cfg.train.image_scale), rotate_deg=tuple(cfg.train.image_rotate_deg))
    return DataConfig(grid=cfg.grid.build(), input_size=tuple(cfg.student.image_size), history=cfg.student.history_frames,
                      lidar=True, segments=cfg.train.segments if segments else None, aug=aug)


def load_checkpoint(path: str | Path) -> tuple[ModelConfig, str, dict]:
    """Config, stage and model weights of a radocc checkpoint (loaded with weights_only=True)."""
    from radocc.models.layers import load_checkpoint_file

    return checkpoint_contents(load_checkpoint_file(path), path)


def is_radocc_checkpoint(ckpt) -> bool:
    """Whether a loaded checkpoint file is a radocc one (its config and stage inside)."""
    hp = ckpt.get("hyper_parameters") if isinstance(ckpt, dict) else None
    return isinstance(hp, dict) and "config" in hp and "stage" in hp


def checkpoint_contents(ckpt: dict, path: str | Path) -> tuple[ModelConfig, str, dict]:
    """Config, stage and model weights of a loaded radocc checkpoint file (:func:`load_checkpoint`)."""
    if not is_radocc_checkpoint(ckpt):
        raise ValueError(f"{path}: not a radocc checkpoint (no config/stage inside)")
    hp = ckpt["hyper_parameters"]
    cfg = _build(ModelConfig, _tuples_to_lists(hp["config"]), f"{path}:config")
    state = {k[len("model."):]: v for k, v in ckpt["state_dict"].items() if k.startswith("model.")}
    return cfg, hp["stage"], state


def _tuples_to_lists(d):
    if isinstance(d, dict):
        return {k: _tuples_to_lists(v) for k, v in d.items()}
    if isinstance(d, tuple):
        return list(d)
    return d


def build_model(cfg: ModelConfig, stage: str, state: dict | None = None, where: str = "checkpoint") -> torch.nn.Module:
    """The model of ``stage`` for ``cfg``; ``state`` must fit it key for key and shape for shape
    (mismatches are listed, at most 8 of each kind)."""
    model = FusionTeacher(cfg) if stage == "teacher" else build_student(cfg)
    if state is not None:
        load_state(model, state, cfg, stage, where, state_cfg=cfg)
    return model.eval()


def load_state(model: torch.nn.Module, state: dict, cfg: ModelConfig, stage: str, where: str,
               state_cfg: ModelConfig | None = None) -> None:
    """Load ``state`` into ``model`` key for key and shape for shape, or raise listing the mismatches; a
    student's weights of the other kind (dense LSS / sparse TPV, the model's from its class) are refused
    first, the weights' kind read from ``state_cfg`` (the config ``state`` was trained with) or, for a
    plain state dict, from its keys (only the TPV student has ``queries.``)."""
    from radocc.models.layers import state_mismatches
    from radocc.models.tpv import TPVStudent

    own = state_cfg.student.kind if state_cfg is not None else (
        "tpv" if any(k.startswith("queries.") for k in state) else "lss")
    kinds = [own, "tpv" if isinstance(model, TPVStudent) else "lss"]
    if stage != "teacher" and kinds[0] != kinds[1]:
        name = {"tpv": "TPV (sparse-track)", "lss": "dense (LSS)"}
        raise ValueError(f"{where} holds a {name[kinds[0]]} student's weights; this {stage} model is a {name[kinds[1]]} "
                         f"student ([student] kind = \"{kinds[1]}\"): use a config with kind = \"{kinds[0]}\"")
    parts = state_mismatches(model.state_dict(), state)
    if parts:
        raise ValueError(f"{where} does not fit the {stage} model of its config ({cfg.student.num_classes} classes, "
                         f"{cfg.student.backbone}):\n  " + "\n  ".join(parts))
    model.load_state_dict(state)


def load_pretrained_parts(model: torch.nn.Module, cfg: ModelConfig, stage: str) -> None:
    """Start the student's backbone + neck from ``[student] pretrained``, or the teacher's camera
    branch from ``[teacher] pretrained`` (``radocc pretrain`` checkpoints); no-op when unset."""
    from radocc.models.pretrain import load_pretrained

    if stage == "teacher" and cfg.teacher.pretrained:
        if not cfg.teacher.use_camera:
            raise ValueError("[teacher] pretrained is set but the teacher has no camera branch (use_camera = false)")
        load_pretrained(model.camera, cfg.teacher.pretrained, "teacher's camera branch")
    elif stage != "teacher" and cfg.student.pretrained:
        load_pretrained(model, cfg.student.pretrained, "student")


def steps_for_epochs(samples: int, epochs: int, batch_size: int, world: int) -> int:
    """Optimizer steps of ``epochs`` passes over ``samples`` with ``batch_size`` per process (last
    partial batch dropped)."""
    per_epoch = samples // (batch_size * world)
    if per_epoch == 0:
        raise ValueError(f"{samples} training samples do not fill one batch of {batch_size} on {world} process(es)")
    return epochs * per_epoch


def check_samples(dataset, progress: bool = True) -> list[tuple[str, str]]:
    """Load every sample of ``dataset`` once; ``[(sample token, reason)]`` for those that fail (the
    reason names the file). Training runs this first so it never trains on a bad sample silently."""
    from tqdm import tqdm

    bad = []
    for i in tqdm(range(len(dataset)), desc="checking samples", leave=False, disable=not progress or len(dataset) < 50):
        try:
            dataset[i]
        except (ValueError, FileNotFoundError) as err:
            bad.append((dataset.samples[i]["token"], str(err)))
    return bad


class StepSampler(torch.utils.data.Sampler):
    """Sample order as a pure function of (seed, step), yielding ``(epoch, index)``: epoch e is ``randperm(n)`` seeded by
    ``seed + e``, epochs are concatenated into one stream, and step s of rank r takes the stream's
    items ``[(s * world + r) * batch, ... + batch)``. So every process (DDP or not) sees a disjoint
    share, and a resumed run (``start_step`` = the checkpoint's step) sees exactly what the
    uninterrupted run would have, from the same step on."""

    def __init__(self, n: int, seed: int, batch_size: int, total_steps: int, start_step: int = 0) -> None:
        if n == 0:
            raise ValueError("the training split is empty")
        self.n, self.seed, self.batch, self.total, self.start = n, seed, batch_size, total_steps, start_step

    def _world(self) -> tuple[int, int]:
        import torch.distributed as dist

        if dist.is_available() and dist.is_initialized():
            return dist.get_rank(), dist.get_world_size()
        return 0, 1

    def __len__(self) -> int:
        return max(0, self.total - self.start) * self.batch

    def __iter__(self):
        rank, world = self._world()
        perms: dict[int, list[int]] = {}
        for step in range(self.start, self.total):
            for j in range(self.batch):
                k = (step * world + rank) * self.batch + j
                e = k // self.n
                if e not in perms:
                    perms = {e: torch.randperm(self.n, generator=torch.Generator().manual_seed(self.seed + e)).tolist()}
                yield e, perms[e][k % self.n]  # (epoch, index): the epoch seeds the sample's augmentation


def _atomic_checkpoint_io():
    """Lightning CheckpointIO that writes ``path.tmp`` then renames it over ``path`` (os.replace is
    atomic on POSIX), so a kill during a write leaves the previous checkpoint intact."""
    from lightning.pytorch.plugins.io import TorchCheckpointIO

    class AtomicCheckpointIO(TorchCheckpointIO):
        def save_checkpoint(self, checkpoint, path, storage_options=None):
            path = Path(path)
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = path.with_name(path.name + ".tmp")
            with open(tmp, "wb") as f:
                torch.save(checkpoint, f)
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, path)

    return AtomicCheckpointIO()


def class_weights(index: str | dict, cfg: ModelConfig, split: str = "train") -> torch.Tensor:
    """w_c = 1 / log(n_c + e), n_c = voxels of class c inside the loss mask over ``split``; mean 1."""
    import math

    from radocc.data.index import load_index
    from radocc.data.io import load_labels

    idx = load_index(index) if not isinstance(index, dict) else index
    counts = torch.zeros(cfg.student.num_classes, dtype=torch.float64)
    shape = cfg.grid.build().shape
    for rec in idx["splits"][split]:
        lab = load_labels(Path(idx["occ3d_root"]) / rec["occ3d"], shape)
        sem = torch.from_numpy(lab["semantics"]).long()
        m = {"camera": lab["mask_camera"], "lidar": lab["mask_lidar"]}.get(cfg.train.loss_mask)
        sem = sem[torch.from_numpy(m).bool()] if m is not None else sem.reshape(-1)
        counts += torch.bincount(sem, minlength=cfg.student.num_classes).double()
    w = 1.0 / torch.log(counts + math.e)
    return (w / w.mean()).float()


def train(cfg: ModelConfig, index: str, stage: str, out: str | Path, teacher_ckpt: str | None = None,
          max_steps: int | None = None, resume: bool = False, devices: int = 1, progress: bool = True,
          callbacks: list | None = None, num_nodes: int = 1) -> Path:
    """Train one stage; returns the path of the last checkpoint (config inside).

    ``resume=True`` continues from ``out/last.ckpt`` (weights, optimizer, schedule, step; the data
    order and the distillation rays are functions of (seed, step), so the result equals an
    uninterrupted run's)."""
    import lightning as L
    from lightning.pytorch.callbacks import ModelCheckpoint
    from lightning.pytorch.loggers import CSVLogger, TensorBoardLogger

    from radocc._runtime import keep_freed_memory

    keep_freed_memory()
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
        with torch.random.fork_rng():  # building the teacher must not change the student's initialisation
            teacher = build_model(tcfg, "teacher", tstate, where=str(teacher_ckpt))
    dcfg = data_config(cfg, stage, segments=stage == "distill" and t.lambda_sad > 0)
    from radocc.data.index import load_index

    idx = load_index(index) if not isinstance(index, dict) else index
    bad = check_samples(OccDataset(idx, "train", dcfg, train=False), progress=progress)
    if t.supervision == "sparse" or t.lambda_lovasz > 0:  # the sparse track: no lidarseg, no labels
        bad += [(r["token"], "no lidarseg labels (the sparse track trains on them)")
                for r in idx["splits"]["train"] if not r.get("lidarseg")]
    if bad:
        report = "\n".join(f"  {tok}: {why}" for tok, why in bad)
        if not t.skip_bad_samples:
            raise ValueError(f"{len(bad)} of {len(idx['splits']['train'])} training samples are bad; nothing was trained. "
                             f"Fix them, or set [train] skip_bad_samples = true (--skip-bad) to train without them:\n{report}")
        print(f"skipping {len(bad)} bad training samples:\n{report}", flush=True)
        drop = {tok for tok, _ in bad}
        idx = dict(idx, splits=dict(idx["splits"], train=[r for r in idx["splits"]["train"] if r["token"] not in drop]))
    ds = OccDataset(idx, "train", dcfg, train=True, seed=t.seed)
    if t.epochs > 0:
        cfg = dataclasses.replace(cfg, train=dataclasses.replace(
            t, max_steps=steps_for_epochs(len(ds), t.epochs, t.batch_size, devices * num_nodes)))
        t = cfg.train  # the checkpoint records the resolved length
    module = OccupancyModule(cfg, stage, teacher, class_weight=class_weights(idx, cfg) if t.class_balance else None)
    load_pretrained_parts(module.model, cfg, stage)
    if t.init_from:
        icfg, istage, istate = load_checkpoint(t.init_from)
        if (istage == "teacher") != (stage == "teacher"):
            raise ValueError(f"{t.init_from}: init_from is a {istage!r} checkpoint; a {stage!r} run needs a "
                             f"{'teacher' if stage == 'teacher' else 'student'} one")
        load_state(module.model, istate, cfg, stage, t.init_from, state_cfg=icfg)
    last = out / "last.ckpt"
    start = 0
    if resume and last.exists():
        start = int(torch.load(last, map_location="cpu", weights_only=True).get("global_step", 0))
    sampler = StepSampler(len(ds), t.seed, t.batch_size, t.max_steps, start)
    loader = DataLoader(ds, batch_size=t.batch_size, sampler=sampler, num_workers=t.workers, collate_fn=collate,
                        persistent_workers=t.workers > 0, drop_last=True)
    extra = []
    if t.ema_decay > 0:
        if not t.ema_decay < 1:
            raise ValueError(f"[train] ema_decay must be in [0, 1), got {t.ema_decay}")
        from lightning.pytorch.callbacks import EMAWeightAveraging

        # the checkpoints' state_dict holds the averaged weights (what evaluation loads), the raw ones
        # ride along for --resume (Lightning's WeightAveraging)
        extra.append(EMAWeightAveraging(decay=t.ema_decay))
    ckpt_cb = ModelCheckpoint(dirpath=out, filename="last", save_last=False, every_n_train_steps=max(1, min(t.checkpoint_every, t.max_steps)),
                              save_top_k=1, enable_version_counter=False)
    trainer = L.Trainer(max_steps=t.max_steps, accelerator="auto", devices=devices, num_nodes=num_nodes,
                        strategy="ddp" if devices > 1 or num_nodes > 1 else "auto", gradient_clip_val=t.grad_clip, precision=t.precision, callbacks=[ckpt_cb, *extra, *(callbacks or [])],
                        logger=[CSVLogger(out, name="logs"), TensorBoardLogger(out, name="tb")], enable_progress_bar=progress,
                        log_every_n_steps=max(1, min(10, t.max_steps // 2)), enable_model_summary=False, num_sanity_val_steps=0, deterministic=False,
                        plugins=[_atomic_checkpoint_io()], use_distributed_sampler=False, max_epochs=-1)
    trainer.fit(module, loader, ckpt_path=str(last) if resume and last.exists() else None)
    trainer.save_checkpoint(last, weights_only=False)  # with optimizer state, for --resume
    return last


def _split_records(index: str | Path | dict, split: str) -> tuple[dict, list[dict]]:
    """The index (as a dict) and the records of ``split``; ``"all"`` joins every split."""
    from radocc.data.index import load_index

    idx = load_index(index) if not isinstance(index, dict) else index
    if split == "all":
        idx = dict(idx, splits=dict(idx["splits"], all=[r for recs in idx["splits"].values() for r in recs]))
    return idx, idx["splits"].get(split, [])


def evaluate(ckpt: str | Path, index: str, split: str = "val", eval_mask: str | None = None, rank: int = 0,
             world: int = 1, progress: bool = True, tta: bool = False, rayiou: bool = False) -> dict:
    """Occ3D mIoU, lidarseg mIoU and (``rayiou=True``) RayIoU of a checkpoint over a split.

    ``split="all"`` evaluates every sample of the index. ``tta=True`` averages class probabilities
    over the paper's test-time views (:mod:`radocc.engine.tta`). With ``world > 1`` (torch.distributed
    initialised), each rank takes samples rank, rank + world, ... (none twice, none dropped) and all
    counts are all-reduced."""
    from tqdm import tqdm

    from radocc.engine.tta import PAPER_VIEWS, predict_probs_tta
    from radocc.metrics.rayiou import RayIoU, scene_lidar_origins

    cfg, stage, state = load_checkpoint(ckpt)
    model = build_model(cfg, stage, state, where=str(ckpt))
    mask_name = eval_mask or cfg.train.eval_mask
    select_mask({"mask_camera": None, "mask_lidar": None}, mask_name)  # refuses an unknown mask name early
    idx, records = _split_records(index, split)
    ds = OccDataset(idx, split, data_config(cfg, stage, segments=False), train=False)
    grid = cfg.grid.build()
    occ, seg = OccupancyMetric(), LidarSegMetric()
    ray = RayIoU(grid) if rayiou else None
    bound = min(-grid.lower[0], grid.upper[0], -grid.lower[1], grid.upper[1]) - 1.0  # RayIoU origins kept inside
    for i in tqdm(range(rank, len(ds), world), desc=f"eval {split}", disable=not progress or rank != 0):
        batch = collate([ds[i]])
        if tta:
            logits = predict_probs_tta(lambda b: predict_logits(model, stage, b), batch, PAPER_VIEWS, grid)
        else:
            logits = predict_logits(model, stage, batch)
        pred = logits.argmax(1)
        occ.update(pred, batch["semantics"], select_mask(batch, mask_name))
        if "lidarseg_points" in batch:
            seg.update(predict_at_points(logits[0], batch["lidarseg_points"][0], grid), batch["lidarseg_labels"][0])
        if ray is not None:
            ray.update(pred[0], batch["semantics"][0], scene_lidar_origins(records, i, xy_bound=bound))
    occ.all_reduce()
    seg.all_reduce()
    res, seg_res = occ.compute(), seg.compute()
    out = {"stage": stage, "split": split, "metric": "Occ3D mIoU", "eval_mask": mask_name, "loss_mask": cfg.train.loss_mask,
           "tta": tta, "miou": res["miou"], "iou": res["iou"], "voxels": res["voxels"],
           "lidarseg_miou": seg_res["miou"], "lidarseg_iou": seg_res["iou"], "samples": len(ds)}
    if ray is not None:
        ray.all_reduce()
        out["rayiou"] = ray.compute()
    return out


def results_table(rows: dict[str, dict]) -> str:
    """Markdown table in the paper's column order; header names the metric and the masks."""
    first = next(iter(rows.values()))
    head = (f"Occ3D mIoU (%) on {first['split']} ({first['samples']} samples), voxels in mask_{first['eval_mask']} "
            f"(loss mask: mask_{first['loss_mask']}); lidarseg mIoU over the 16 classes at the LiDAR points; "
            f"RayIoU as SparseOcc (mean of 1/2/4 m, no mask)\n\n"
            "| Method | mIoU | " + " | ".join(COLUMNS) + " | lidarseg mIoU | RayIoU |\n|" + " --- |" * (len(COLUMNS) + 4) + "\n")
    lines = []
    for name, r in rows.items():
        vals = " | ".join("-" if r["iou"][c] != r["iou"][c] else f"{r['iou'][c]:.2f}" for c in COLUMNS)
        ray = f"{r['rayiou']['rayiou']:.2f}" if "rayiou" in r else "-"
        lines.append(f"| {name}{' (TTA)' if r.get('tta') else ''} | {r['miou']:.2f} | {vals} | {r['lidarseg_miou']:.2f} | {ray} |")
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
