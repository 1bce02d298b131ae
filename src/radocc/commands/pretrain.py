"""``radocc pretrain``: the embedded stand-in for ImageNet/nuImages pretraining of the student's image
backbone + neck (2D semantic segmentation of a synthetic world's training images)."""
from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path


def run(args: argparse.Namespace) -> int:
    from radocc.commands.ablate import _done
    from radocc.engine.pretrain import evaluate_pretrain, pretrain
    from radocc.models import load_config

    cfg = load_config(args.config)
    if args.steps is not None:
        cfg = dataclasses.replace(cfg, pretrain=dataclasses.replace(cfg.pretrain, steps=args.steps))
    if args.depth_weight is not None:
        cfg = dataclasses.replace(cfg, pretrain=dataclasses.replace(cfg.pretrain, depth_weight=args.depth_weight))
    if args.lift_depth_weight is not None:
        cfg = dataclasses.replace(cfg, pretrain=dataclasses.replace(cfg.pretrain, lift_depth_weight=args.lift_depth_weight))
    out = Path(args.out)
    last = out / "last.ckpt"
    t0 = time.perf_counter()
    if _done(last, cfg.pretrain.steps) and not args.resume:
        print(f"reusing {last} (finished {cfg.pretrain.steps} steps; delete it to pretrain again)")
    else:
        if last.exists() and not args.resume:
            raise ValueError(f"{last} holds an unfinished pretraining: pass --resume to continue it, or delete it")
        last = pretrain(cfg, args.data, out, resume=args.resume, progress=not args.quiet)
        print(f"wrote {last} ({cfg.pretrain.steps} steps, {(time.perf_counter() - t0) / 60:.1f} min)")
    if not args.no_eval:
        res = evaluate_pretrain(last, args.data, args.split, progress=not args.quiet)
        (out / "pretrain_eval.json").write_text(json.dumps(res, indent=1))
        print(f"pixel mIoU on {res['split']} ({res['images']} images): {res['miou']:.2f}, "
              f"pixel accuracy {res['pixel_acc']:.2f}")
        if "lift_depth_within_1m" in res:
            print(f"lift depth on {res['split']}: argmax within 1 m of the nearest surface at "
                  f"{res['lift_depth_within_1m']:.1f}% of {res['lift_depth_pixels']} feature pixels")
    print(f'use it with [student] pretrained = "{last}" (and [teacher] pretrained for the teacher\'s cameras)')
    return 0


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("pretrain", help="pretrain the student's image backbone + neck on 2D segmentation of a "
                                        "synthetic world's training images")
    p.add_argument("--config", required=True, help="preset whose [student] backbone and [pretrain] table are used")
    p.add_argument("--data", required=True, help="index.json of a synthetic world (its instances/ maps are the labels)")
    p.add_argument("--out", required=True, help="folder for last.ckpt, logs and pretrain_eval.json")
    p.add_argument("--steps", type=int, default=None, help="override [pretrain] steps")
    p.add_argument("--depth-weight", type=float, default=None, help="override [pretrain] depth_weight (0 = no depth head)")
    p.add_argument("--lift-depth-weight", type=float, default=None,
                   help="override [pretrain] lift_depth_weight (0 = no lift depth head)")
    p.add_argument("--resume", action="store_true", help="continue OUT/last.ckpt")
    p.add_argument("--split", default="val", help="split to report pixel mIoU on")
    p.add_argument("--no-eval", action="store_true")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=run)
