"""``radocc vis``: the demo's figures for any teacher / baseline / RadOcc checkpoints."""
from __future__ import annotations

import argparse
from pathlib import Path


def run(args: argparse.Namespace) -> int:
    import torch

    from radocc.vis.demo_figures import demo_figures

    torch.set_num_threads(args.threads)
    ckpts = {"teacher": args.teacher, "baseline": args.baseline, "radocc": args.radocc}
    for name, p in ckpts.items():
        if not Path(p).exists():
            raise FileNotFoundError(f"{p}: {name} checkpoint not found")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    figs = demo_figures(out, ckpts, args.data, sample=args.sample, runs_root=Path(args.runs) if args.runs else None)
    print("wrote " + ", ".join(str(f) for f in figs))
    return 0


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("vis", help="figures: renders, ray distributions, segment affinities, BEV and 3D occupancy")
    p.add_argument("--teacher", required=True)
    p.add_argument("--baseline", required=True)
    p.add_argument("--radocc", required=True)
    p.add_argument("--data", required=True, help="index (`radocc prepare`); figures use its val split")
    p.add_argument("--sample", type=int, default=0, help="which val sample")
    p.add_argument("--runs", default=None, help="folder holding teacher/ baseline/ radocc/ run logs (training curves)")
    p.add_argument("--out", default="outputs/vis")
    p.add_argument("--threads", type=int, default=2)
    p.set_defaults(func=run)
