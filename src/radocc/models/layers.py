"""Backbones, neck and occupancy decoders."""
from __future__ import annotations

from pathlib import Path

import torch
import torch.nn as nn
import torch.nn.functional as F
from torch import Tensor


def read_state_dict(path: str | Path, what: str) -> dict[str, Tensor]:
    """The tensors of a local weights file: a ``.safetensors`` file (timm's Hugging Face format) or a
    ``torch.save`` file (:func:`load_checkpoint_file`), unwrapped by :func:`unwrap_state_dict`.
    Nothing is downloaded."""
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"{what} weights not found: {p} (radocc downloads nothing; pass a local .pth or .safetensors)")
    if p.suffix == ".safetensors":
        from safetensors.torch import load_file

        return load_file(str(p))
    return unwrap_state_dict(load_checkpoint_file(p), p, what)


def unwrap_state_dict(obj, path: str | Path, what: str) -> dict[str, Tensor]:
    """The state dict inside a loaded weights file: under its ``state_dict`` / ``model`` entry (mmdet, timm
    and Lightning checkpoints) or the file itself; refused if it is not a dict."""
    for key in ("state_dict", "model"):
        if isinstance(obj, dict) and isinstance(obj.get(key), dict):
            obj = obj[key]
    if not isinstance(obj, dict):
        raise ValueError(f"{path}: holds a {type(obj).__name__}, not a state dict of {what} weights")
    return obj


def load_weights(module: nn.Module, path: str | None, what: str, unused: tuple[str, ...] = (), filter_fn=None) -> None:
    """Load backbone weights from a local file into ``module``, strictly: every key of the module must
    be in the file with its shape (BatchNorm's ``num_batches_tracked`` may be absent, as in
    torchvision's ImageNet files), and the file may hold other keys only under the ``unused`` prefixes
    (the classifier the backbone does not use); otherwise refused, listing the first differing keys and
    shapes. ``filter_fn(state, module)`` converts a checkpoint first (timm's, for Swin)."""
    if path is None:
        return
    state = read_state_dict(path, what)
    if filter_fn is not None:
        state = filter_fn(state, module)
    state = {k: v for k, v in state.items() if not k.startswith(unused)}  # startswith(()) is False: all kept
    own = {k: v for k, v in module.state_dict().items() if not k.startswith(unused)}
    own_check = {k: v for k, v in own.items() if not (k.endswith("num_batches_tracked") and k not in state)}
    parts = state_mismatches(own_check, state, name=what)
    if parts:
        raise ValueError(f"{path}: does not fit the {what} backbone:\n  " + "\n  ".join(parts))
    module.load_state_dict(state, strict=False)  # strict above; False only lets num_batches_tracked keep its own


def load_checkpoint_file(path: str | Path, missing_hint: str = "") -> dict:
    """A checkpoint file loaded with ``weights_only=True`` (radocc never unpickles arbitrary objects);
    a clear error if it is absent or needs unpickling."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: checkpoint not found{missing_hint}")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:
        raise ValueError(f"{path}: refused: not loadable with weights_only=True ({type(err).__name__}); "
                         f"radocc never unpickles arbitrary objects") from err


def state_mismatches(own: dict, state: dict, name: str = "model", limit: int = 8) -> list[str]:
    """What keeps ``state`` from loading into a module whose state dict is ``own``: one text per kind
    (missing, unexpected, shape mismatch), each listing up to ``limit`` keys; empty when it fits key
    for key and shape for shape."""
    missing = [k for k in own if k not in state]
    unexpected = [k for k in state if k not in own]
    shapes = [f"{k}: checkpoint {tuple(state[k].shape)} vs {name} {tuple(own[k].shape)}" for k in own
              if k in state and tuple(state[k].shape) != tuple(own[k].shape)]
    parts = []
    for label, items in (("missing", missing), ("unexpected", unexpected), ("shape mismatch", shapes)):
        if items:
            more = f" (+{len(items) - limit} more)" if len(items) > limit else ""
            parts.append(f"{len(items)} {label}:\n    " + "\n    ".join(items[:limit]) + more)
    return parts


class ImageBackbone(nn.Module):
    """Stride-16 and stride-32 features (C4, C5) from a torchvision ResNet, a timm Swin or a timm
    convolutional net with five stages (``regnet*``: RegNetX/Y, whose stage widths suit CPU steps); with
    ``c3=True`` the stride-8 C3 first. ``forward`` returns the tuple, finest first.

    ``frozen_stages`` (ResNet only, mmdet's meaning): -1 trains everything; k >= 0 freezes the stem
    (conv1 + bn1) and ``layer1`` .. ``layerk``: no gradient, batch norms kept in eval mode, so their
    backward pass is never run. ``channels_last`` (ResNet and RegNet): its weights and its input in the
    NHWC memory format, and so its features."""

    def __init__(self, name: str, weights: str | None = None, image_size: tuple[int, int] = (256, 704),
                 c3: bool = False, frozen_stages: int = -1, channels_last: bool = False) -> None:
        super().__init__()
        self.with_c3 = c3
        if channels_last and not name.startswith(("resnet", "regnet")):
            raise ValueError(f"[student] channels_last is implemented for ResNet and RegNet backbones, not {name!r}")
        self.channels_last = channels_last
        if not -1 <= frozen_stages <= 4:
            raise ValueError(f"[student] frozen_stages must be in -1..4, got {frozen_stages}")
        if frozen_stages >= 0 and not name.startswith("resnet"):
            raise ValueError(f"[student] frozen_stages is implemented for ResNet backbones, not {name!r}")
        self.frozen: list[nn.Module] = []
        if name.startswith("resnet"):
            import torchvision

            net = getattr(torchvision.models, name)(weights=None)
            load_weights(net, weights, name, unused=("fc.",))
            self.stem = nn.Sequential(net.conv1, net.bn1, net.relu, net.maxpool, net.layer1, net.layer2)
            self.c4, self.c5 = net.layer3, net.layer4
            ch = [m.conv3.out_channels if hasattr(m, "conv3") else m.conv2.out_channels
                  for m in (net.layer2[-1], net.layer3[-1], net.layer4[-1])]
            self.kind, self.out_channels = "resnet", ch if c3 else ch[1:]
            last = net.layer1[-1]
            self.c2_channels = last.conv3.out_channels if hasattr(last, "conv3") else last.conv2.out_channels
            stages = [nn.ModuleList([net.conv1, net.bn1]), net.layer1, net.layer2, net.layer3, net.layer4]
            self.frozen = stages[: frozen_stages + 1]
            for m in self.frozen:
                m.requires_grad_(False)
        elif name.startswith("swin"):
            import timm

            net = timm.create_model(name, pretrained=False, features_only=True, out_indices=(1, 2, 3) if c3 else (2, 3),
                                    img_size=tuple(image_size))
            if weights is not None:
                _load_timm_features(net, name, weights, tuple(image_size))
            self.net, self.kind = net, "swin"
            self.out_channels = list(net.feature_info.channels())
            self.c2_channels = None
        elif name.startswith("regnet"):
            import timm

            if name not in timm.list_models("regnet*"):
                raise ValueError(f"unknown backbone {name!r}: timm has no such RegNet (e.g. regnetx_004, regnety_002)")
            full = timm.create_model(name, pretrained=False)
            load_weights(full, weights, name, unused=("head.",))
            # strides 4, 8, 16, 32 (s1 .. s4); its module names are the full model's, so the weights copy over
            net = timm.create_model(name, pretrained=False, features_only=True, out_indices=(1, 2, 3, 4))
            net.load_state_dict({k: v for k, v in full.state_dict().items() if not k.startswith("head.")})
            self.net, self.kind = net, "timm_cnn"
            ch = list(net.feature_info.channels())
            self.out_channels, self.c2_channels = (ch[1:] if c3 else ch[2:]), ch[0]
        else:
            raise ValueError(f"unknown backbone {name!r} (torchvision resnet*, timm regnet* or timm swin*)")
        if channels_last:  # ResNet or RegNet (refused above for the others)
            self.to(memory_format=torch.channels_last)

    @classmethod
    def for_student(cls, s, frozen: bool = True) -> "ImageBackbone":
        """The backbone a ``[student]`` table describes (C3 with the stride-8 neck); ``frozen=False``
        trains every stage whatever ``frozen_stages`` says (a teacher's camera branch, pretraining)."""
        return cls(s.backbone, s.backbone_weights, tuple(s.image_size), c3=s.neck_stride == 8,
                   frozen_stages=s.frozen_stages if frozen else -1, channels_last=s.channels_last)

    def train(self, mode: bool = True) -> "ImageBackbone":
        super().train(mode)
        for m in self.frozen:  # frozen stages keep their batch-norm statistics
            m.eval()
        return self

    def forward(self, x: Tensor, with_c2: bool = False) -> tuple[Tensor, ...]:
        """The features, finest first; ``with_c2`` (ResNet only): ``layer1``'s stride-4 C2 before them."""
        if self.channels_last:  # ResNet or RegNet
            x = x.contiguous(memory_format=torch.channels_last)
        if self.kind == "resnet":
            c2 = self.stem[:5](x)  # conv1, bn1, relu, maxpool, layer1
            c3 = self.stem[5](c2)
            c4 = self.c4(c3)
            out = (c3, c4, self.c5(c4)) if self.with_c3 else (c4, self.c5(c4))
            return (c2, *out) if with_c2 else out
        if self.kind == "timm_cnn":
            c2, *out = self.net(x)
            out = out if self.with_c3 else out[1:]
            return (c2, *out) if with_c2 else tuple(out)
        if with_c2:
            raise ValueError("C2 features are implemented for ResNet and RegNet backbones")
        return tuple(f.permute(0, 3, 1, 2).contiguous() for f in self.net(x))  # timm swin is NHWC


def _load_timm_features(net: nn.Module, name: str, weights: str, image_size: tuple[int, int]) -> None:
    """Swin ImageNet weights (timm's or Microsoft's layout) into timm's ``features_only`` net: loaded
    strictly into the whole model first, through timm's own checkpoint converter (which also resizes the
    patch embedding and relative-position tables), then copied into the features net, whose module
    names flatten ``layers.N`` into ``layers_N``."""
    import timm
    from timm.models.swin_transformer import checkpoint_filter_fn

    full = timm.create_model(name, pretrained=False, img_size=image_size)
    load_weights(full, weights, name, unused=("head.",), filter_fn=checkpoint_filter_fn)
    source = full.state_dict()
    mapped = {}
    for key in net.state_dict():
        first, _, rest = key.partition(".")
        mapped[key] = source[key] if key in source else source[first.replace("_", ".", 1) + "." + rest]
    net.load_state_dict(mapped)


class FPNNeck(nn.Module):
    """BEVDet's CustomFPN: stride-32 upsampled onto stride-16, fused to ``out_channels``; given three
    inputs (C3, C4, C5) the fused stride-16 map is upsampled once more onto C3 (stride 8). ``channels_last``:
    its weights in the NHWC memory format (for NHWC inputs); its output is NCHW-contiguous either way."""

    def __init__(self, in_channels: list[int], out_channels: int, channels_last: bool = False) -> None:
        super().__init__()
        if len(in_channels) not in (2, 3):
            raise ValueError(f"FPNNeck takes (C4, C5) or (C3, C4, C5), got {len(in_channels)} inputs")
        if len(in_channels) == 3:
            self.lat3 = nn.Conv2d(in_channels[0], out_channels, 1)
        self.lat4 = nn.Conv2d(in_channels[-2], out_channels, 1)
        self.lat5 = nn.Conv2d(in_channels[-1], out_channels, 1)
        self.out = nn.Sequential(nn.Conv2d(out_channels, out_channels, 3, padding=1), nn.BatchNorm2d(out_channels), nn.ReLU(inplace=True))
        if channels_last:
            self.to(memory_format=torch.channels_last)

    def forward(self, *feats: Tensor) -> Tensor:
        c4, c5 = feats[-2:]
        x = self.lat4(c4) + F.interpolate(self.lat5(c5), size=c4.shape[-2:], mode="bilinear", align_corners=False)
        if len(feats) == 3:
            x = self.lat3(feats[0]) + F.interpolate(x, size=feats[0].shape[-2:], mode="bilinear", align_corners=False)
        return self.out(x).contiguous()


def conv3d_block(cin: int, cout: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv3d(cin, cout, 3, padding=1, bias=False), nn.BatchNorm3d(cout), nn.ReLU(inplace=True))


class SSCDecoder(nn.Module):
    """The paper's SSC-style decoder: 3D conv blocks whose outputs are concatenated, then a linear
    (1x1x1) projection to C + 1 classes."""

    def __init__(self, in_channels: int, channels: int, blocks: int, num_classes: int) -> None:
        super().__init__()
        self.blocks = nn.ModuleList([conv3d_block(in_channels if i == 0 else channels, channels) for i in range(blocks)])
        self.head = nn.Conv3d(channels * blocks, num_classes, 1)

    def forward(self, x: Tensor) -> Tensor:
        outs = []
        for b in self.blocks:
            x = b(x)
            outs.append(x)
        return self.head(torch.cat(outs, 1))


class BEVDecoder(nn.Module):
    """FlashOcc-style: fold height into channels, 2D convs, then channel-to-height."""

    def __init__(self, in_channels: int, channels: int, blocks: int, num_classes: int, height: int) -> None:
        super().__init__()
        layers, c = [], in_channels * height
        for _ in range(blocks):
            layers += [nn.Conv2d(c, channels * 4, 3, padding=1, bias=False), nn.BatchNorm2d(channels * 4), nn.ReLU(inplace=True)]
            c = channels * 4
        self.convs = nn.Sequential(*layers)
        self.head = nn.Conv2d(c, num_classes * height, 1)
        self.num_classes, self.height = num_classes, height

    def forward(self, x: Tensor) -> Tensor:
        b, c, X, Y, Z = x.shape
        y = self.head(self.convs(x.permute(0, 1, 4, 2, 3).reshape(b, c * Z, X, Y)))
        return y.view(b, self.num_classes, Z, X, Y).permute(0, 1, 3, 4, 2).contiguous()


class BEVUNetDecoder(nn.Module):
    """A BEVDet / FlashOcc-style BEV encoder: height folded into channels, a 2D trunk at strides 1, 2
    and 4 (two 3x3 convs at each), FPN-LSS-style upsampling with skip connections back to stride 1,
    then channel-to-height. Its receptive field spans ~40 voxels where ``ssc``'s four 3x3x3 convs
    span 9, and on a CPU its 2D convs cost less than those 3D convs (docs/DESIGN.md, "study preset").

    x: (B, C, X, Y, Z) -> logits (B, num_classes, X, Y, Z); X and Y must be divisible by 4.
    """

    def __init__(self, in_channels: int, channels: int, num_classes: int, height: int) -> None:
        super().__init__()

        def cbr(cin: int, cout: int, k: int = 3, stride: int = 1) -> nn.Sequential:
            return nn.Sequential(nn.Conv2d(cin, cout, k, stride, k // 2, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True))

        c1, c2, c4 = channels * 2, channels * 4, channels * 8
        self.stem = nn.Sequential(cbr(in_channels * height, c1, 1), cbr(c1, c1))
        self.down2 = nn.Sequential(cbr(c1, c2, stride=2), cbr(c2, c2))
        self.down4 = nn.Sequential(cbr(c2, c4, stride=2), cbr(c4, c4))
        self.lat4 = cbr(c4, c2, 1)
        self.up2 = cbr(c2 * 2, c2)
        self.lat2 = cbr(c2, c1, 1)
        self.up1 = cbr(c1 * 2, c1)
        self.head = nn.Conv2d(c1, num_classes * height, 1)
        self.num_classes, self.height = num_classes, height

    def forward(self, x: Tensor) -> Tensor:
        b, c, X, Y, Z = x.shape
        if X % 4 or Y % 4:
            raise ValueError(f"the bev_unet decoder needs X and Y divisible by 4, got {X} x {Y}")
        up = lambda t: nn.functional.interpolate(t, scale_factor=2, mode="bilinear", align_corners=False)  # noqa: E731
        f1 = self.stem(x.permute(0, 1, 4, 2, 3).reshape(b, c * Z, X, Y))
        f2 = self.down2(f1)
        f4 = self.down4(f2)
        g2 = self.up2(torch.cat([f2, up(self.lat4(f4))], 1))
        g1 = self.up1(torch.cat([f1, up(self.lat2(g2))], 1))
        y = self.head(g1)
        return y.view(b, self.num_classes, Z, X, Y).permute(0, 1, 3, 4, 2).contiguous()


def _prior_bias(conv: nn.Module, num_classes: int, height: int, free_prior: float = 0.9) -> None:
    """Start with p(free) = ``free_prior`` everywhere (most voxels are free), so an untrained model
    is mostly transparent when rendered and the cross-entropy starts near the data's prior."""
    with torch.no_grad():
        b = torch.zeros(num_classes)
        b[-1] = float(torch.log(torch.tensor(free_prior / (1 - free_prior) * (num_classes - 1))))
        conv.bias.copy_(b.repeat_interleave(height) if height > 1 else b)


def build_decoder(kind: str, in_channels: int, channels: int, blocks: int, num_classes: int, height: int) -> nn.Module:
    if kind == "ssc":
        dec = SSCDecoder(in_channels, channels, blocks, num_classes)
        _prior_bias(dec.head, num_classes, 1)
        return dec
    if kind == "bev":
        dec = BEVDecoder(in_channels, channels, blocks, num_classes, height)
        _prior_bias(dec.head, num_classes, height)
        return dec
    if kind == "bev_unet":
        dec = BEVUNetDecoder(in_channels, channels, num_classes, height)
        _prior_bias(dec.head, num_classes, height)
        return dec
    raise ValueError(f"decoder must be 'ssc', 'bev' or 'bev_unet', got {kind!r}")
