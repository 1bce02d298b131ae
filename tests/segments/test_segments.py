import numpy as np
import pytest
import torch

from radocc.commands.segments import precompute
from radocc.segments import (
    SamSegmenter,
    instance_segments,
    load_segment_map,
    masks_to_segment_map,
    save_segment_map,
    slic_segments,
    warp_segment_map,
)


def test_small_masks_are_drawn_over_large_ones():
    big = np.zeros((6, 6), bool)
    big[:, :] = True
    small = np.zeros((6, 6), bool)
    small[1:3, 1:3] = True
    mid = np.zeros((6, 6), bool)
    mid[0:4, 0:4] = True
    seg = masks_to_segment_map([small, big, mid])
    assert seg[1, 1] == 0 and seg[0, 0] == 2 and seg[5, 5] == 1
    assert masks_to_segment_map([], shape=(2, 3)).tolist() == [[-1, -1, -1], [-1, -1, -1]]


def test_instance_maps_renumbered_background_minus_one():
    inst = np.array([[0, 7, 7], [3, 0, 9]])
    assert instance_segments(inst).tolist() == [[-1, 1, 1], [0, -1, 2]]


def test_warp_identity_flip_and_scale_nearest():
    seg = torch.arange(12).view(3, 4)
    assert torch.equal(warp_segment_map(seg, torch.eye(3), (3, 4)), seg)
    flip = torch.tensor([[-1.0, 0, 4], [0, 1, 0], [0, 0, 1]])
    assert torch.equal(warp_segment_map(seg, flip, (3, 4)), seg.flip(1))
    up = torch.diag(torch.tensor([2.0, 2.0, 1.0]))
    out = warp_segment_map(seg, up, (6, 8))
    assert torch.equal(out, seg.repeat_interleave(2, 0).repeat_interleave(2, 1))
    shift = torch.tensor([[1.0, 0, 2], [0, 1, 0], [0, 0, 1]])  # content moves right by 2 px
    out = warp_segment_map(seg, shift, (3, 4))
    assert (out[:, :2] == -1).all() and torch.equal(out[:, 2:], seg[:, :2])


def test_slic_gives_about_the_asked_number_of_segments():
    rng = np.random.default_rng(0)
    img = np.zeros((64, 96, 3), np.uint8)
    img[:, :48] = (200, 30, 30)
    img[:, 48:] = (30, 30, 200)
    img = np.clip(img + rng.integers(0, 10, img.shape), 0, 255).astype(np.uint8)
    seg = slic_segments(img, n_segments=24, sigma=0.0)
    assert seg.shape == (64, 96) and seg.dtype == np.int32 and seg.min() == 0
    assert 8 <= len(np.unique(seg)) <= 40
    # superpixels follow the colour edge
    for s in np.unique(seg):
        cols = np.nonzero(seg == s)[1]
        assert max((cols < 48).mean(), (cols >= 48).mean()) > 0.95


def test_segment_map_files_and_precompute_is_resumable(tmp_path):
    from PIL import Image

    images = tmp_path / "images" / "CAM_FRONT"
    images.mkdir(parents=True)
    for i in range(2):
        Image.fromarray(np.full((20, 30, 3), 60 * (i + 1), np.uint8)).save(images / f"{i}.png")
    (images / "broken.jpg").write_bytes(b"not a jpeg")
    out = tmp_path / "seg"
    calls = []

    def fn(img):
        calls.append(img.shape)
        return slic_segments(img, n_segments=4)

    stats = precompute(tmp_path / "images", out, fn, progress=False)
    assert stats["written"] == 2 and stats["skipped"] == 0
    assert len(stats["failed"]) == 1 and "broken.jpg" in stats["failed"][0][0] and "does not decode" in stats["failed"][0][1]
    seg = load_segment_map(out / "CAM_FRONT" / "0.npy", shape=(20, 30))
    assert seg.dtype == np.int32
    again = precompute(tmp_path / "images", out, fn, progress=False)
    assert again["written"] == 0 and again["skipped"] == 2 and len(calls) == 2
    with pytest.raises(ValueError, match="segment map is"):
        load_segment_map(out / "CAM_FRONT" / "0.npy", shape=(10, 10))
    (out / "bad.npy").write_bytes(b"\x93NUMPY garbage")
    with pytest.raises(ValueError, match="not a readable"):
        load_segment_map(out / "bad.npy")
    save_segment_map(out / "f.npy", np.zeros((2, 2), np.float32))
    assert load_segment_map(out / "f.npy").dtype == np.int32


def test_sam_needs_a_checkpoint_path(tmp_path):
    with pytest.raises(FileNotFoundError, match="SAM checkpoint not found"):
        SamSegmenter(tmp_path / "missing.pth")


def _tiny_sam(img_size: int = 64, dim: int = 32):
    """A randomly initialised SAM of segment-anything's own modules (the ones its vit_b is made of), at
    img_size 64 and width 32: the registry's vit_b runs its encoder at 1024 x 1024, ~45 s a call here."""
    from segment_anything.modeling import ImageEncoderViT, MaskDecoder, PromptEncoder, Sam, TwoWayTransformer

    enc = ImageEncoderViT(img_size=img_size, patch_size=16, embed_dim=dim, depth=2, num_heads=2, out_chans=dim,
                          use_rel_pos=True, window_size=2, global_attn_indexes=(1,))
    prompt = PromptEncoder(embed_dim=dim, image_embedding_size=(img_size // 16, img_size // 16),
                           input_image_size=(img_size, img_size), mask_in_chans=8)
    dec = MaskDecoder(transformer_dim=dim, transformer=TwoWayTransformer(depth=2, embedding_dim=dim, num_heads=2, mlp_dim=64),
                      iou_head_hidden_dim=32)
    return Sam(enc, prompt, dec, pixel_mean=[123.675, 116.28, 103.53], pixel_std=[58.395, 57.12, 57.375])


def test_sam_random_model_on_a_small_image():
    torch.manual_seed(0)
    seg = SamSegmenter.from_model(_tiny_sam(), points_per_side=2, pred_iou_thresh=0.0, stability_score_thresh=0.0,
                                  box_nms_thresh=1.0, points_per_batch=4)
    rng = np.random.default_rng(0)
    img = rng.integers(0, 255, (48, 64, 3), dtype=np.uint8)
    out = seg(img)
    assert out.shape == (48, 64) and out.dtype == np.int32
    assert out.min() >= -1 and out.max() < 4 * 3  # at most 3 masks per point, 4 points
    assert (out >= 0).any()  # with every threshold at 0, some mask is kept
    with pytest.raises(ValueError, match="uint8"):
        seg(img.astype(np.float32))


def test_sam_checkpoint_of_another_model_type_is_refused(tmp_path):
    ckpt = tmp_path / "tiny.pth"
    torch.save(_tiny_sam().state_dict(), ckpt)
    with pytest.raises(ValueError, match=r"tiny.pth: does not load as SAM vit_b \(RuntimeError"):
        SamSegmenter(ckpt, model_type="vit_b")
    with pytest.raises(ValueError, match="model_type must be one of"):
        SamSegmenter(ckpt, model_type="vit_s")
