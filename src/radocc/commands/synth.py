"""``radocc synth``: generate the embedded synthetic world as a nuScenes + Occ3D data set."""
from __future__ import annotations

import argparse
import json


def check(args: argparse.Namespace) -> int:
    """``--check``: the digest of the world already in ``--out`` against the one its synthesis recorded and against
    the preset's reference; nothing written."""
    from pathlib import Path

    from radocc.data.synth.generate import reference_line, world_digest

    path = Path(args.out) / "synth_summary.json"
    if not path.is_file():
        raise SystemExit(f"radocc synth --check: no synth_summary.json in {args.out} (not a finished world; "
                         f"`radocc synth --out {args.out}` makes one)")
    summary = json.loads(path.read_text())
    digest = world_digest(args.out)
    recorded = summary.get("digest")
    if recorded is None:
        print(f"{args.out}: written before worlds recorded their digest; now {digest['all'][:16]}")
    elif recorded == digest:
        print(f"{args.out}: the files are the ones its synthesis wrote (digest {digest['all'][:16]})")
    else:
        changed = [k for k in digest if k != "all" and digest[k] != recorded.get(k)]
        print(f"{args.out}: changed since its synthesis in {', '.join(changed)}")
    print(reference_line(summary, digest) or
          f"(seed {summary.get('seed')}, {summary.get('scenes')} scenes x {summary.get('frames')} frames: no reference)")
    return 0 if recorded in (None, digest) else 1


def run(args: argparse.Namespace) -> int:
    from radocc.data.synth import synthesize

    if args.check:
        return check(args)
    summary = synthesize(args.out, scenes=args.scenes, frames=args.frames, seed=args.seed, preset=args.preset,
                         workers=args.workers)
    print(f"wrote {summary['scenes']} scenes x {summary['frames']} frames ({args.preset}) to {args.out}: "
          f"{summary['seconds_per_frame']:.2f} s per frame")
    print("split: " + json.dumps(summary["split"]))
    from radocc.data.synth.generate import reference_line

    print(reference_line(summary) or f"world digest {summary['digest']['all'][:16]}")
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
    p.add_argument("--check", action="store_true",
                   help="generate nothing: compare the digest of the world in --out with the one its synthesis "
                        "recorded (exit 1 where a file changed) and with the preset's reference world")
    p.set_defaults(func=run)
