"""``radocc export``: the camera-only student as ONNX (or a torch.export ``.pt2`` program) for deployment."""
from __future__ import annotations

import argparse
from pathlib import Path


def _student(args: argparse.Namespace):
    """The student to export and its config: from a radocc checkpoint (its own config; ``--config`` is
    not needed), or ``--config``'s student with a plain state dict (``--ckpt``) or random weights."""
    from radocc.engine.run import build_model, checkpoint_contents, is_radocc_checkpoint, load_state
    from radocc.models import build_student, load_config
    from radocc.models.layers import load_checkpoint_file, read_state_dict, unwrap_state_dict

    state = None
    if args.ckpt and Path(args.ckpt).suffix == ".safetensors":
        state = read_state_dict(args.ckpt, "student")
    elif args.ckpt:
        ckpt = load_checkpoint_file(args.ckpt)  # read once, whichever kind it is
        if is_radocc_checkpoint(ckpt):
            cfg, stage, weights = checkpoint_contents(ckpt, args.ckpt)
            if stage == "teacher":
                raise ValueError(f"{args.ckpt}: a teacher checkpoint; radocc exports the camera-only student "
                                 f"(a `radocc train --stage baseline` or `--stage distill` checkpoint)")
            return build_model(cfg, stage, weights, where=args.ckpt), cfg
        state = unwrap_state_dict(ckpt, args.ckpt, "student")
    if not args.config:
        raise ValueError("--config is needed unless --ckpt is a radocc checkpoint (which carries its config)")
    cfg = load_config(args.config)
    student = build_student(cfg)
    if state is not None:
        load_state(student, state, cfg, "student", args.ckpt)
    return student.eval(), cfg


def run(args: argparse.Namespace) -> int:
    from radocc.data.cameras import nuscenes_rig
    from radocc.models.export import export_student

    student, cfg = _student(args)
    h, w = cfg.student.image_size
    K, T = nuscenes_rig(h, w)
    fmt = "pt2" if args.pt2 else "onnx"
    out = export_student(student, K, T, args.out, fmt)
    print(f"wrote {out} ({fmt}; cameras: the nuScenes-like rig at {h}x{w})")
    return 0


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("export", help="export the camera-only student (ONNX by default)")
    p.add_argument("--config", default=None, help="the student's preset (not needed with a radocc checkpoint)")
    p.add_argument("--ckpt", default=None, help="a `radocc train` checkpoint (student or distill stage; its config is "
                   "used) or a plain student state dict (with --config), loaded with weights_only")
    p.add_argument("--out", required=True)
    g = p.add_mutually_exclusive_group()
    g.add_argument("--onnx", action="store_true", help="ONNX through torch.export (default)")
    g.add_argument("--pt2", action="store_true", help="the torch.export program (.pt2; torch.export.load(path).module())")
    p.set_defaults(func=run)
