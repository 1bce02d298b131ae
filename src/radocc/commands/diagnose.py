"""``radocc diagnose``: rendered-ray statistics of checkpoints against the GT and a teacher."""
from __future__ import annotations

import argparse
import json
from pathlib import Path


def run(args: argparse.Namespace) -> int:
    import torch

    from radocc.engine.diagnose import (
        balance_table,
        depth_table,
        class_reach,
        diagnose,
        diagnose_table,
        lift_reach,
        lift_depth,
        lift_reach_table,
        loss_balance,
        reach_range_table,
        reach_table,
    )

    torch.set_num_threads(args.threads)
    if args.lift_reach:
        from radocc.models import load_config

        ups = [int(u) for u in args.lift_reach.split(",")]
        res = lift_reach(load_config(args.config), args.data, args.split, ups, max_samples=args.samples)
        print(f"share of each class's voxels in mask_camera that the lift's frustum points reach "
              f"({args.config}, {args.split}, {args.samples} samples)\n")
        print(lift_reach_table(res))
        return _write_json(args, res)
    if not args.ckpt:
        raise ValueError("--ckpt NAME=PATH is required (except with --lift-reach)")
    if args.balance:
        if len(args.ckpt) != 2:
            raise ValueError("--balance takes two --ckpt: NAME=STUDENT and the --teacher NAME=TEACHER")
        pairs = dict(item.split("=", 1) for item in args.ckpt if "=" in item)
        if args.teacher not in pairs or len(pairs) != 2:
            raise ValueError(f"--balance needs --ckpt {args.teacher}=TEACHER and one student NAME=PATH")
        name = next(n for n in pairs if n != args.teacher)
        overrides = _train_overrides(args.set or [])
        push = tuple(args.push.split(",")) if args.push else ()
        res = loss_balance(pairs[name], pairs[args.teacher], args.data, overrides, max_samples=args.samples, classes=push,
                           through=args.through)
        where = "logits" if args.through == "logits" else "parameters"
        print(balance_table(res, f"{name}: gradient of each loss term at the {where} ({args.samples} training samples"
                                 f"{', ' + ', '.join(args.set) if args.set else ''})"))
        return _write_json(args, res)
    ckpts = {}
    for item in args.ckpt:
        if "=" not in item:
            raise ValueError(f"--ckpt expects NAME=PATH, got {item!r}")
        name, path = item.split("=", 1)
        ckpts[name] = path
    if args.depth:
        res = lift_depth(ckpts, args.data, args.split, max_samples=args.samples, by_class=args.by_class)
        print(f"the LSS lift's depth distributions against the keyframe LiDAR returns ({args.split}, {args.samples} samples)\n")
        print(depth_table(res))
        return _write_json(args, res)
    if args.reach:
        ranges = tuple(float(r) for r in args.ranges.split(",")) if args.ranges else None
        res = class_reach(ckpts, args.data, args.split, args.classes.split(","), max_samples=args.samples, ranges=ranges)
        print(f"voxels of each class inside mask_camera ({args.split}, {args.samples} samples): "
              "predicted right / predicted free / mean predicted probability of the class; then of the voxels predicted "
              "as the class, the share that are it (precision) and, in brackets, the share that are free\n")
        print(reach_table(res))
        if ranges:
            print("by horizontal distance of the voxel centre from the ego origin\n")
            print(reach_range_table(res))
        return _write_json(args, res)
    res = diagnose(ckpts, args.data, args.split, teacher=args.teacher, num_rays=args.rays, max_samples=args.samples)
    print(diagnose_table(res))
    return _write_json(args, res)


def _write_json(args: argparse.Namespace, res: dict) -> int:
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=1))
    return 0


def _train_overrides(items: list[str]) -> dict:
    """``["lambda_rdc=1", "kl_reduction=bin"]`` -> typed [train] overrides; unknown keys refused."""
    import dataclasses

    from radocc.models.config import TrainConfig

    types = {f.name: f.type for f in dataclasses.fields(TrainConfig)}
    out = {}
    for item in items:
        key, eq, value = item.partition("=")
        if not eq or key not in types:
            raise ValueError(f"--set {item!r}: expected KEY=VALUE with KEY a [train] field")
        kind = types[key] if isinstance(types[key], str) else types[key].__name__
        out[key] = {"float": float, "int": int, "bool": lambda v: v.lower() in ("1", "true", "yes")}.get(kind, str)(value)
    return out


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("diagnose", help="is the teacher's knowledge reaching the student? rendered-ray statistics")
    p.add_argument("--ckpt", action="append", help="NAME=PATH, repeated (one must be the --teacher name)")
    p.add_argument("--teacher", default="teacher", help="NAME of the reference for KL(teacher||model)")
    p.add_argument("--data", required=True)
    p.add_argument("--split", default="val")
    p.add_argument("--rays", type=int, default=4096, help="camera rays per sample")
    p.add_argument("--samples", type=int, default=8)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--json", default=None)
    p.add_argument("--balance", action="store_true",
                   help="instead: each loss term's gradient at the student's logits vs the CE's, on training samples")
    p.add_argument("--set", action="append", help="with --balance: a [train] override KEY=VALUE, repeated")
    p.add_argument("--push", default=None, metavar="CLASS,...",
                   help="with --balance: per term, its push on these classes' log p(label) as a share of the CE's (negative = suppresses)")
    p.add_argument("--through", choices=("logits", "params"), default="logits",
                   help="with --balance: take the gradients at the student's logits (default) or at its parameters")
    p.add_argument("--reach", action="store_true",
                   help="instead: per class, the share of its voxels each model predicts right / free, and its mean probability")
    p.add_argument("--depth", action="store_true",
                   help="instead: how well each LSS student's lift places the LiDAR returns (depth BCE, argmax within 1 / 2 m)")
    p.add_argument("--by-class", action="store_true",
                   help="with --depth: also a row per lidarseg class (the class of the patch's nearest lidarseg point)")
    p.add_argument("--classes", default="car,manmade,vegetation", help="with --reach: comma-separated Occ3D class names")
    p.add_argument("--ranges", default=None, metavar="M,M,...",
                   help="with --reach: also per range of horizontal distance from the ego car, edges in metres (e.g. 0,8,14,20,30)")
    p.add_argument("--lift-reach", default=None, metavar="K,K,...",
                   help="instead (no --ckpt): share of each class's voxels the student's lift reaches, per lift_upsample")
    p.add_argument("--config", default="tiny", help="with --lift-reach: the preset")
    p.set_defaults(func=run)
