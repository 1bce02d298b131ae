"""``radocc export``: the camera-only student as ONNX (or a torch.export ``.pt2`` program) for deployment."""
from __future__ import annotations

import argparse


def run(args: argparse.Namespace) -> int:
    from radocc.data.cameras import nuscenes_rig
    from radocc.models import build_student, load_config
    from radocc.models.export import export_student

    cfg = load_config(args.config)
    student = build_student(cfg)
    if args.ckpt:
        from radocc.models.layers import load_weights

        load_weights(student, args.ckpt, "student")
    h, w = cfg.student.image_size
    K, T = nuscenes_rig(h, w)
    fmt = "pt2" if args.pt2 else "onnx"
    out = export_student(student, K, T, args.out, fmt)
    print(f"wrote {out} ({fmt}; cameras: the nuScenes-like rig at {h}x{w})")
    return 0


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("export", help="export the camera-only student (ONNX by default)")
    p.add_argument("--config", required=True)
    p.add_argument("--ckpt", default=None, help="student weights (state dict, loaded with weights_only)")
    p.add_argument("--out", required=True)
    g = p.add_mutually_exclusive_group()
    g.add_argument("--onnx", action="store_true", help="ONNX through torch.export (default)")
    g.add_argument("--pt2", action="store_true", help="the torch.export program (.pt2; torch.export.load(path).module())")
    p.set_defaults(func=run)
