"""``radocc synth``: generate the embedded synthetic world as a nuScenes + Occ3D data set."""
from __future__ import annotations

import argparse
import json


def run(args: argparse.Namespace) -> int:
    from radocc.data.synth import synthesize

    summary = synthesize(args.out, scenes=args.scenes, frames=args.frames, seed=args.seed, preset=args.preset)
    print(f"wrote {args.scenes} scenes x {args.frames} frames ({args.preset}) to {args.out}: "
          f"{summary['seconds_per_frame']:.2f} s per frame")
    print("split: " + json.dumps(summary["split"]))
    if args.figure:
        from radocc.data.synth.generate import frame_figure

        print(f"wrote {frame_figure(args.out, args.figure, preset=args.preset)}")
    print("class frequency (Occ3D labels): " + ", ".join(f"{k} {100 * v:.2f}%" for k, v in summary["class_frequency"].items()))
    return 0


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("synth", help="generate the synthetic world (nuScenes tables + files, Occ3D ground truth)")
    p.add_argument("--out", required=True, help="output folder (the nuScenes dataroot)")
    p.add_argument("--scenes", type=int, default=8)
    p.add_argument("--frames", type=int, default=8, help="keyframes per scene (2 Hz)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--preset", choices=("mini", "occ3d"), default="mini")
    p.add_argument("--figure", default=None, help="also write a PNG of the first frame here")
    p.set_defaults(func=run)
