"""``radocc train`` and ``radocc eval``."""
from __future__ import annotations

import argparse
import json
from pathlib import Path


def run_train(args: argparse.Namespace) -> int:
    from radocc.engine.run import train
    from radocc.models import load_config

    cfg = load_config(args.config)
    if args.recipe:
        from radocc.models.config import apply_recipe

        cfg = apply_recipe(cfg, args.recipe)
    if args.skip_bad:
        import dataclasses

        cfg = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, skip_bad_samples=True))
    last = train(cfg, args.data, args.stage, args.out, args.teacher, args.max_steps, args.resume, args.devices,
                 num_nodes=args.num_nodes)
    print(f"wrote {last}")
    return 0


def run_eval(args: argparse.Namespace) -> int:
    from radocc.engine.run import evaluate, results_table

    res = evaluate(args.ckpt, args.data, args.split, args.eval_mask, tta=args.tta, rayiou=not args.no_rayiou)
    print(results_table({f"{res['stage']} ({Path(args.ckpt).parent.name})": res}))
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=1))
    return 0


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("train", help="train the teacher, a baseline student, or a distilled student")
    p.add_argument("--config", required=True)
    p.add_argument("--data", required=True, help="index from `radocc prepare`")
    p.add_argument("--stage", choices=("teacher", "baseline", "distill"), required=True)
    p.add_argument("--teacher", default=None, help="teacher checkpoint (stage distill)")
    p.add_argument("--recipe", default=None,
                   help="distillation recipe over the preset's [train] table: paper, authors_r50, authors_swinb "
                        "(configs/recipes/)")
    p.add_argument("--out", required=True, help="run folder (checkpoints, CSV and TensorBoard logs)")
    p.add_argument("--max-steps", type=int, default=None)
    p.add_argument("--resume", action="store_true", help="continue from OUT/last.ckpt")
    p.add_argument("--skip-bad", action="store_true", help="train without the samples that fail to load (they are listed)")
    p.add_argument("--devices", type=int, default=1, help="processes per node (DDP on CPU via gloo, NCCL on GPUs)")
    p.add_argument("--num-nodes", type=int, default=1,
                   help="nodes; launch one `radocc train` per node with torchrun or SLURM (Lightning reads their environment)")
    p.set_defaults(func=run_train)
    e = sub.add_parser("eval", help="Occ3D mIoU, lidarseg mIoU and RayIoU of a checkpoint")
    e.add_argument("--ckpt", required=True)
    e.add_argument("--data", required=True)
    e.add_argument("--split", default="val", help="a split of the index, or 'all'")
    e.add_argument("--eval-mask", choices=("camera", "lidar", "none"), default=None)
    e.add_argument("--tta", action="store_true", help="test-time augmentation: image/BEV flips, scales 0.96 and 1.04")
    e.add_argument("--no-rayiou", action="store_true", help="skip RayIoU (the slowest metric)")
    e.add_argument("--json", default=None)
    e.set_defaults(func=run_eval)
