"""Bad input: every case gets one clear message naming the file, field or tensor and what was expected.

Each case corrupts one thing in a copy of a tiny synthetic world (or hands a public function one bad
argument) and asserts the message. The README's hardening table lists the same cases.
"""
import dataclasses
import json
import re
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from radocc.data.dataset import DataConfig, OccDataset
from radocc.data.index import load_index
from radocc.data.synth import PRESETS

GRID = PRESETS["mini"].grid


@pytest.fixture(scope="module")
def world(make_world):
    return make_world("bad_world", seed=21)


def _first(world):
    idx = load_index(world / "index.json")
    return idx, idx["splits"]["train"][0]


def _load_sample(world, idx, segments=None):
    cfg = DataConfig(grid=GRID, input_size=(32, 88), lidar=True, segments=segments)
    return OccDataset(idx, "train", cfg)[0]


def _corrupt(world, tmp_path, key_path, writer):
    """Point the first training sample's file ``key_path`` at a corrupted copy in tmp_path."""
    idx, rec = _first(world)
    idx = json.loads(json.dumps(idx))
    rec = idx["splits"]["train"][0]
    node, key = rec, key_path[-1]
    for k in key_path[:-1]:
        node = node[k]
    root = Path(idx["occ3d_root"] if key == "occ3d" else idx["dataroot"])
    src = root / node[key]
    dst = tmp_path / Path(node[key]).name
    shutil.copyfile(src, dst)
    writer(dst)
    node[key] = str(dst)  # absolute: pathlib's root / dst is dst
    return idx, dst


def _rewrite_npz(**changes):
    def w(path):
        with np.load(path) as d:
            data = {k: d[k] for k in d.files}
        for k, v in changes.items():
            if v is None:
                data.pop(k)
            else:
                data[k] = v(data[k]) if callable(v) else v
        np.savez_compressed(path, **data)
    return w


LABEL_CASES = {
    "truncated labels.npz": (lambda p: p.write_bytes(p.read_bytes()[:100]), "not a readable .npz"),
    "labels.npz without mask_camera": (_rewrite_npz(mask_camera=None), "missing 'mask_camera'"),
    "label 20 in semantics": (_rewrite_npz(semantics=lambda a: np.where(a == 0, 20, a).astype(np.uint8)),
                              "'semantics' has label 20, expected 0..17"),
    "mask_camera of the wrong shape": (_rewrite_npz(mask_camera=lambda a: a[:, :, :4]), "'mask_camera' has shape (100, 100, 4)"),
    "mask_lidar as float32": (_rewrite_npz(mask_lidar=lambda a: a.astype(np.float32)), "'mask_lidar' has dtype float32, expected uint8"),
    "mask_camera with value 2": (_rewrite_npz(mask_camera=lambda a: (a * 2).astype(np.uint8)), "'mask_camera' must be 0/1"),
}


@pytest.mark.parametrize("case", sorted(LABEL_CASES))
def test_bad_label_files(world, tmp_path, case):
    writer, msg = LABEL_CASES[case]
    idx, dst = _corrupt(world, tmp_path, ["occ3d"], writer)
    with pytest.raises(ValueError, match=re.escape(msg)) as err:
        _load_sample(world, idx)
    assert str(dst) in str(err.value)  # the message names the file


def _points(transform):
    def w(path):
        pts = np.fromfile(path, dtype=np.float32).reshape(-1, 5)
        transform(pts, path)
    return w


POINT_CASES = {
    ".pcd.bin of the wrong length": (lambda p: p.write_bytes(p.read_bytes()[:-6]), "is not a whole number of 5-float points"),
    "NaN in LiDAR points": (_points(lambda a, p: (a.__setitem__((3, 0), np.nan), a.tofile(p))), "LiDAR points contain NaN or inf"),
    "empty point cloud": (lambda p: p.write_bytes(b""), "empty point cloud (0 points)"),
}


@pytest.mark.parametrize("case", sorted(POINT_CASES))
def test_bad_point_clouds(world, tmp_path, case):
    writer, msg = POINT_CASES[case]
    idx, dst = _corrupt(world, tmp_path, ["lidar", "file"], writer)
    with pytest.raises(ValueError, match=re.escape(msg)) as err:
        _load_sample(world, idx)
    assert str(dst) in str(err.value)


def test_lidarseg_of_the_wrong_length_and_label(world, tmp_path):
    idx, dst = _corrupt(world, tmp_path, ["lidarseg"], lambda p: p.write_bytes(p.read_bytes()[:-3]))
    with pytest.raises(ValueError, match=r"labels for \d+ points"):
        _load_sample(world, idx)
    idx, dst = _corrupt(world, tmp_path, ["lidarseg"], lambda p: p.write_bytes(b"\x28" * len(p.read_bytes())))
    with pytest.raises(ValueError, match="raw lidarseg label 40 outside 0..31"):
        _load_sample(world, idx)


def test_images_that_do_not_decode_or_are_missing(world, tmp_path):
    idx, dst = _corrupt(world, tmp_path, ["cams", "CAM_BACK", "file"], lambda p: p.write_bytes(b"not a jpeg at all"))
    with pytest.raises(ValueError, match="image does not decode") as err:
        _load_sample(world, idx)
    assert str(dst) in str(err.value)
    dst.unlink()
    with pytest.raises(FileNotFoundError, match="image not found"):
        _load_sample(world, idx)


def test_segment_map_of_the_wrong_size(world, tmp_path):
    from radocc.segments.maps import save_segment_map

    idx, rec = _first(world)
    seg_root = tmp_path / "segs"
    for cam, c in rec["cams"].items():
        save_segment_map(seg_root / cam / f"{Path(c['file']).stem}.npy", np.zeros((c["height"], c["width"]), np.int32))
    _load_sample(world, idx, segments=str(seg_root))  # right size: loads
    cam = "CAM_FRONT"
    save_segment_map(seg_root / cam / f"{Path(rec['cams'][cam]['file']).stem}.npy", np.zeros((10, 10), np.int32))
    with pytest.raises(ValueError, match=r"segment map is \(10, 10\), the image is \(96, 264\)"):
        _load_sample(world, idx, segments=str(seg_root))


def test_camera_matrices_singular_misshaped_or_not_finite():
    from radocc.ops import generate_rays

    K = torch.eye(3)[None, None]
    E = torch.eye(4)[None, None]
    with pytest.raises(ValueError, match="K is singular"):
        generate_rays(torch.zeros(1, 1, 3, 3), E, 4, 4)
    with pytest.raises(ValueError, match="cam2ego must be"):
        generate_rays(K, torch.eye(3)[None, None], 4, 4)
    bad = K.clone()
    bad[0, 0, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        generate_rays(bad, E, 4, 4)


def test_configs_with_unknown_mistyped_or_unparsable_fields(tmp_path):
    from radocc.models import load_config

    cases = {"[student]\nbackbon = 'resnet18'\n": r"student: unknown field\(s\) \['backbon'\]",
             "[train]\nmax_steps = 'ten'\n": "train.max_steps: expected an integer, got 'ten'",
             "[train]\nlr = true\n": "train.lr: expected a number, got True",
             "[grid]\nvoxel_size = [0.4, 0.4]\n": "grid.voxel_size: expected a list of 3 numbers",
             "[train\n": "not valid TOML"}
    for i, (text, msg) in enumerate(cases.items()):
        p = tmp_path / f"c{i}.toml"
        p.write_text(text)
        with pytest.raises(ValueError, match=msg) as err:
            load_config(p)
        assert str(p) in str(err.value)
    with pytest.raises(FileNotFoundError, match="config not found"):
        load_config(tmp_path / "nope.toml")


def _student_ckpt(tmp_path, cfg=None, name="s.ckpt"):
    from radocc.engine.module import OccupancyModule
    from radocc.models import load_config

    cfg = cfg or load_config("tiny")
    cfg = dataclasses.replace(cfg, student=dataclasses.replace(cfg.student, image_size=(32, 88)))
    m = OccupancyModule(cfg, "baseline")
    path = tmp_path / name
    torch.save({"state_dict": m.state_dict(), "hyper_parameters": dict(m.hparams), "global_step": 0}, path)
    return path, cfg


def test_checkpoints_unsafe_foreign_or_of_another_class_count(tmp_path):
    from radocc.engine.run import build_model, load_checkpoint

    class Evil:
        def __reduce__(self):
            return (print, ("executed!",))

    evil = tmp_path / "evil.ckpt"
    torch.save({"x": Evil()}, evil)
    with pytest.raises(ValueError, match="refused: not loadable with weights_only=True"):
        load_checkpoint(evil)
    foreign = tmp_path / "foreign.ckpt"
    torch.save({"state_dict": {}}, foreign)
    with pytest.raises(ValueError, match="not a radocc checkpoint"):
        load_checkpoint(foreign)
    with pytest.raises(FileNotFoundError, match="checkpoint not found"):
        load_checkpoint(tmp_path / "none.ckpt")
    path, cfg = _student_ckpt(tmp_path)
    ccfg, stage, state = load_checkpoint(path)
    other = dataclasses.replace(ccfg, student=dataclasses.replace(ccfg.student, num_classes=17))
    with pytest.raises(ValueError, match=r"(?s)does not fit the baseline model of its config \(17 classes.*shape mismatch:.*"
                                         r"checkpoint \(18, .*\) vs model \(17, "):
        build_model(other, stage, state, where=str(path))
    state.pop(next(iter(state)))
    with pytest.raises(ValueError, match="1 missing"):
        build_model(ccfg, stage, state)


def test_teacher_checkpoint_checked_before_stage_two(world, tmp_path):
    from radocc.engine.run import train

    path, cfg = _student_ckpt(tmp_path)
    with pytest.raises(ValueError, match="is a 'baseline' checkpoint, not a teacher"):
        train(cfg, str(world / "index.json"), "distill", tmp_path / "run", teacher_ckpt=str(path), progress=False)
    with pytest.raises(ValueError, match="needs --teacher"):
        train(cfg, str(world / "index.json"), "distill", tmp_path / "run", progress=False)


def test_index_missing_corrupt_or_without_the_split(world, tmp_path):
    with pytest.raises(FileNotFoundError, match="index not found"):
        load_index(tmp_path / "none.json")
    bad = tmp_path / "bad.json"
    bad.write_text("{ not json")
    with pytest.raises(ValueError, match="not a radocc index"):
        load_index(bad)
    assert load_index(world) == load_index(world / "index.json")  # a world folder means its index.json
    with pytest.raises(FileNotFoundError, match="a folder without index.json"):
        load_index(tmp_path)
    cfg = DataConfig(grid=GRID, input_size=(32, 88))
    with pytest.raises(ValueError, match=r"split 'tset' not in the index \(has \['train', 'val'\]\)"):
        OccDataset(str(world / "index.json"), "tset", cfg)


def test_predictions_and_masks_of_the_wrong_shape_or_range():
    from radocc.metrics import OccupancyMetric

    m = OccupancyMetric()
    with pytest.raises(ValueError, match="labels must be in 0..17"):
        m.update(torch.full((1, 4, 4, 2), 18), torch.zeros(1, 4, 4, 2, dtype=torch.long), None)
    with pytest.raises(ValueError, match="differ in shape"):
        m.update(torch.zeros(1, 4, 4, 2, dtype=torch.long), torch.zeros(1, 4, 4, 3, dtype=torch.long), None)


def test_a_data_set_with_bad_samples_is_reported_whole_and_never_trained_on_silently(world, tmp_path):
    from radocc.engine.run import train
    from radocc.models import load_config

    idx = json.loads((world / "index.json").read_text())
    recs = idx["splits"]["train"]
    assert len(recs) >= 2
    bad0 = tmp_path / "trunc.npz"
    bad0.write_bytes(b"PK\x03\x04 truncated")
    recs[0]["occ3d"] = str(bad0)
    recs[1]["lidar"]["file"] = str(tmp_path / "missing.pcd.bin")
    bad_index = tmp_path / "index.json"
    bad_index.write_text(json.dumps(idx))
    cfg = load_config("tiny")
    cfg = dataclasses.replace(cfg, student=dataclasses.replace(cfg.student, image_size=(32, 88)),
                              train=dataclasses.replace(cfg.train, max_steps=1, workers=0))
    with pytest.raises(ValueError) as err:
        train(cfg, str(bad_index), "baseline", tmp_path / "run", progress=False)
    msg = str(err.value)
    assert f"2 of {len(recs)} training samples are bad; nothing was trained" in msg
    assert f"{recs[0]['token']}: {bad0}: not a readable .npz" in msg and "missing.pcd.bin: LiDAR file not found" in msg
    assert not (tmp_path / "run" / "last.ckpt").exists()
    if len(recs) > 2:
        skip = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, skip_bad_samples=True))
        assert train(skip, str(bad_index), "baseline", tmp_path / "run", progress=False).exists()


def test_cli_reports_errors_in_one_line_with_exit_code_2(tmp_path, capsys):
    from radocc.cli import main

    assert main(["eval", "--ckpt", str(tmp_path / "none.ckpt"), "--data", str(tmp_path / "i.json")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("radocc eval: error: ") and "checkpoint not found" in err and "Traceback" not in err


def test_study_refuses_a_teacher_that_is_not_there_before_writing_anything(tmp_path):
    # `radocc ablate` trains a teacher at a --teacher path that holds none; `radocc study --teacher` is
    # for a trained one, so a typo must not start a new teacher (nor a world) in OUT
    from radocc.cli import main

    out = tmp_path / "out"
    with pytest.raises(SystemExit, match="--teacher .*missing.ckpt: no such checkpoint"):
        main(["study", "--out", str(out), "--config", "study_hr", "--variants", "prob_kd", "--seeds", "0",
              "--teacher", str(tmp_path / "missing.ckpt")])
    assert not out.exists()
