"""``radocc prepare``: one index of every sample (cameras, LiDAR, Occ3D labels, lidarseg, split).

The real Occ3D-nuScenes (nuScenes + Occ3D's ``gts/``) and the synthetic world are read the same way,
through nuscenes-devkit. Missing files are reported and listed, and their samples skipped.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

INDEX_VERSION = 1


def _pose(rotation, translation) -> list[list[float]]:
    from pyquaternion import Quaternion

    m = np.eye(4)
    m[:3, :3] = Quaternion(rotation).rotation_matrix
    m[:3, 3] = translation
    return m.tolist()


def scene_splits(version: str, dataroot: Path) -> dict[str, list[str]]:
    """Scene names per split: nuScenes' official splits for real versions, else ``splits.json``."""
    from nuscenes.utils.splits import create_splits_scenes

    official = create_splits_scenes()
    if version == "v1.0-trainval":
        return {"train": official["train"], "val": official["val"]}
    if version == "v1.0-mini":
        return {"train": official["mini_train"], "val": official["mini_val"]}
    if version == "v1.0-test":
        return {"test": official["test"]}
    path = dataroot / "splits.json"
    if not path.exists():
        raise FileNotFoundError(f"{path}: version {version!r} is not an official nuScenes version, and the data set "
                                f"has no splits.json naming its train/val scenes")
    return json.loads(path.read_text())


def build_index(nuscenes_root: str | Path, version: str, occ3d_root: str | Path | None = None,
                out: str | Path | None = None, max_sweeps: int = 10, progress: bool = True) -> dict:
    """Index every sample of a nuScenes-layout data set.

    Args:
        nuscenes_root: the nuScenes dataroot. version: e.g. ``v1.0-trainval``, ``v1.0-synth``.
        occ3d_root: folder holding ``gts/<scene>/<sample>/labels.npz`` (default: the dataroot).
        out: write the index here as JSON. max_sweeps: previous LiDAR sweeps to list per sample.
    Returns:
        ``{"version", "dataroot", "occ3d_root", "splits": {name: [sample records]}, "missing": [...]}``.
    """
    from nuscenes.nuscenes import NuScenes
    from tqdm import tqdm

    root = Path(nuscenes_root).resolve()
    occ_root = Path(occ3d_root).resolve() if occ3d_root else root
    if not (root / version).is_dir():
        raise FileNotFoundError(f"{root / version}: no such nuScenes version folder")
    nusc = NuScenes(version=version, dataroot=str(root), verbose=False)
    splits = scene_splits(version, root)
    scene_split = {name: split for split, names in splits.items() for name in names}
    has_lidarseg = hasattr(nusc, "lidarseg")
    lidarseg_of = {r["sample_data_token"]: r["filename"] for r in getattr(nusc, "lidarseg", [])}
    out_splits: dict[str, list[dict]] = {name: [] for name in splits}
    missing: list[dict] = []
    for scene in tqdm(nusc.scene, desc="prepare", unit="scene", disable=not progress):
        split = scene_split.get(scene["name"])
        if split is None:
            continue
        tok = scene["first_sample_token"]
        while tok:
            sample = nusc.get("sample", tok)
            rec, problems = _sample_record(nusc, sample, scene, root, occ_root, lidarseg_of, has_lidarseg, max_sweeps)
            if problems:
                missing.extend({"sample": sample["token"], "scene": scene["name"], **p} for p in problems)
            else:
                out_splits[split].append(rec)
            tok = sample["next"]
    index = {"index_version": INDEX_VERSION, "version": version, "dataroot": str(root), "occ3d_root": str(occ_root),
             "splits": out_splits, "missing": missing}
    if out is not None:
        out = Path(out)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(index))
    return index


def _sample_record(nusc, sample, scene, root: Path, occ_root: Path, lidarseg_of: dict, has_lidarseg: bool,
                   max_sweeps: int) -> tuple[dict, list[dict]]:
    problems = []
    cams = {}
    for ch, sd_tok in sample["data"].items():
        sd = nusc.get("sample_data", sd_tok)
        if sd["sensor_modality"] != "camera":
            continue
        cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
        ep = nusc.get("ego_pose", sd["ego_pose_token"])
        if not (root / sd["filename"]).exists():
            problems.append({"file": sd["filename"], "reason": "camera image missing"})
        cams[ch] = {"file": sd["filename"], "K": cs["camera_intrinsic"], "cam2ego": _pose(cs["rotation"], cs["translation"]),
                    "ego2global": _pose(ep["rotation"], ep["translation"]), "timestamp": sd["timestamp"],
                    "height": sd["height"], "width": sd["width"]}
    lsd = nusc.get("sample_data", sample["data"]["LIDAR_TOP"])
    lcs = nusc.get("calibrated_sensor", lsd["calibrated_sensor_token"])
    lep = nusc.get("ego_pose", lsd["ego_pose_token"])
    if not (root / lsd["filename"]).exists():
        problems.append({"file": lsd["filename"], "reason": "LiDAR file missing"})
    sweeps, prev = [], lsd["prev"]
    while prev and len(sweeps) < max_sweeps:
        s = nusc.get("sample_data", prev)
        scs, sep = nusc.get("calibrated_sensor", s["calibrated_sensor_token"]), nusc.get("ego_pose", s["ego_pose_token"])
        if (root / s["filename"]).exists():
            sweeps.append({"file": s["filename"], "lidar2ego": _pose(scs["rotation"], scs["translation"]),
                           "ego2global": _pose(sep["rotation"], sep["translation"]), "timestamp": s["timestamp"]})
        prev = s["prev"]
    occ = Path("gts") / scene["name"] / sample["token"] / "labels.npz"
    if not (occ_root / occ).exists():
        problems.append({"file": str(occ_root / occ), "reason": "Occ3D labels missing"})
    lidarseg = lidarseg_of.get(lsd["token"])
    if has_lidarseg and (lidarseg is None or not (root / lidarseg).exists()):
        problems.append({"file": lidarseg or f"lidarseg for {lsd['token']}", "reason": "lidarseg labels missing"})
    rec = {"token": sample["token"], "timestamp": sample["timestamp"], "scene": scene["name"], "scene_token": scene["token"],
           "prev": sample["prev"], "next": sample["next"], "cams": cams,
           "lidar": {"file": lsd["filename"], "lidar2ego": _pose(lcs["rotation"], lcs["translation"]),
                     "ego2global": _pose(lep["rotation"], lep["translation"]), "timestamp": lsd["timestamp"], "sweeps": sweeps},
           "occ3d": str(occ), "lidarseg": lidarseg}
    return rec, problems


def load_index(path: str | Path) -> dict:
    path = Path(path)
    if path.is_dir():  # a world / data root: its index.json
        if not (path / "index.json").is_file():
            raise FileNotFoundError(f"{path}: a folder without index.json (build it with `radocc prepare`, "
                                    f"or pass the index file itself)")
        path = path / "index.json"
    if not path.exists():
        raise FileNotFoundError(f"{path}: index not found (build it with `radocc prepare`)")
    try:
        index = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise ValueError(f"{path}: not a radocc index (invalid JSON: {err})") from err
    if index.get("index_version") != INDEX_VERSION or "splits" not in index:
        raise ValueError(f"{path}: not a radocc index of version {INDEX_VERSION}")
    return index
