"""Self-checks of the synthetic world on a tiny instance (1 scene x 2 frames, mini preset)."""
import hashlib
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from radocc.classes import FREE
from radocc.data.synth import PRESETS, VERSION, synthesize
from radocc.data.synth import nuscenes_schema as ns

RAW_TO_OCC3D = {raw: occ for occ, raw in enumerate(ns.OCC3D_TO_RAW)}


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    out = tmp_path_factory.mktemp("synth")
    summary = synthesize(out, scenes=2, frames=2, seed=3, progress=False)
    from nuscenes.nuscenes import NuScenes

    return out, summary, NuScenes(version=VERSION, dataroot=str(out), verbose=False)


def _quat_to_matrix(q):
    from pyquaternion import Quaternion

    return Quaternion(q).rotation_matrix


def _frames(nusc):
    """Per keyframe and camera: lidar points (ego), their Occ3D class, camera K, ego->cam, image files."""
    out = []
    for sample in nusc.sample:
        lsd = nusc.get("sample_data", sample["data"]["LIDAR_TOP"])
        pts = np.fromfile(Path(nusc.dataroot) / lsd["filename"], dtype=np.float32).reshape(-1, 5)
        lab = np.fromfile(Path(nusc.dataroot) / nusc.get("lidarseg", [r["token"] for r in nusc.lidarseg if r["sample_data_token"] == lsd["token"]][0])["filename"], dtype=np.uint8)
        cs = nusc.get("calibrated_sensor", lsd["calibrated_sensor_token"])
        p_ego = pts[:, :3] @ _quat_to_matrix(cs["rotation"]).T + np.array(cs["translation"])
        cls = np.array([RAW_TO_OCC3D[r] for r in lab])
        out.append((sample, p_ego, cls, pts))
    return out


def _camera(nusc, sample, cam):
    sd = nusc.get("sample_data", sample["data"][cam])
    cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
    c2e = np.eye(4)
    c2e[:3, :3] = _quat_to_matrix(cs["rotation"])
    c2e[:3, 3] = cs["translation"]
    name = Path(sd["filename"]).stem
    root = Path(nusc.dataroot)
    inst = np.load(root / "instances" / cam / f"{name}.npy")
    depth = np.load(root / "depth" / cam / f"{name}.npy").astype(np.float32)
    return np.array(cs["camera_intrinsic"]), np.linalg.inv(c2e), inst, depth


def _project(p_ego, K, e2c, shape):
    pc = p_ego @ e2c[:3, :3].T + e2c[:3, 3]
    front = pc[:, 2] > 0.5
    uv = pc[:, :2] / np.where(front, pc[:, 2], 1)[:, None] * np.array([K[0, 0], K[1, 1]]) + np.array([K[0, 2], K[1, 2]])
    u, v = np.floor(uv[:, 0]).astype(int), np.floor(uv[:, 1]).astype(int)
    ok = front & (u >= 0) & (u < shape[1]) & (v >= 0) & (v < shape[0])
    return ok, u, v, pc[:, 2]


def test_nuscenes_devkit_loads_and_queries_work(world):
    out, summary, nusc = world
    assert len(nusc.scene) == 2 and len(nusc.sample) == 4
    sample = nusc.sample[0]
    assert set(sample["data"]) == {"CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT", "LIDAR_TOP"}
    path, boxes, K = nusc.get_sample_data(sample["data"]["CAM_FRONT"])
    assert Path(path).exists() and K.shape == (3, 3) and len(boxes) > 0
    lidar_path, lidar_boxes, _ = nusc.get_sample_data(sample["data"]["LIDAR_TOP"])
    assert len(lidar_boxes) == len(sample["anns"]) > 0
    ann = nusc.get("sample_annotation", sample["anns"][0])
    assert nusc.get("instance", ann["instance_token"])["nbr_annotations"] >= 1
    assert nusc.get_box(ann["token"]).wlh.shape == (3,)
    lidarseg = nusc.get("lidarseg", nusc.lidarseg[0]["token"])
    n_pts = np.fromfile(Path(out) / nusc.get("sample_data", lidarseg["sample_data_token"])["filename"], dtype=np.float32).size // 5
    assert np.fromfile(Path(out) / lidarseg["filename"], dtype=np.uint8).size == n_pts
    assert json.loads((Path(out) / "splits.json").read_text()) == {"train": ["scene-0000"], "val": ["scene-0001"]}
    # every Occ3D thing class that appears has boxes with a nuScenes category
    cats = {nusc.get("category", i["category_token"])["name"] for i in nusc.instance}
    assert cats <= set(ns.NUSCENES_CATEGORIES)


def test_lidar_points_land_on_pixels_and_voxels_of_their_own_class(world):
    out, summary, nusc = world
    grid = PRESETS["mini"].grid
    same_pixel, n_pixel, same_voxel, n_voxel, depth_ok, n_depth = 0, 0, 0, 0, 0, 0
    for sample, p_ego, cls, _ in _frames(nusc):
        scene = nusc.get("scene", sample["scene_token"])["name"]
        with np.load(Path(out) / "gts" / scene / sample["token"] / "labels.npz") as gt:
            sem = gt["semantics"]
        idx, inside = grid.voxel_index(torch.from_numpy(p_ego).float())
        idx, inside = idx.numpy(), inside.numpy()
        same_voxel += (sem[idx[inside, 0], idx[inside, 1], idx[inside, 2]] == cls[inside]).sum()
        n_voxel += inside.sum()
        for cam in ("CAM_FRONT", "CAM_BACK_LEFT", "CAM_FRONT_RIGHT"):
            K, e2c, inst, depth = _camera(nusc, sample, cam)
            ok, u, v, z = _project(p_ego, K, e2c, inst.shape)
            pix_cls = inst[v[ok], u[ok]] % 32
            same_pixel += (pix_cls == cls[ok]).sum()
            n_pixel += ok.sum()
            # depth is compared where it is defined to 0.2 m: where the depth map is locally smooth
            # (at grazing ground one 96 x 264 pixel spans metres of depth)
            pad = np.pad(depth, 1, mode="edge")
            win = np.stack([pad[1 + dy : 1 + dy + depth.shape[0], 1 + dx : 1 + dx + depth.shape[1]]
                            for dy in (-1, 0, 1) for dx in (-1, 0, 1)])
            with np.errstate(invalid="ignore"):  # sky is inf
                smooth = (win.max(0) - win.min(0)) < 0.3
            sel = smooth[v[ok], u[ok]]
            depth_ok += (np.abs(depth[v[ok], u[ok]] - z[ok]) < 0.2)[sel].sum()
            n_depth += sel.sum()
    print(f"self-check: pixel class {same_pixel / n_pixel:.4f}, voxel class {same_voxel / n_voxel:.4f}, "
          f"depth within 0.2 m {depth_ok / n_depth:.4f} ({n_pixel} projections, {n_voxel} points)")
    assert n_pixel > 1000 and n_voxel > 1000
    assert same_pixel / n_pixel >= 0.95, same_pixel / n_pixel
    assert same_voxel / n_voxel >= 0.95, same_voxel / n_voxel
    assert depth_ok / n_depth >= 0.90, depth_ok / n_depth


def test_camera_mask_is_what_camera_rays_reach(world):
    """Independent check: march (every 7th of) the camera rays through the labels in 2 cm steps."""
    from radocc.data.cameras import nuscenes_rig
    from radocc.ops import generate_rays

    out, summary, nusc = world
    cfg = PRESETS["mini"]
    grid = cfg.grid
    sample = nusc.sample[0]
    scene = nusc.get("scene", sample["scene_token"])["name"]
    with np.load(Path(out) / "gts" / scene / sample["token"] / "labels.npz") as gt:
        sem, mask_cam = gt["semantics"], gt["mask_camera"]
    K, T = nuscenes_rig(*cfg.image)
    o, d = generate_rays(K[None], T[None], *cfg.image)
    o, d = o.reshape(-1, 3).double().numpy()[::7], d.reshape(-1, 3).double().numpy()[::7]
    occ = sem != FREE
    reached = np.zeros_like(occ)
    lo, vs, shape = np.array(grid.lower), np.array(grid.voxel_size), np.array(grid.shape)
    t = np.arange(0.0, 60.0, 0.02)
    for r in range(len(o)):
        p = o[r] + t[:, None] * d[r]
        ijk = np.floor((p - lo) / vs).astype(int)
        ins = np.all((ijk >= 0) & (ijk < shape), 1)
        ijk = ijk[ins]
        hit = occ[ijk[:, 0], ijk[:, 1], ijk[:, 2]]
        stop = np.argmax(hit) + 1 if hit.any() else len(ijk)
        reached[ijk[:stop, 0], ijk[:stop, 1], ijk[:stop, 2]] = True
    # every voxel the (sub-sampled) rays reach is in the mask; the mask holds nothing unreachable
    print(f"self-check: mask_camera holds {mask_cam[reached].mean():.4f} of the voxels marched rays reach")
    assert mask_cam[reached].mean() > 0.99
    assert mask_cam.dtype == np.uint8 and set(np.unique(mask_cam)) <= {0, 1}
    assert 0.01 < mask_cam.mean() < 0.6


def test_same_seed_gives_byte_identical_files(world, tmp_path):
    out, summary, _ = world
    again = tmp_path / "again"
    synthesize(again, scenes=2, frames=2, seed=3, progress=False)

    def digest(root):
        return {str(p.relative_to(root)): hashlib.md5(p.read_bytes()).hexdigest()
                for p in sorted(Path(root).rglob("*")) if p.is_file() and p.name != "synth_summary.json"}

    a, b = digest(out), digest(again)
    assert a.keys() == b.keys() and len(a) > 50
    assert a == b
    assert json.loads((again / "synth_summary.json").read_text())["digest"] == summary["digest"]


def test_the_world_digest_is_of_the_files_and_says_which_part_changed(world, tmp_path, capsys):
    """The summary's digest is :func:`world_digest` of the files written; a changed image changes the ``samples``
    part (and ``all``) alone; ``radocc synth --check`` says so and exits 1, and leaves the files as they were;
    a later stage's files (``index.json``, segment maps) are not the world's."""
    import shutil

    from radocc.cli import main
    from radocc.data.synth.generate import WORLD_PARTS, compare_digest, world_digest

    out, summary, _ = world
    assert set(summary["digest"]) == set(WORLD_PARTS) | {"all"} and "-" not in summary["digest"].values()
    copy = tmp_path / "copy"
    shutil.copytree(out, copy)
    (copy / "index.json").write_text("{}")
    (copy / "segments-slic").mkdir()
    (copy / "segments-slic" / "x.npy").write_bytes(b"later stage")
    assert world_digest(copy) == summary["digest"]
    assert main(["synth", "--out", str(copy), "--check"]) == 0
    assert "the files are the ones its synthesis wrote" in capsys.readouterr().out
    image = sorted((copy / "samples" / "CAM_FRONT").iterdir())[0]
    image.write_bytes(image.read_bytes()[:-1] + b"\x00")
    changed = world_digest(copy)
    assert {k for k in changed if changed[k] != summary["digest"][k]} == {"samples", "all"}
    before = {q: q.read_bytes() for q in copy.rglob("*") if q.is_file()}
    assert main(["synth", "--out", str(copy), "--check"]) == 1
    assert "changed since its synthesis in samples" in capsys.readouterr().out
    assert {q: q.read_bytes() for q in copy.rglob("*") if q.is_file()} == before
    ref = {"mini": {k: v[:16] for k, v in summary["digest"].items()} | {"made": "here"}}
    assert "the same files as the reference mini world (here)" in compare_digest(summary["digest"], "mini", ref)
    line = compare_digest(changed, "mini", ref)
    assert "differs from the reference mini world (here) in samples:" in line
    assert "no reference digest" in compare_digest(changed, "study_wide", ref)


def test_reference_digests_name_every_part_of_a_preset_world():
    import re

    from radocc.data.synth.generate import REFERENCE_DIGESTS, WORLD_PARTS

    assert {"mini", "study"} <= set(REFERENCE_DIGESTS) <= set(PRESETS)
    for ref in REFERENCE_DIGESTS.values():
        assert set(ref) == set(WORLD_PARTS) | {"all", "made"}
        assert all(re.fullmatch("[0-9a-f]{16}", ref[k]) for k in set(WORLD_PARTS) | {"all"})


def test_synth_check_refuses_a_folder_that_is_not_a_world(tmp_path):
    from radocc.cli import main

    with pytest.raises(SystemExit, match="no synth_summary.json"):
        main(["synth", "--out", str(tmp_path), "--check"])
    assert list(tmp_path.iterdir()) == []


def test_interrupted_generation_resumes_to_the_same_files(world, tmp_path, monkeypatch):
    """A run killed in its second scene keeps the first (its tables in .synth-parts) and a rerun
    generates only the rest, to the same bytes as an uninterrupted run."""
    import radocc.data.synth.generate as gen

    out, _, _ = world
    again = tmp_path / "again"
    real_npz, calls = gen._deterministic_npz, []

    def dies_in_scene_1(path, **arrays):
        calls.append(path)
        if len(calls) == 3:  # scene 0 wrote 2 frames; die in scene 1's first
            raise KeyboardInterrupt
        real_npz(path, **arrays)

    monkeypatch.setattr(gen, "_deterministic_npz", dies_in_scene_1)
    with pytest.raises(KeyboardInterrupt):
        synthesize(again, scenes=2, frames=2, seed=3, progress=False)
    assert [p.name for p in (again / ".synth-parts").iterdir()] == ["scene-0000.json"]
    assert not (again / "v1.0-synth").exists()
    monkeypatch.setattr(gen, "_deterministic_npz", real_npz)
    real_world, worlds = gen.generate_world, []
    monkeypatch.setattr(gen, "generate_world", lambda *a, **k: worlds.append(1) or real_world(*a, **k))
    synthesize(again, scenes=2, frames=2, seed=3, progress=False)
    assert len(worlds) == 1  # scene 0 was not generated again
    assert not (again / ".synth-parts").exists()

    def digest(root):
        return {str(p.relative_to(root)): hashlib.md5(p.read_bytes()).hexdigest()
                for p in sorted(Path(root).rglob("*")) if p.is_file() and p.name != "synth_summary.json"}

    assert digest(out) == digest(again)


def test_study_preset_has_four_times_the_mini_training_frames():
    from radocc.data.synth import PRESETS

    mini, study = PRESETS["mini"], PRESETS["study"]
    mini_train = (mini.scenes - round(mini.scenes * 0.25)) * mini.frames
    assert (study.scenes - study.val_scenes) * study.frames >= 4 * mini_train
    assert study.grid == mini.grid and study.image == mini.image and study.val_scenes >= 2


def test_study_wide_holds_out_the_study_worlds_val_scenes_and_doubles_its_training_scenes():
    from radocc.data.synth.generate import scene_split

    study, wide = PRESETS["study"], PRESETS["study_wide"]
    s, w = scene_split(study, study.scenes), scene_split(wide, wide.scenes)
    assert w["val"] == s["val"] == ["scene-0012", "scene-0013"]
    assert set(s["train"]) < set(w["train"]) and len(w["train"]) == 2 * len(s["train"])
    assert wide.grid == study.grid and wide.image == study.image and wide.frames == study.frames
    assert wide.lidar_azimuths == study.lidar_azimuths and wide.subsamples == study.subsamples
    # an explicit scene count falls back to the last quarter, as for every preset
    assert scene_split(wide, 8, explicit_scenes=True)["val"] == ["scene-0006", "scene-0007"]


def test_a_scene_is_the_same_whatever_the_scene_count(world, tmp_path):
    """Scene i is a function of the seed and i: a world of one scene has the two-scene world's first scene, file
    for file (what lets study_wide share the study world's scenes)."""
    root = world[0]
    synthesize(tmp_path, scenes=1, frames=2, seed=3, progress=False)
    for sub in ("samples", "gts", "instances", "depth"):
        one = sorted(q.relative_to(tmp_path) for q in (tmp_path / sub).rglob("*") if q.is_file())
        assert one, sub
        for rel in one:
            assert "scene-0000" in str(rel)
            assert (tmp_path / rel).read_bytes() == (root / rel).read_bytes(), rel


def test_scenes_made_in_worker_processes_are_the_same_files(tmp_path):
    """``workers=2`` makes the scenes in two processes; every file and table is the one a single process writes
    (the summary's frame times aside)."""
    kw = dict(scenes=2, frames=1, seed=3, image=(24, 66), lidar_azimuths=90, progress=False)
    one, two = tmp_path / "one", tmp_path / "two"
    synthesize(one, **kw)
    synthesize(two, workers=2, **kw)
    files = sorted(q.relative_to(one) for q in one.rglob("*") if q.is_file())
    assert files == sorted(q.relative_to(two) for q in two.rglob("*") if q.is_file())
    assert {str(q).split("/")[0] for q in files} >= {VERSION, "samples", "gts", "instances", "depth", "maps"}
    for rel in files:
        if rel.name != "synth_summary.json":
            assert (one / rel).read_bytes() == (two / rel).read_bytes(), rel
    with pytest.raises(ValueError, match="workers"):
        synthesize(tmp_path / "bad", workers=0, **kw)
    assert not (tmp_path / "bad").exists()


def test_the_camera_size_changes_the_images_alone(tmp_path):
    """The study_hr world is the study world's scenes with larger cameras: the image size leaves the LiDAR, its
    lidarseg and the voxel semantics as they were; mask_camera, cast from the camera rays, gains voxels (here 6-9%)
    and loses a few (2-3%)."""
    from radocc.data.synth.generate import scene_split

    kw = dict(scenes=1, frames=2, seed=3, lidar_azimuths=90, progress=False)
    small, large = tmp_path / "small", tmp_path / "large"
    synthesize(small, image=(24, 66), **kw)
    synthesize(large, image=(48, 132), **kw)
    for sub in ("samples/LIDAR_TOP", "lidarseg"):
        rels = sorted(q.relative_to(small) for q in (small / sub).rglob("*") if q.is_file())
        assert rels
        for rel in rels:
            assert (small / rel).read_bytes() == (large / rel).read_bytes(), rel
    labels = sorted(small.rglob("labels.npz"))
    assert len(labels) == 2
    for f in labels:
        with np.load(f) as a, np.load(large / f.relative_to(small)) as b:
            np.testing.assert_array_equal(a["semantics"], b["semantics"])
            np.testing.assert_array_equal(a["mask_lidar"], b["mask_lidar"])
            cam_a, cam_b = a["mask_camera"].astype(bool), b["mask_camera"].astype(bool)
            assert cam_b.sum() > cam_a.sum() and (cam_a & ~cam_b).sum() < 0.05 * cam_a.sum()  # 4x the rays: more seen
    image = next((large / "samples" / "CAM_FRONT").iterdir())
    from PIL import Image

    assert Image.open(image).size == (132, 48)
    study, hr = PRESETS["study"], PRESETS["study_hr"]
    assert hr.image == (192, 528) and hr.image[0] == 2 * study.image[0] and hr.image[1] == 2 * study.image[1]
    import dataclasses

    assert hr == dataclasses.replace(study, image=hr.image)
    assert scene_split(hr, hr.scenes) == scene_split(study, study.scenes)


def test_class_frequencies_look_like_a_street(world):
    _, summary, _ = world
    f = summary["class_frequency"]
    assert f["free"] > 0.6
    solids = {k: v for k, v in f.items() if k != "free"}
    top = sorted(solids, key=solids.get, reverse=True)[:4]
    assert {"driveable_surface", "manmade"} <= set(top)
    assert f["pedestrian"] < f["car"] < f["driveable_surface"]


@pytest.mark.slow
def test_occ3d_preset_matches_the_real_label_file_format(occ3d_sample, tmp_path):
    synthesize(tmp_path, scenes=1, frames=1, seed=0, preset="occ3d", image=(36, 64), lidar_azimuths=180, progress=False)
    files = list((tmp_path / "gts").rglob("labels.npz"))
    assert len(files) == 1
    with np.load(files[0]) as ours:
        assert sorted(ours.files) == sorted(occ3d_sample)
        for k in ours.files:
            assert ours[k].dtype == occ3d_sample[k].dtype and ours[k].shape == occ3d_sample[k].shape, k
