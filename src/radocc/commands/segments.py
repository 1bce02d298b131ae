"""``radocc segments``: precompute segment maps for every image under a folder (resumable)."""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png")


def list_images(root: Path) -> list[Path]:
    return sorted(p for p in root.rglob("*") if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file())


def output_path(image: Path, images_root: Path, out_root: Path) -> Path:
    """The map of ``images_root/a/b.jpg`` is ``out_root/a/b.npy``."""
    return (out_root / image.relative_to(images_root)).with_suffix(".npy")


def read_rgb(path: Path) -> np.ndarray:
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as im:
            return np.asarray(im.convert("RGB"))
    except (UnidentifiedImageError, OSError) as err:
        raise ValueError(f"{path}: image does not decode ({err})") from err


def precompute(images_root: Path, out_root: Path, segment_fn, overwrite: bool = False, progress: bool = True) -> dict:
    """Write one map per image; images whose map exists are skipped (so a killed run resumes).

    Returns counts: ``{"written", "skipped", "failed": [(path, reason), ...]}``. A bad image is
    reported and the run goes on; nothing is written for it.
    """
    from tqdm import tqdm

    from radocc.segments.maps import save_segment_map

    if not images_root.is_dir():
        raise FileNotFoundError(f"{images_root}: no such folder")
    images = list_images(images_root)
    stats = {"written": 0, "skipped": 0, "failed": []}
    for img_path in tqdm(images, desc="segments", unit="img", disable=not progress):
        dst = output_path(img_path, images_root, out_root)
        if dst.exists() and not overwrite:
            stats["skipped"] += 1
            continue
        try:
            seg = segment_fn(read_rgb(img_path))
        except ValueError as err:
            stats["failed"].append((str(img_path), str(err)))
            continue
        save_segment_map(dst, seg)
        stats["written"] += 1
    return stats


def run(args: argparse.Namespace) -> int:
    if args.method == "slic":
        from radocc.segments.slic import slic_segments

        def fn(img):
            return slic_segments(img, n_segments=args.n_segments, compactness=args.compactness)
    else:
        from radocc.segments.sam import SamSegmenter

        fn = SamSegmenter(args.checkpoint, args.model_type, args.device, points_per_side=args.points_per_side)
    stats = precompute(Path(args.images), Path(args.out), fn, overwrite=args.overwrite)
    print(f"segments: {stats['written']} written, {stats['skipped']} already there, {len(stats['failed'])} failed")
    for path, reason in stats["failed"]:
        print(f"  failed: {path}: {reason}")
    return 1 if stats["failed"] else 0


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("segments", help="precompute segment maps (SLIC or SAM) for all images under a folder")
    p.add_argument("--images", required=True, help="folder of images (searched recursively)")
    p.add_argument("--out", required=True, help="output folder; maps mirror the image tree as .npy")
    p.add_argument("--method", choices=("slic", "sam"), default="slic")
    p.add_argument("--n-segments", type=int, default=100, help="SLIC: approximate number of superpixels")
    p.add_argument("--compactness", type=float, default=10.0, help="SLIC compactness")
    p.add_argument("--checkpoint", default=None, help="SAM: path to the checkpoint (.pth)")
    p.add_argument("--model-type", default="vit_b", help="SAM: vit_b, vit_l or vit_h")
    p.add_argument("--points-per-side", type=int, default=32, help="SAM: point grid density")
    p.add_argument("--device", default="cpu")
    p.add_argument("--overwrite", action="store_true", help="recompute maps that already exist")
    p.set_defaults(func=run)
