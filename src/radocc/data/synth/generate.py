"""Write a synthetic world as a nuScenes data set (tables + sensor files) with Occ3D ground truth.

Layout under ``out``::

    v1.0-synth/*.json                       nuScenes tables (nuscenes-devkit loads them)
    samples/CAM_*/<name>.jpg                 six cameras, ray-cast, shaded
    samples/LIDAR_TOP/<name>.pcd.bin         float32 (x, y, z, intensity, ring), lidar frame
    lidarseg/v1.0-synth/<token>_lidarseg.bin uint8 raw nuScenes class per point
    gts/<scene>/<sample_token>/labels.npz    Occ3D: semantics, mask_lidar, mask_camera (uint8, X, Y, Z)
    instances/CAM_*/<name>.npy               int32 per pixel: instance * 32 + Occ3D class, -1 = sky
    depth/CAM_*/<name>.npy                   float16 per pixel z-depth (m), inf = sky
    maps/<token>.png                         the scene's BEV class raster
    splits.json                              {"train": [...], "val": [...]} scene names

Frames: ego z = EGO_Z above the ground (so the ground fills Occ3D's lowest voxel layer, as in the
real Occ3D file); keyframes at 2 Hz; all sensors synchronised at the keyframe timestamps.
"""
from __future__ import annotations

import functools
import hashlib
import io
import json
import math
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from radocc.classes import FREE, OCC3D_CLASSES
from radocc.data.cameras import CAMERA_NAMES, nuscenes_rig
from radocc.data.synth import nuscenes_schema as ns
from radocc.data.synth.raycast import PrimTable, cast, inside_lattice
from radocc.data.synth.world import World, generate_world
from radocc.ops import Rays, VoxelGrid, density_from_labels, generate_rays, render_samples, traverse_voxels

EGO_Z = 0.6
VERSION = "v1.0-synth"
LIDAR_POS = (0.94, 0.0, 1.84)
LIDAR_YAW = -90.0  # nuScenes' LIDAR_TOP: x to the right, y forward
SUN = np.array([0.4, 0.3, 0.87]) / np.linalg.norm([0.4, 0.3, 0.87])


@dataclass(frozen=True)
class Preset:
    """Sizes of one synthetic preset."""

    grid: VoxelGrid
    image: tuple[int, int]  # stored image (H, W)
    lidar_azimuths: int
    lidar_range: float
    subsamples: tuple[int, int, int]
    scenes: int = 8  # default scene count
    frames: int = 8  # default keyframes per scene
    val_scenes: int | None = None  # held-out scenes; None: a quarter of the scenes
    val_ids: tuple[int, ...] | None = None  # which scenes are held out (default: the last val_scenes)


_MINI_GRID = VoxelGrid((-20.0, -20.0, -1.0), (20.0, 20.0, 5.4), (0.4, 0.4, 0.8))
PRESETS = {
    # mini: the demo's world, sized for a 2-core CPU (docs/DESIGN.md, "mini preset"): 6 x 8 training frames
    "mini": Preset(_MINI_GRID, (96, 264), 720, 50.0, (2, 2, 2)),
    # study: mini's sensors and grid, 4x its training frames (12 scenes x 16), 2 held-out scenes x 16
    "study": Preset(_MINI_GRID, (96, 264), 720, 50.0, (2, 2, 2), scenes=14, frames=16, val_scenes=2),
    # study_wide: the study world's 14 scenes (a scene is a function of the seed and its index) and 12 more for
    # training, the same 2 held out (12 and 13): twice the training scenes, for the held-out depth's generalisation
    "study_wide": Preset(_MINI_GRID, (96, 264), 720, 50.0, (2, 2, 2), scenes=26, frames=16, val_scenes=2,
                         val_ids=(12, 13)),
    # study_hr: the study world's scenes, LiDAR and ground truth (semantics identical; mask_camera from 4x the camera
    # rays) with its cameras at twice the resolution, 192 x 528 (BEVDet-occ feeds 256 x 704): a wall 1 m farther moves
    # its foot by 1.4 px at 20 m instead of 0.7
    "study_hr": Preset(_MINI_GRID, (192, 528), 720, 50.0, (2, 2, 2), scenes=14, frames=16, val_scenes=2),
    "occ3d": Preset(VoxelGrid.occ3d(), (450, 800), 1084, 70.0, (2, 2, 2)),
}


def scene_split(cfg: Preset, scenes: int, explicit_scenes: bool = False, val_fraction: float = 0.25) -> dict[str, list[str]]:
    """Scene names of the training and held-out splits: the preset's ``val_ids`` (or its last ``val_scenes``)
    at its own scene count, else the last ``val_fraction`` of the scenes (at least one where there are two)."""
    if cfg.val_ids is not None and not explicit_scenes:
        val = set(cfg.val_ids)
    else:
        n_val = cfg.val_scenes if cfg.val_scenes is not None and not explicit_scenes else (
            max(1, int(round(scenes * val_fraction))) if scenes > 1 else 0)
        val = set(range(scenes - n_val, scenes))
    return {"train": [f"scene-{i:04d}" for i in range(scenes) if i not in val],
            "val": [f"scene-{i:04d}" for i in range(scenes) if i in val]}


def token(seed: int, *parts) -> str:
    return hashlib.md5(("/".join(map(str, (seed,) + parts))).encode()).hexdigest()


def yaw_quaternion(yaw: float) -> list[float]:
    return [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]


def matrix_to_quaternion(m: np.ndarray) -> list[float]:
    """3x3 rotation -> (w, x, y, z), w >= 0."""
    w = math.sqrt(max(0.0, 1 + m[0, 0] + m[1, 1] + m[2, 2])) / 2
    x = math.copysign(math.sqrt(max(0.0, 1 + m[0, 0] - m[1, 1] - m[2, 2])) / 2, m[2, 1] - m[1, 2])
    y = math.copysign(math.sqrt(max(0.0, 1 - m[0, 0] + m[1, 1] - m[2, 2])) / 2, m[0, 2] - m[2, 0])
    z = math.copysign(math.sqrt(max(0.0, 1 - m[0, 0] - m[1, 1] + m[2, 2])) / 2, m[1, 0] - m[0, 1])
    q = np.array([w, x, y, z])
    return (q / np.linalg.norm(q)).tolist()


def ego_to_global(xy: np.ndarray, yaw: float) -> np.ndarray:
    m = np.eye(4)
    c, s = math.cos(yaw), math.sin(yaw)
    m[:2, :2] = [[c, -s], [s, c]]
    m[:3, 3] = [xy[0], xy[1], EGO_Z]
    return m


def lidar_to_ego() -> np.ndarray:
    m = np.eye(4)
    c, s = math.cos(math.radians(LIDAR_YAW)), math.sin(math.radians(LIDAR_YAW))
    m[:2, :2] = [[c, -s], [s, c]]
    m[:3, 3] = LIDAR_POS
    return m


def _hash_noise(p: torch.Tensor, cell: float, seed: int) -> torch.Tensor:
    """Per-cell pseudo-random value in [-1, 1] (procedural texture)."""
    q = torch.floor(p / cell).long()
    h = (q[:, 0] * 73856093) ^ (q[:, 1] * 19349663) ^ (q[:, 2] * 83492791) ^ seed
    return ((h % 1000).float() / 500.0 - 1.0).double()


def shade(hits, dirs: torch.Tensor, seed: int) -> torch.Tensor:
    """Lambertian shading + procedural texture + sky -> (R, 3) float in [0, 1]."""
    hit = torch.isfinite(hits.t)
    n = hits.normal
    lam = (n @ torch.tensor(SUN)).clamp(min=0)
    tex = 1.0 + 0.10 * _hash_noise(hits.point, 0.5, seed) + 0.06 * _hash_noise(hits.point, 0.13, seed + 1)
    col = hits.albedo * (0.35 + 0.65 * lam)[:, None] * tex[:, None]
    # lane markings: white dashes near y = 0 of the road (ground hits only)
    sky_t = dirs[:, 2].clamp(0, 1)[:, None]
    sky = (1 - sky_t) * torch.tensor([0.85, 0.88, 0.92], dtype=torch.float64) + sky_t * torch.tensor([0.35, 0.55, 0.85], dtype=torch.float64)
    return torch.where(hit[:, None], col, sky).clamp(0, 1)


def _deterministic_npz(path: Path, **arrays) -> None:
    """np.savez_compressed, but with fixed zip timestamps so the same arrays give the same bytes."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for name, arr in arrays.items():
            info = zipfile.ZipInfo(name + ".npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_DEFLATED
            b = io.BytesIO()
            np.lib.format.write_array(b, np.ascontiguousarray(arr), allow_pickle=False)
            zf.writestr(info, b.getvalue())
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(buf.getvalue())


def _save_image(path: Path, rgb: np.ndarray) -> None:
    from PIL import Image

    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(rgb).save(path, format="JPEG", quality=92)


def _save_npy(path: Path, arr: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as f:
        np.lib.format.write_array(f, arr, allow_pickle=False)


def occupancy_labels(world: World, prims: list, ego2global: np.ndarray, grid: VoxelGrid, sub: tuple[int, int, int],
                     lidar_points_ego: np.ndarray, lidar_cls: np.ndarray) -> np.ndarray:
    """Occ3D semantics (X, Y, Z) uint8 in the ego frame.

    A voxel is occupied if any of its sub-samples lies in a solid, with the majority class of those;
    voxels holding LiDAR points take the majority class of their points (as Occ3D voxelises its
    accumulated LiDAR), so the surfaces LiDAR sees are labelled where LiDAR saw them.
    """
    X, Y, Z = grid.shape
    lo = np.array(grid.lower)
    vs = np.array(grid.voxel_size)
    offs = [(np.arange(s) + 0.5) / s for s in sub]
    axes = [lo[a] + vs[a] * (np.arange(n)[:, None] + offs[a][None, :]).reshape(-1) for a, n in enumerate((X, Y, Z))]
    cls = inside_lattice(world, prims, ego2global, [np.sort(a) for a in axes])
    cls = cls.reshape(X, sub[0], Y, sub[1], Z, sub[2]).transpose(0, 2, 4, 1, 3, 5).reshape(X, Y, Z, -1)
    counts = np.stack([(cls == c).sum(-1) for c in range(FREE)], -1)  # (X, Y, Z, 17)
    sem = np.where(counts.sum(-1) > 0, counts.argmax(-1), FREE).astype(np.uint8)
    # Occ3D labels surfaces, not solid interiors: a voxel whose 6 neighbours are all occupied is free
    occ = np.pad(sem != FREE, 1, constant_values=False)
    interior = occ[1:-1, 1:-1, 1:-1].copy()
    for axis in range(3):
        for shift in (-1, 1):
            interior &= np.roll(occ, shift, axis=axis)[1:-1, 1:-1, 1:-1]
    sem[interior] = FREE
    if len(lidar_points_ego):
        idx = np.floor((lidar_points_ego - lo) / vs).astype(int)
        ok = np.all((idx >= 0) & (idx < np.array([X, Y, Z])), 1)
        flat = np.ravel_multi_index(idx[ok].T, (X, Y, Z))
        votes = np.zeros((X * Y * Z, FREE), np.int32)
        np.add.at(votes, (flat, lidar_cls[ok]), 1)
        has = votes.sum(1) > 0
        sem.reshape(-1)[has] = votes[has].argmax(1)
    return sem


def visibility_masks(sem: np.ndarray, grid: VoxelGrid, lidar_origin: np.ndarray, lidar_dirs: np.ndarray,
                     lidar_t: np.ndarray, max_range: float, cam_origins: np.ndarray, cam_dirs: np.ndarray,
                     cam_t: np.ndarray):
    """Occ3D's visibility masks, in the ego frame.

    mask_lidar: voxels LiDAR rays traverse up to (and including) their return, or to the range
    limit. mask_camera: voxels camera rays reach before the label volume blocks them (the
    transmittance through hard label density at the voxel's entry is > 0.5), i.e. up to and
    including the first occupied voxel. Camera rays are only traversed to their ray-cast hit plus
    one voxel diagonal: the voxel of that surface is occupied, so nothing beyond it is reached.
    """
    X, Y, Z = grid.shape
    zeros = lambda n: torch.zeros(n, dtype=torch.long)  # noqa: E731
    mask_lidar = np.zeros(X * Y * Z, np.uint8)
    far = torch.from_numpy(np.where(np.isfinite(lidar_t), lidar_t + 1e-3, max_range)).float()
    o = torch.tensor(lidar_origin, dtype=torch.float32).expand(len(lidar_dirs), 3).contiguous()
    samples = traverse_voxels(Rays(o, torch.from_numpy(lidar_dirs).float(), zeros(len(o)), zeros(len(o))), grid, far=far)
    mask_lidar[samples.index.numpy()] = 1
    dens = density_from_labels(torch.from_numpy(sem.astype(np.int64))[None])
    diag = float(np.linalg.norm(grid.voxel_size))
    cam_far = torch.from_numpy(np.where(np.isfinite(cam_t), cam_t + diag, np.inf)).float()
    rays = Rays(torch.from_numpy(cam_origins).float(), torch.from_numpy(cam_dirs).float(), zeros(len(cam_dirs)), zeros(len(cam_dirs)))
    out = render_samples(dens, None, traverse_voxels(rays, grid, far=cam_far))
    mask_camera = np.zeros(X * Y * Z, np.uint8)
    vis = out.transmittance > 0.5
    mask_camera[out.samples.index[vis].numpy()] = 1
    return mask_lidar.reshape(X, Y, Z), mask_camera.reshape(X, Y, Z)


def lidar_directions(n_az: int) -> tuple[np.ndarray, np.ndarray]:
    """32 beams from -30.67 to +10.67 deg elevation x ``n_az`` azimuths: (n, 3) unit dirs, ring ids."""
    elev = np.radians(np.linspace(-30.67, 10.67, 32))
    az = np.arange(n_az) * (2 * math.pi / n_az)
    E, A = np.meshgrid(elev, az, indexing="ij")
    d = np.stack([np.cos(E) * np.cos(A), np.cos(E) * np.sin(A), np.sin(E)], -1).reshape(-1, 3)
    ring = np.repeat(np.arange(32), n_az)
    return d, ring


_TABLES = ("category", "attribute", "visibility", "instance", "sensor", "calibrated_sensor", "ego_pose", "log", "scene",
           "sample", "sample_data", "sample_annotation", "map", "lidarseg")  # the nuScenes tables written


def _one_thread() -> None:
    torch.set_num_threads(1)  # a worker per core: one process keeps 1.2 cores busy (measured: 23 s user in 19.6 s)


def _synth_scene(out: Path, cfg: Preset, seed: int, si: int, frames: int, part_key: dict, bar=None) -> None:
    """Generate scene ``si`` into ``out`` and leave its tables in ``out/.synth-parts/scene-<si>.json``."""
    import time

    from PIL import Image

    H, W = cfg.image
    K_all, cam2ego_all = nuscenes_rig(H, W)
    l2e = lidar_to_ego()
    ldirs_l, ring = lidar_directions(cfg.lidar_azimuths)
    channels = list(CAMERA_NAMES) + ["LIDAR_TOP"]
    part = out / ".synth-parts" / f"scene-{si:04d}.json"
    T = {k: [] for k in _TABLES}
    class_counts = np.zeros(18, np.int64)
    frame_seconds = []
    rng = np.random.default_rng([seed, si])
    world = generate_world(rng, duration=frames * 0.5)
    scene_name = f"scene-{si:04d}"
    log_tok, map_tok, scene_tok = token(seed, "log", si), token(seed, "map", si), token(seed, "scene", si)
    T["log"].append({"token": log_tok, "logfile": f"synth-{seed}-{si}", "vehicle": "synth-ego",
                     "date_captured": "2026-12-14", "location": "synth-town"})
    map_path = out / "maps" / f"{map_tok}.png"
    map_path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray((world.raster.T[::-1] * 15).astype(np.uint8)).save(map_path, format="PNG")
    T["map"].append({"token": map_tok, "log_tokens": [log_tok], "category": "semantic_prior", "filename": f"maps/{map_tok}.png"})
    sample_toks = [token(seed, "sample", si, f) for f in range(frames)]
    T["scene"].append({"token": scene_tok, "log_token": log_tok, "nbr_samples": frames, "first_sample_token": sample_toks[0],
                       "last_sample_token": sample_toks[-1], "name": scene_name,
                       "description": f"synthetic scene {si} (seed {seed})"})
    ann_by_inst: dict[int, list[str]] = {}
    ann_row: dict[str, int] = {}  # annotation token -> its row, to link prev/next
    inst_prim = {world.prims[i].instance: world.prims[i] for i in world.things}
    for f in range(frames):
        t0 = time.perf_counter()
        t = f * 0.5
        ts = 1_600_000_000_000_000 + si * 100_000_000 + f * 500_000
        pos, yaw = world.ego_pose(t)
        e2g = ego_to_global(pos, yaw)
        prims_t = world.at_time(t)
        table = PrimTable.build(prims_t)
        T["sample"].append({"token": sample_toks[f], "timestamp": ts, "prev": sample_toks[f - 1] if f else "",
                            "next": sample_toks[f + 1] if f + 1 < frames else "", "scene_token": scene_tok})
        for ch in channels:
            sd_tok = token(seed, "sd", si, f, ch)
            ep_tok = token(seed, "ego", si, f, ch)
            T["ego_pose"].append({"token": ep_tok, "timestamp": ts, "rotation": yaw_quaternion(yaw), "translation": e2g[:3, 3].tolist()})
            base = f"{scene_name}__{ch}__{ts}"
            is_lidar = ch == "LIDAR_TOP"
            fn = f"samples/{ch}/{base}.pcd.bin" if is_lidar else f"samples/{ch}/{base}.jpg"
            T["sample_data"].append({"token": sd_tok, "sample_token": sample_toks[f], "ego_pose_token": ep_tok,
                                     "calibrated_sensor_token": token(seed, "calib", ch), "timestamp": ts,
                                     "fileformat": "pcd" if is_lidar else "jpg", "is_key_frame": True,
                                     "height": 0 if is_lidar else H, "width": 0 if is_lidar else W, "filename": fn,
                                     "prev": token(seed, "sd", si, f - 1, ch) if f else "",
                                     "next": token(seed, "sd", si, f + 1, ch) if f + 1 < frames else ""})
        # cameras (their rays, in the ego frame, are kept for mask_camera)
        cam_o, cam_d, cam_t = [], [], []
        for ci, ch in enumerate(CAMERA_NAMES):
            c2g = torch.from_numpy(e2g) @ cam2ego_all[ci].double()
            o, d = generate_rays(K_all[ci][None, None].double(), c2g[None, None], H, W)
            o, d = o.reshape(-1, 3), d.reshape(-1, 3)
            hits = cast(world, table, o, d)
            o_e, d_e = generate_rays(K_all[ci][None, None], cam2ego_all[ci][None, None], H, W)
            cam_o.append(o_e.reshape(-1, 3).numpy())
            cam_d.append(d_e.reshape(-1, 3).numpy())
            cam_t.append(hits.t.numpy())
            rgb = (shade(hits, d, seed * 7919 + si).reshape(H, W, 3).numpy() * 255).round().astype(np.uint8)
            base = f"{scene_name}__{ch}__{ts}"
            _save_image(out / "samples" / ch / f"{base}.jpg", rgb)
            inst = torch.where(hits.cls >= 0, hits.inst * 32 + hits.cls, torch.full_like(hits.cls, -1))
            _save_npy(out / "instances" / ch / f"{base}.npy", inst.reshape(H, W).numpy().astype(np.int32))
            zdepth = hits.t * (d @ c2g[:3, 2])
            _save_npy(out / "depth" / ch / f"{base}.npy", zdepth.reshape(H, W).numpy().astype(np.float16))
        # lidar
        l2g = e2g @ l2e
        dl = torch.from_numpy(ldirs_l)
        dg = dl @ torch.from_numpy(l2g[:3, :3]).T
        og = torch.from_numpy(l2g[:3, 3]).expand_as(dg).contiguous()
        lh = cast(world, table, og, dg)
        noise = rng.normal(0.0, 0.02, len(dl))
        tn = lh.t.numpy() + noise
        ok = np.isfinite(lh.t.numpy()) & (tn < cfg.lidar_range) & (tn > 1.0)
        pts_l = (ldirs_l[ok] * tn[ok, None]).astype(np.float32)
        cos = np.abs((lh.normal.numpy()[ok] * dg.numpy()[ok]).sum(1))
        intensity = (255 * lh.albedo.numpy()[ok].mean(1) * (0.3 + 0.7 * cos)).astype(np.float32)
        pcd = np.concatenate([pts_l, intensity[:, None], ring[ok, None].astype(np.float32)], 1).astype(np.float32)
        lbase = f"{scene_name}__LIDAR_TOP__{ts}"
        (out / "samples" / "LIDAR_TOP").mkdir(parents=True, exist_ok=True)
        (out / "samples" / "LIDAR_TOP" / f"{lbase}.pcd.bin").write_bytes(pcd.tobytes())
        lcls = lh.cls.numpy()[ok]
        raw = np.array(ns.OCC3D_TO_RAW, np.uint8)[lcls]
        lsd = token(seed, "sd", si, f, "LIDAR_TOP")
        (out / "lidarseg" / VERSION).mkdir(parents=True, exist_ok=True)
        (out / "lidarseg" / VERSION / f"{lsd}_lidarseg.bin").write_bytes(raw.tobytes())
        T["lidarseg"].append({"token": token(seed, "lidarseg", si, f), "sample_data_token": lsd,
                              "filename": f"lidarseg/{VERSION}/{lsd}_lidarseg.bin"})
        # boxes of every thing
        inst_hits = lh.inst.numpy()[ok]
        for p in prims_t:
            if p.instance not in inst_prim:
                continue
            itok = token(seed, "instance", si, p.instance)
            atok = token(seed, "ann", si, f, p.instance)
            lst = ann_by_inst.setdefault(p.instance, [])
            moving = any(world.prims[m.prim].instance == p.instance for m in world.movers)
            cname = OCC3D_CLASSES[p.cls]
            if cname == "pedestrian":
                attr = "pedestrian.moving" if moving else "pedestrian.standing"
            elif cname in ("bicycle", "motorcycle"):
                attr = "cycle.with_rider" if moving else "cycle.without_rider"
            elif cname in ("car", "truck", "bus", "trailer", "construction_vehicle"):
                attr = "vehicle.moving" if moving else "vehicle.parked"
            else:
                attr = None
            npts = int((inst_hits == p.instance).sum())
            T["sample_annotation"].append({
                "token": atok, "sample_token": sample_toks[f], "instance_token": itok,
                "visibility_token": "4" if npts > 0 else "1",
                "attribute_tokens": [token(seed, "attribute", attr)] if attr else [],
                "translation": [float(v) for v in p.center], "size": [float(p.size[1]), float(p.size[0]), float(p.size[2])],
                "rotation": yaw_quaternion(p.yaw), "prev": lst[-1] if lst else "", "next": "",
                "num_lidar_pts": npts, "num_radar_pts": 0})
            if lst:
                T["sample_annotation"][ann_row[lst[-1]]]["next"] = atok
            ann_row[atok] = len(T["sample_annotation"]) - 1
            lst.append(atok)
        # Occ3D ground truth in the ego frame
        pts_ego = pts_l.astype(np.float64) @ l2e[:3, :3].T + l2e[:3, 3]
        sem = occupancy_labels(world, prims_t, e2g, cfg.grid, cfg.subsamples, pts_ego, lcls)
        ldirs_ego = ldirs_l @ l2e[:3, :3].T
        lt = np.where(ok, tn, np.inf)
        m_lidar, m_cam = visibility_masks(sem, cfg.grid, l2e[:3, 3], ldirs_ego, lt, cfg.lidar_range,
                                          np.concatenate(cam_o), np.concatenate(cam_d), np.concatenate(cam_t))
        _deterministic_npz(out / "gts" / scene_name / sample_toks[f] / "labels.npz", semantics=sem,
                           mask_lidar=m_lidar, mask_camera=m_cam)
        class_counts += np.bincount(sem.reshape(-1), minlength=18)
        frame_seconds.append(time.perf_counter() - t0)
        if bar is not None:
            bar.update(1)
    for inst_id, toks in ann_by_inst.items():
        p = inst_prim[inst_id]
        T["instance"].append({"token": token(seed, "instance", si, inst_id),
                              "category_token": token(seed, "category", ns.NUSCENES_CATEGORIES[ns.OCC3D_TO_RAW[p.cls]]),
                              "nbr_annotations": len(toks), "first_annotation_token": toks[0], "last_annotation_token": toks[-1]})
    tmp = part.with_suffix(".tmp")
    tmp.write_text(json.dumps({"key": part_key, "tables": T, "class_counts": class_counts.tolist(),
                               "frame_seconds": frame_seconds}))
    tmp.replace(part)


WORLD_PARTS = (VERSION, "samples", "lidarseg", "gts", "instances", "depth", "maps", "splits.json")
"""What :func:`synthesize` writes, each digested on its own by :func:`world_digest` (``synth_summary.json``, which
holds the frame times, and what later stages add, ``index.json`` or segment maps, are not the world's)."""


def world_digest(root: str | Path) -> dict[str, str]:
    """SHA-256 of a synthetic world's files: one hex digest per entry of :data:`WORLD_PARTS` (over each file's
    path relative to ``root`` and its bytes, in sorted path order; ``"-"`` where the part is absent) and ``"all"``
    over those. Two worlds with the same ``"all"`` hold the same bytes; the parts say where two differ (images
    alone, say, or the labels too)."""
    root = Path(root)
    parts: dict[str, str] = {}
    for name in WORLD_PARTS:
        path = root / name
        files = [path] if path.is_file() else sorted(q for q in path.rglob("*") if q.is_file()) if path.is_dir() else []
        if not files:
            parts[name] = "-"
            continue
        h = hashlib.sha256()
        for f in files:
            h.update(f.relative_to(root).as_posix().encode() + b"\0")
            h.update(hashlib.sha256(f.read_bytes()).digest())
        parts[name] = h.hexdigest()
    parts["all"] = hashlib.sha256("".join(f"{k}={v};" for k, v in parts.items()).encode()).hexdigest()
    return parts


# The world_digest of each preset's default world (its scene and frame counts, seed 0) as `radocc synth` wrote it
# on the machine and date given (16 hex digits a part). The synthesis is deterministic on one machine (tested);
# whether it is across CPUs is what a comparison with these shows.
REFERENCE_DIGESTS: dict[str, dict[str, str]] = {
    "mini": {"v1.0-synth": "3fda3faa3d35d3d1", "samples": "38ccbc0f256b20b6", "lidarseg": "6db013c6c83a1337",
             "gts": "a10d429d37819fed", "instances": "cac622743af4c616", "depth": "f3c6841a1f2380e7",
             "maps": "f5972bce7ce8e1ae", "splits.json": "623b347ce5baddbb", "all": "f49334be9ce21219",
             "made": "2026-12-24, a 2-core AMD EPYC (family 23), radocc 260d0bd"},
    "study": {"v1.0-synth": "1ca354fe0c74f796", "samples": "0f62786c7063503f", "lidarseg": "106ebdfbc289f7d4",
              "gts": "9cd68dd0f56b63d0", "instances": "ee406c94a5f5344f", "depth": "298a1fc1236c3680",
              "maps": "013c1635fe9f1305", "splits.json": "235e3198c42bbbf6", "all": "f6d7e69d629c151e",
              "made": "2026-12-24, a 2-core AMD EPYC (family 23), radocc 64ed3e5"},
    "study_hr": {"v1.0-synth": "59571cb7c5c0f9d9", "samples": "20452114686758eb", "lidarseg": "106ebdfbc289f7d4",
                 "gts": "32b5d4d02309dcd9", "instances": "d94778b1cff88f07", "depth": "8e0f4c6e7008af0b",
                 "maps": "013c1635fe9f1305", "splits.json": "235e3198c42bbbf6", "all": "1f79a7b836479294",
                 "made": "2026-12-24, a 2-core AMD EPYC (family 26), radocc 40cce57"},
}


def compare_digest(digest: dict[str, str], preset: str, reference: dict[str, dict[str, str]] | None = None) -> str:
    """One line saying whether ``digest`` (of :func:`world_digest`) is the ``preset``'s reference world's
    (:data:`REFERENCE_DIGESTS`) and, where not, in which parts it differs."""
    ref = (REFERENCE_DIGESTS if reference is None else reference).get(preset)
    short = digest["all"][:16]
    if ref is None:
        return f"world digest {short} (no reference digest recorded for the {preset} preset)"
    if short == ref["all"]:
        return f"world digest {short}: the same files as the reference {preset} world ({ref['made']})"
    differ = [k for k in WORLD_PARTS if digest.get(k, "-")[:16] != ref.get(k)]
    return (f"world digest {short} differs from the reference {preset} world ({ref['made']}) in "
            f"{', '.join(differ)}: numbers recorded on that world may not be reproduced to the digit")


def reference_line(summary: dict, digest: dict[str, str] | None = None) -> str | None:
    """:func:`compare_digest` of ``digest`` (default the one ``summary``, a ``synth_summary.json``, recorded)
    with its preset's reference, where the world is one a reference can be of: seed 0 at the preset's own
    scene and frame counts; else None."""
    p = PRESETS.get(summary.get("preset"))
    if p is None or summary.get("seed") != 0 or (summary.get("scenes"), summary.get("frames")) != (p.scenes, p.frames):
        return None
    return compare_digest(summary["digest"] if digest is None else digest, summary["preset"])


def synthesize(out: str | Path, scenes: int | None = None, frames: int | None = None, seed: int = 0, preset: str = "mini",
               val_fraction: float = 0.25, progress: bool = True, image: tuple[int, int] | None = None,
               lidar_azimuths: int | None = None, workers: int = 1) -> dict:
    """Generate ``scenes`` scenes of ``frames`` keyframes into ``out`` (see the module docstring);
    ``None`` takes the preset's counts (and its held-out scene count, else ``val_fraction``).

    ``image`` and ``lidar_azimuths`` override the preset's stored image size and LiDAR resolution.
    ``workers`` > 1 makes that many scenes at once in processes of their own (the ray casts use one core
    each); the files and tables are the same for any count.
    Resumable: each finished scene leaves its tables in ``out/.synth-parts/``; a rerun with the same
    arguments skips those scenes (a scene is fully rewritten if it was interrupted). The tables are
    written once every scene is done. Returns a summary: per-frame seconds, class frequencies of the
    Occ3D labels, the split, the files' :func:`world_digest`.
    """
    from tqdm import tqdm

    if preset not in PRESETS:
        raise ValueError(f"preset must be one of {sorted(PRESETS)}, got {preset!r}")
    cfg = PRESETS[preset]
    explicit_scenes = scenes is not None
    scenes = cfg.scenes if scenes is None else scenes
    frames = cfg.frames if frames is None else frames
    if scenes < 1 or frames < 1:
        raise ValueError(f"scenes and frames must be >= 1, got {scenes} and {frames}")
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    import dataclasses

    if image is not None:
        cfg = dataclasses.replace(cfg, image=tuple(image))
    if lidar_azimuths is not None:
        cfg = dataclasses.replace(cfg, lidar_azimuths=int(lidar_azimuths))
    out = Path(out)
    K_all, cam2ego_all = nuscenes_rig(*cfg.image)
    l2e = lidar_to_ego()
    T = {k: [] for k in _TABLES}
    for i, name in enumerate(ns.NUSCENES_CATEGORIES):
        T["category"].append({"token": token(seed, "category", name), "name": name, "description": name, "index": i})
    for a in ns.ATTRIBUTES:
        T["attribute"].append({"token": token(seed, "attribute", a), "name": a, "description": a})
    for tok, lvl in ns.VISIBILITY:
        T["visibility"].append({"token": tok, "level": lvl, "description": f"visibility {lvl}"})
    channels = list(CAMERA_NAMES) + ["LIDAR_TOP"]
    for ch in channels:
        T["sensor"].append({"token": token(seed, "sensor", ch), "channel": ch, "modality": "lidar" if ch == "LIDAR_TOP" else "camera"})
        if ch == "LIDAR_TOP":
            rot, tr, K = l2e[:3, :3], l2e[:3, 3], []
        else:
            ci = CAMERA_NAMES.index(ch)
            m = cam2ego_all[ci].double().numpy()
            rot, tr, K = m[:3, :3], m[:3, 3], K_all[ci].double().numpy().tolist()
        T["calibrated_sensor"].append({"token": token(seed, "calib", ch), "sensor_token": token(seed, "sensor", ch),
                                       "translation": tr.tolist(), "rotation": matrix_to_quaternion(rot), "camera_intrinsic": K})
    split = scene_split(cfg, scenes, explicit_scenes, val_fraction)
    class_counts = np.zeros(18, np.int64)
    frame_seconds = []
    bar = tqdm(total=scenes * frames, desc=f"synth {preset}", unit="frame", disable=not progress)
    parts = out / ".synth-parts"
    parts.mkdir(parents=True, exist_ok=True)
    part_key = {"seed": seed, "frames": frames, "preset": repr(cfg), "version": VERSION}
    done_parts: dict[int, dict] = {}  # the scenes an earlier sitting finished, read once
    for si in range(scenes):
        part = parts / f"scene-{si:04d}.json"
        if part.exists() and (done := json.loads(part.read_text()))["key"] == part_key:
            done_parts[si] = done
    todo = [si for si in range(scenes) if si not in done_parts]
    bar.update(len(done_parts) * frames)
    job = functools.partial(_synth_scene, out, cfg, seed, frames=frames, part_key=part_key)
    if workers > 1 and len(todo) > 1:
        import multiprocessing

        with multiprocessing.get_context("spawn").Pool(min(workers, len(todo)), initializer=_one_thread) as pool:
            for _ in pool.imap_unordered(job, todo):
                bar.update(frames)
    else:
        for si in todo:
            job(si, bar=bar)
    for si in range(scenes):  # the tables in scene order, however the scenes were made
        done = done_parts.get(si) or json.loads((parts / f"scene-{si:04d}.json").read_text())
        for name, rows in done["tables"].items():
            T[name].extend(rows)
        class_counts += np.asarray(done["class_counts"], np.int64)
        frame_seconds.extend(done["frame_seconds"])
    bar.close()
    (out / VERSION).mkdir(parents=True, exist_ok=True)
    for name, rows in T.items():
        (out / VERSION / f"{name}.json").write_text(json.dumps(rows, indent=0))
    (out / "splits.json").write_text(json.dumps(split, indent=1))
    freq = class_counts / class_counts.sum()
    summary = {"preset": preset, "scenes": scenes, "frames": frames, "seed": seed, "split": split,
               "seconds_per_frame": float(np.mean(frame_seconds)), "class_frequency": dict(zip(OCC3D_CLASSES, freq.tolist())),
               "digest": world_digest(out)}
    (out / "synth_summary.json").write_text(json.dumps(summary, indent=1))
    import shutil

    shutil.rmtree(parts)  # complete: the tables hold every scene
    return summary


def frame_figure(root: str | Path, out: str | Path, sample_index: int = 0, preset: str = "mini") -> Path:
    """Picture of one written frame: six images, LiDAR in BEV, GT occupancy in BEV."""
    from PIL import Image

    from radocc.vis.figures import synth_frame_figure

    root, out = Path(root), Path(out)
    tab = {n: json.loads((root / VERSION / f"{n}.json").read_text()) for n in ("sample", "sample_data", "calibrated_sensor", "scene", "sensor")}
    sample = tab["sample"][sample_index]
    scene = next(s for s in tab["scene"] if s["token"] == sample["scene_token"])
    sensors = {s["token"]: s["channel"] for s in tab["sensor"]}
    calib = {c["token"]: c for c in tab["calibrated_sensor"]}
    images, lidar = {}, None
    for sd in tab["sample_data"]:
        if sd["sample_token"] != sample["token"]:
            continue
        ch = sensors[calib[sd["calibrated_sensor_token"]]["sensor_token"]]
        if ch == "LIDAR_TOP":
            lidar = sd
        else:
            images[ch] = np.asarray(Image.open(root / sd["filename"]))
    pts = np.fromfile(root / lidar["filename"], dtype=np.float32).reshape(-1, 5)
    lab = np.fromfile(root / "lidarseg" / VERSION / f"{lidar['token']}_lidarseg.bin", dtype=np.uint8)
    raw_to_occ = {raw: occ for occ, raw in enumerate(ns.OCC3D_TO_RAW)}
    l2e = lidar_to_ego()
    p_ego = pts[:, :3] @ l2e[:3, :3].T + l2e[:3, 3]
    with np.load(root / "gts" / scene["name"] / sample["token"] / "labels.npz") as gt:
        sem, mcam = gt["semantics"], gt["mask_camera"]
    g = PRESETS[preset].grid
    synth_frame_figure(images, p_ego, np.array([raw_to_occ[r] for r in lab]), sem, mcam,
                       (g.lower[0], g.upper[0], g.lower[1], g.upper[1]), out,
                       title=f"synthetic world, {scene['name']}, sample {sample_index} ({preset} preset)")
    return out
