"""``radocc prepare``: build the sample index of a nuScenes + Occ3D (or synthetic) data set."""
from __future__ import annotations

import argparse


def run(args: argparse.Namespace) -> int:
    from radocc.data.index import build_index

    index = build_index(args.nuscenes, args.version, args.occ3d, args.out, max_sweeps=args.max_sweeps)
    counts = ", ".join(f"{k}: {len(v)}" for k, v in index["splits"].items())
    print(f"wrote {args.out}: {counts} samples")
    if index["missing"]:
        print(f"{len(index['missing'])} missing files; their samples were skipped:")
        for m in index["missing"][:50]:
            print(f"  {m['scene']} {m['sample']}: {m['reason']}: {m['file']}")
        if len(index["missing"]) > 50:
            print(f"  ... and {len(index['missing']) - 50} more (all listed in the index under 'missing')")
    return 0


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("prepare", help="index a nuScenes + Occ3D data set (or the synthetic world)")
    p.add_argument("--nuscenes", required=True, help="nuScenes dataroot")
    p.add_argument("--version", required=True, help="e.g. v1.0-trainval, v1.0-mini, v1.0-synth")
    p.add_argument("--occ3d", default=None, help="folder with gts/ (default: the nuScenes dataroot)")
    p.add_argument("--out", required=True, help="index file to write (JSON)")
    p.add_argument("--max-sweeps", type=int, default=10)
    p.set_defaults(func=run)
