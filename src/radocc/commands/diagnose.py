"""``radocc diagnose``: rendered-ray statistics of checkpoints against the GT and a teacher."""
from __future__ import annotations

import argparse
import json
from pathlib import Path


def run(args: argparse.Namespace) -> int:
    import torch

    from radocc.engine.diagnose import diagnose, diagnose_table

    torch.set_num_threads(args.threads)
    ckpts = {}
    for item in args.ckpt:
        if "=" not in item:
            raise ValueError(f"--ckpt expects NAME=PATH, got {item!r}")
        name, path = item.split("=", 1)
        ckpts[name] = path
    res = diagnose(ckpts, args.data, args.split, teacher=args.teacher, num_rays=args.rays, max_samples=args.samples)
    print(diagnose_table(res))
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=1))
    return 0


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("diagnose", help="is the teacher's knowledge reaching the student? rendered-ray statistics")
    p.add_argument("--ckpt", action="append", required=True, help="NAME=PATH, repeated (one must be the --teacher name)")
    p.add_argument("--teacher", default="teacher", help="NAME of the reference for KL(teacher||model)")
    p.add_argument("--data", required=True)
    p.add_argument("--split", default="val")
    p.add_argument("--rays", type=int, default=4096, help="camera rays per sample")
    p.add_argument("--samples", type=int, default=8)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--json", default=None)
    p.set_defaults(func=run)
