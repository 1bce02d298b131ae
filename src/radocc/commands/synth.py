"""``radocc synth``: generate the embedded synthetic world as a nuScenes + Occ3D data set."""
from __future__ import annotations

import argparse
import json


def run(args: argparse.Namespace) -> int:
    from radocc.data.synth import synthesize

    summary = synthesize(args.out, scenes=args.scenes, frames=args.frames, seed=args.seed, preset=args.preset,
                         workers=args.workers)
    print(f"wrote {summary['scenes']} scenes x {summary['frames']} frames ({args.preset}) to {args.out}: "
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
    p.add_argument("--scenes", type=int, default=None, help="scenes (default: the preset's; mini 8, study 14)")
    p.add_argument("--frames", type=int, default=None, help="keyframes per scene, 2 Hz (default: the preset's; mini 8, study 16)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--preset", choices=("mini", "study", "study_wide", "study_hr", "occ3d"), default="mini",
                   help="mini: the demo's world (6 training scenes x 8 frames); study: 4x its training frames "
                        "(12 x 16, 2 held-out scenes x 16); study_wide: study's scenes and 12 more for training (24 x 16, "
                        "the same 2 held out); study_hr: study's scenes with 192 x 528 cameras (4x the pixels); "
                        "occ3d: the Occ3D grid and nuScenes image size")
    p.add_argument("--workers", type=int, default=1, help="scenes made at once, a process each (one core each)")
    p.add_argument("--figure", default=None, help="also write a PNG of the first frame here")
    p.set_defaults(func=run)
