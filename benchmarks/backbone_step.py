"""Image backbones side by side: forward + backward of a preset's backbone + FPN neck (``ImageBackbone`` and
``FPNNeck`` as the student builds them, the preset's stride-8 neck) over one training sample's six images, for each
backbone and precision, alternated over ``--rounds`` so that a machine whose speed drifts moves every row alike.

    python benchmarks/backbone_step.py --config study_hr --backbones resnet18,regnetx_004,regnetx_002 [--rounds 5]

A row's precision: ``32`` (float32, NCHW) or ``bf16`` (bfloat16 autocast with the backbone + neck in channels-last,
as ``baseline_bf16_nhwc`` trains). The loss is the mean of the neck's output; every stage trains. Each row: one
warm-up step, then ``--repeats`` steps (their median), round after round; the median over the rounds. The ratio
printed is the row's time over the first backbone's at the same precision (below 1: faster).
"""
from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import report  # noqa: E402


def build(cfg, backbone: str, precision: str):
    from radocc.models.layers import FPNNeck, ImageBackbone

    s = cfg.student
    nhwc = precision == "bf16"
    bb = ImageBackbone(backbone, None, tuple(s.image_size), c3=s.neck_stride == 8, channels_last=nhwc)
    return torch.nn.ModuleDict({"backbone": bb, "neck": FPNNeck(bb.out_channels, s.neck_channels, nhwc)}).train()


def step(net, x: torch.Tensor, precision: str) -> float:
    t0 = time.perf_counter()
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=precision == "bf16"):
        f = net["neck"](*net["backbone"](x))
    f.float().mean().backward()
    net.zero_grad(set_to_none=True)
    return time.perf_counter() - t0


def main(argv=None):
    from radocc.models import load_config

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default="study_hr")
    ap.add_argument("--backbones", default="resnet18,regnetx_004,regnetx_002")
    ap.add_argument("--precision", default="32,bf16")
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    cfg = load_config(args.config)
    names, precisions = args.backbones.split(","), args.precision.split(",")
    torch.manual_seed(0)
    x = torch.randn(6, 3, *cfg.student.image_size)  # one sample: six cameras
    nets = {(b, p): build(cfg, b, p) for b in names for p in precisions}
    params = {b: sum(t.numel() for t in nets[(b, precisions[0])]["backbone"].parameters()) for b in names}
    for key, net in nets.items():
        step(net, x, key[1])  # warm-up
    times: dict[tuple[str, str], list[float]] = {k: [] for k in nets}
    for r in range(args.rounds):
        for key, net in nets.items():
            times[key].append(statistics.median(step(net, x, key[1]) for _ in range(args.repeats)))
        print(f"round {r + 1}: " + ", ".join(f"{b} {p} {times[(b, p)][-1]:.3f}" for b, p in nets), flush=True)
    med = {k: statistics.median(v) for k, v in times.items()}
    print(f"{args.config}: backbone + neck forward and backward over 6 x 3 x {cfg.student.image_size[0]} x "
          f"{cfg.student.image_size[1]}, {args.threads} threads, median of {args.rounds} rounds:")
    print(f"| backbone | parameters | precision | s a step | ratio to {names[0]} |")
    print("| --- | ---: | --- | ---: | ---: |")
    for b, p in nets:
        print(f"| {b} | {params[b] / 1e6:.1f} M | {p} | {med[(b, p)]:.3f} | {med[(b, p)] / med[(names[0], p)]:.2f} |")
    report({"benchmark": "backbone_step", "config": args.config, "threads": args.threads, "rounds": args.rounds,
            "seconds": {f"{b}/{p}": v for (b, p), v in times.items()},
            "median": {f"{b}/{p}": v for (b, p), v in med.items()},
            "ratio": {f"{b}/{p}": med[(b, p)] / med[(names[0], p)] for b, p in nets}}, args.json)


if __name__ == "__main__":
    main()
