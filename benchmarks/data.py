"""Data loading throughput at the demo preset: samples per second with 0 and 2 DataLoader workers.

    radocc prepare --nuscenes data/synth-mini --version v1.0-synth --out data/synth-mini/index.json
    python benchmarks/data.py --index data/synth-mini/index.json [--json out.json]

Each sample: 6 augmented images (64 x 176), LiDAR, Occ3D labels, instance segments, lidarseg points.
Compare with the student's training step time (benchmarks/distill.py prints a stand-in's).
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch
from torch.utils.data import DataLoader

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import report  # noqa: E402

from radocc.data.dataset import DataConfig, OccDataset, collate
from radocc.data.synth import PRESETS


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--index", default="data/synth-mini/index.json")
    ap.add_argument("--workers", type=int, nargs="+", default=[0, 2])
    ap.add_argument("--samples", type=int, default=48)
    ap.add_argument("--history", type=int, default=0)
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    cfg = DataConfig(grid=PRESETS["mini"].grid, input_size=(64, 176), history=args.history, segments="instance")
    ds = OccDataset(args.index, "train", cfg, train=True)
    rows = []
    print(f"{len(ds)} train samples, input 64x176, history {args.history}, batch 1")
    for w in args.workers:
        loader = DataLoader(ds, batch_size=1, shuffle=True, num_workers=w, collate_fn=collate,
                            persistent_workers=False, generator=torch.Generator().manual_seed(0))
        it = iter(loader)
        next(it)  # start-up (worker spawn) is not throughput
        t0 = time.perf_counter()
        n = 0
        while n < args.samples:
            try:
                next(it)
            except StopIteration:
                it = iter(loader)
                continue
            n += 1
        dt = time.perf_counter() - t0
        rows.append({"workers": w, "samples_per_s": n / dt, "seconds_per_sample": dt / n})
        print(f"  workers {w}: {n / dt:6.1f} samples/s ({1000 * dt / n:.1f} ms per sample)")
    doc = {"benchmark": "data", "index": args.index, "results": rows}
    report(doc, args.json)


if __name__ == "__main__":
    main()
