"""Typed model/data configs (dataclasses, a docstring per field) loaded from TOML files in configs/."""
from __future__ import annotations

import dataclasses
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

from radocc.ops import VoxelGrid


@dataclass
class GridConfig:
    """The voxel grid of the labels and logits."""

    lower: tuple[float, float, float] = (-40.0, -40.0, -1.0)
    """Box lower corner (m, ego frame)."""
    upper: tuple[float, float, float] = (40.0, 40.0, 5.4)
    """Box upper corner (m)."""
    voxel_size: tuple[float, float, float] = (0.4, 0.4, 0.4)
    """Voxel edge per axis (m)."""

    def build(self) -> VoxelGrid:
        return VoxelGrid(tuple(self.lower), tuple(self.upper), tuple(self.voxel_size))


@dataclass
class StudentConfig:
    """Camera-only student (BEVDet/BEVStereo-style)."""

    backbone: str = "resnet50"
    """torchvision ``resnet18/34/50/101``, timm ``regnet*`` (e.g. ``regnetx_004``: 0.40x ResNet-18's
    forward + backward in float32 and 0.62x in bf16 on a 2-core CPU, ``benchmarks/backbone_step.py``) or
    timm ``swin_base_patch4_window12_384``."""
    backbone_weights: str | None = None
    """Path to backbone weights (.pth, e.g. torchvision's ImageNet ResNet); None = random init. Nothing
    is downloaded."""
    frozen_stages: int = -1
    """Image backbone stages left untrained (ResNet, mmdet's ``frozen_stages``): -1 none; k >= 0 the stem
    and ``layer1`` .. ``layerk``, their batch norms in eval mode; their backward pass is skipped, so a
    step is cheaper. Either student kind, LSS or TPV (a teacher's camera branch trains everything)."""
    channels_last: bool = False
    """The image backbone and FPN neck run in the channels-last memory format (NHWC), their features handed
    on contiguous (NCHW). The same function, summed in another order: oneDNN's NHWC convolutions are faster
    on some CPUs (measured with ``python benchmarks/student_step.py``; docs/results.md, thirty-second part).
    Off by default, so runs cached without it stay comparable."""
    pretrained: str | None = None
    """A ``radocc pretrain`` checkpoint whose image backbone + FPN neck the student starts from (the
    embedded stand-in for ImageNet/nuImages pretraining); loaded when training starts, after
    ``backbone_weights``; its backbone must match this preset's key for key and shape for shape."""
    image_size: tuple[int, int] = (256, 704)
    """Network input (H, W)."""
    neck_channels: int = 256
    """FPN output channels."""
    neck_stride: int = 16
    """Stride of the features the LSS lift casts its rays from: 16 (BEVDet's CustomFPN on C4 + C5) or 8
    (C3 added: four times the frustum rays, with real image detail rather than upsampling)."""
    lift_upsample: int = 1
    """Bilinear upsampling of the stride-16 features before the LSS lift (1 = BEVDet's stride 16). The
    lift casts one frustum ray per feature pixel, so small images leave most voxels unreached: at
    64 x 176 and stride 16 (4 x 11 rays per view) the rays reach 8% of the manmade and 23% of the car
    voxels in view (mini world, 8 training samples); an upsampling of 4 (16 x 44 rays, the angular density
    of the paper's 256 x 704 input at stride 16) reaches 68% and 79% (`radocc diagnose --lift-reach 1,2,4`)."""
    depth_min: float = 1.0
    """First depth bin (m), BEVDet: 1."""
    depth_max: float = 45.0
    """Depth range end (m), BEVDet: 45."""
    depth_step: float = 0.5
    """Depth bin size (m), BEVDet: 0.5."""
    depth_blocks: int = 0
    """3x3 conv + BN + ReLU blocks of a depth branch on the neck's features whose output is added to
    the lift's depth logits (0 = the lift's 1x1 convolution alone). BEVDet's DepthNet gives depth its
    own deeper branch, since a 1x1 convolution sees one feature pixel; the branch's last layer starts
    at zero, so a student starts as without it."""
    depth_aspp: bool = False
    """The depth branch ends with an ASPP (torchvision's DeepLabV3 module: 3x3 convolutions at dilations 1, 3
    and 6 beside an image-pooling branch, projected back to the neck's channels) before its last layer, as
    BEVDepth's DepthNet has: image-wide context for the depth of a pixel whose own patch does not show it
    (a wall's depth is where it meets the ground). Needs ``depth_blocks`` >= 1. Measured in the study regime
    (docs/results.md, seventeenth part, 3 seeds): +0.84 mIoU paired, car +4, manmade unchanged, 1.10x the step."""
    lift_evidence: bool = False
    """The LSS lift also pools each frustum point's depth evidence into the volume (3 more channels, as
    ``log1p`` of their sums): the probability that its ray ends there, passes it (free space) or ended
    before it (hidden). Not in BEVDet or the paper; the study student paints free space in front of
    surfaces along the camera rays (docs/results.md), which the p(d)-weighted features cannot tell
    from a surface the ray is unsure of. Measured there (sixteenth part, 3 seeds): no gain, -0.25 mIoU."""
    depth_oracle: bool = False
    """A diagnostic, not a model: the lift uses the keyframe LiDAR's depth bin (one-hot) at every feature
    pixel a LiDAR point falls in (the nearest one), and its own depth distribution elsewhere, in training
    and evaluation; the student then takes the LiDAR points beside the images. It measures how much of
    the camera student's gap is where it places depth. Such a student cannot be exported. Measured in the study
    regime (docs/results.md, seventeenth part, 3 seeds): 29.43 mIoU against the baseline's 22.29, manmade 50 against 21."""
    stereo: bool = False
    """Temporal stereo in the lift (BEVStereo / SOLOFusion's short-term matching, not in the paper or BEVDet):
    each feature pixel at each depth bin is projected into the same camera one keyframe earlier
    (``radocc.ops.stereo``), and the cosine similarity of learned matching features there (a 1x1
    convolution of the features ``stereo_features`` names, to half the neck's channels) is fed with the features to a branch whose
    output is added to the depth logits; its last layer starts at zero, so a student starts as without
    it. The previous keyframe's images go through the backbone and neck without gradients. Reads the
    previous keyframe as ``history = 1`` does, but fuses no volume of it; ``history`` > 0 with it is not
    supported. Camera motion gives depth where one image does not (a textured wall beside the road). Measured in
    the study regime (docs/results.md, eighteenth part): with ``stereo_features = "c2"`` 22.19 mIoU over 3 seeds
    against the baseline's 22.29, manmade unchanged, 1.67x the step; with ``neck`` -2.07 at one seed."""
    camera_aware: bool = False
    """The lift's depth and context are told the camera: BEVDepth's camera-aware DepthNet (BEVDet-occ's,
    the paper's baseline, in the authors' code), whose 27 inputs per view are the intrinsics (fx, fy, cx,
    cy), the image augmentation (its 2 x 3 block), the BEV augmentation (5 entries) and cam2ego (3 x 4),
    each through an MLP to a squeeze-excitation gate on the features that give the depth logits and on
    those that give the context. Scaled by fixed factors, not BEVDepth's batch norm, which one sample a
    step breaks (``radocc.models.student.camera_aware_input``). The random rescale and rotation of every training image
    (``[train] image_scale``, ``image_rotate_deg``) move the horizon and scale the scene by up to 11%, and
    the back camera's focal length is 0.64x the others'; without this the depth branch is told neither.
    Each gate is ``2 sigmoid(.)`` with its last layer at zero, so a student starts as without it.
    Measured in the study regime (docs/results.md, nineteenth part): 23.47 mIoU at seed 0, level with the
    augmented baseline's 23.47; training without the rescale and rotation gains 2.59 instead."""
    stereo_features: str = "neck"
    """What ``stereo`` matches: ``neck`` (the lift's own features, stride 8 or 16) or ``c2`` (a ResNet's
    ``layer1`` output at stride 4, matched at its own resolution and the cost averaged over each lift pixel's
    patch, as SOLOFusion matches at stride 4: finer disparities than the lift's pixels)."""
    context_channels: int = 64
    """Channels of the lifted volume."""
    history: int = 0
    """History frames fused by warping (paper: 3 on val, 8 on test)."""
    decoder: str = "ssc"
    """``ssc`` (3D conv blocks, concatenated, linear projection), ``bev`` (FlashOcc channel-to-height,
    2D convs at one scale) or ``bev_unet`` (2D convs at strides 1, 2, 4 with skips, channel-to-height;
    ``decoder_blocks`` is not used)."""
    decoder_channels: int = 64
    """Channels inside the decoder."""
    decoder_blocks: int = 3
    """Number of decoder blocks."""
    num_classes: int = 18
    """C + 1 (free is the last class)."""
    kind: str = "lss"
    """``lss``: the BEVDet-style student above (dense track); ``tpv``: the TPVFormer-style student of the
    paper's sparse track (``radocc.models.TPVStudent``, the same backbone + neck, the ``[tpv]`` table)."""

    @property
    def history_frames(self) -> int:
        """Previous keyframes a sample must carry: ``history``, or 1 for ``stereo``'s matching."""
        return max(self.history, int(self.stereo))


@dataclass
class TPVConfig:
    """The TPVFormer-style student (``[student] kind = "tpv"``): three tri-perspective-view planes of
    queries, image cross-attention, cross-view hybrid attention, a point decoder."""

    channels: int = 64
    """Query / plane feature channels (TPVFormer: 64 for lidarseg at R50, 128 / 256 at R101)."""
    heads: int = 4
    """Attention heads."""
    layers: int = 2
    """Encoder layers; each: hybrid attention, norm, image cross-attention, norm, FFN, norm (TPVFormer: 5,
    the last two without cross-attention)."""
    downsample: int = 2
    """Plane resolution = the grid's X and Y divided by this (Z kept); the planes are upsampled back
    bilinearly for the dense output (TPVFormer: planes at the grid's 200 x 200 x 16, upsampling 1-2)."""
    pillar_points: int = 4
    """Reference points of each query along its plane's missing axis for the image cross-attention
    (TPVFormer: 4 for the top plane; the side planes use 32 over 16 anchors)."""
    points: int = 8
    """Sampling points per head in the image cross-attention (a multiple of ``pillar_points``)."""
    hybrid_points: int = 4
    """Sampling points per head and plane in the cross-view hybrid attention; 0 switches it off (the
    lighter substitute: planes interact only through the point decoder)."""
    ffn_channels: int = 128
    """Hidden channels of each layer's feed-forward network."""
    hidden_channels: int = 128
    """Hidden channels of the point decoder's MLP (TPVFormer: 2 x channels, Softplus)."""


@dataclass
class TeacherConfig:
    """LiDAR (+ camera) teacher (paper Sec. 3.2, supp. Table 3)."""

    use_camera: bool = True
    """False = LiDAR-only variant."""
    lidar_channels: int = 32
    """Channels of the SECOND-style encoder."""
    fusion_channels: int = 64
    """Channels after camera-LiDAR fusion."""
    pretrained: str | None = None
    """A ``radocc pretrain`` checkpoint whose backbone + neck the teacher's camera branch starts from."""


@dataclass
class PretrainConfig:
    """``radocc pretrain``: the image backbone + neck trained on 2D semantic segmentation of the
    training split's camera images (per-pixel class from the world's ``instances/`` maps, sky its own
    class), a light head on the stride-16 neck, optionally per-pixel depth from ``depth/``."""

    steps: int = 600
    """Optimizer steps."""
    batch_size: int = 6
    """Camera images per step (one sample's six views at the default)."""
    lr: float = 2e-3
    """AdamW learning rate (cosine to 0 after ``warmup_iters``)."""
    weight_decay: float = 1e-2
    """AdamW weight decay."""
    warmup_iters: int = 30
    """Linear warm-up from 0.1 x lr."""
    head_channels: int = 64
    """Channels of the head's 3x3 convolution."""
    depth_weight: float = 0.0
    """Weight of the auxiliary depth head's loss: L1 of log z-depth at pixels with a surface within
    the student's depth range; 0 = segmentation only."""
    lift_depth_weight: float = 0.0
    """Weight of the lift depth head: the student's own depth path (the ``view`` of
    :func:`radocc.models.student.lift_from_config`, on the neck's features) trained with the student's
    depth loss (BEVDet's BCE over the depth bins) against the bin of the nearest surface in each feature
    pixel's patch of the ``depth/`` map; the student and the teacher's camera branch then start their
    lift from it, as BEVDet-occ students start from a checkpoint whose DepthNet is trained. 0 = no such
    head (the checkpoint holds the backbone + neck only)."""
    augment: bool = True
    """The student's image augmentations (scale, crop, flip, rotation) on each drawn image."""
    checkpoint_every: int = 100
    """Steps between checkpoints (``--resume`` continues from the last one)."""
    seed: int = 0
    """Seed of the initialisation and the image order."""


@dataclass
class TrainConfig:
    """Training and evaluation (paper supp.: AdamW 1e-4, wd 1e-2, grad clip, warm-up, step decay)."""

    lr: float = 1e-4
    """AdamW learning rate."""
    backbone_lr_mult: float = 1.0
    """Factor on ``lr`` for the image backbone + FPN neck (a student's, or a teacher's camera branch):
    below 1 a pretrained backbone keeps more of what it learnt while the freshly initialised lift and
    decoder train at full ``lr`` (BEVFormer / TPVFormer train their backbone at 0.1x)."""
    weight_decay: float = 1e-2
    """AdamW weight decay."""
    grad_clip: float = 5.0
    """Gradient-norm clip."""
    fused_optimizer: bool = False
    """AdamW's fused implementation (``torch.optim.AdamW(fused=True)``: one kernel over all parameters)
    instead of its default (on a CPU, a loop of small ops per parameter): the same update up to float
    rounding, in about a third of its time (12 M parameters: 5.0 ms against 13.8 on 2 Zen 5 cores). Off by
    default so that runs cached before it stay reproducible."""
    cameras_per_step: int = 0
    """Students only: each training step feeds the student this many of the sample's cameras, drawn
    anew every step from (seed, step), and its occupancy, Lovasz and depth losses count only the voxels
    those cameras see (:func:`radocc.ops.visibility.voxels_in_view`) within the loss mask; the rendered
    losses cast their rays from those cameras, and prob KD (over classes) and feature KD count those
    voxels too; a distiller's frozen teacher still sees every camera. The backbone's cost falls with the
    number of views. 0 = every camera (the default); evaluation always uses every camera. The teacher stage
    ignores it (it trains on every camera)."""
    coarse_image_size: tuple[int, int] = (0, 0)
    """Progressive resizing (fast.ai's; EfficientNetV2's progressive learning): the first ``coarse_until``
    of the run's steps train a student on its images resized to this (H, W) (bilinear, the pixel transform
    rescaled with them: :func:`radocc.ops.rays.resize_images`), the rest at ``[student] image_size``.
    The backbone's cost falls with the pixels. (0, 0) = off; the teacher stage ignores it."""
    coarse_until: float = 0.0
    """Fraction of ``max_steps`` trained at ``coarse_image_size``, in [0, 1)."""
    precision: str = "32"
    """Lightning's training precision: ``"32"`` (float32) or ``"bf16-mixed"`` (the forward passes of the
    model and of a distillation's frozen teacher under bfloat16 autocast; every loss, the rendering and
    the weights stay float32). bf16 is faster only where the hardware has it (CPUs with AVX512-BF16 or
    AMX, recent GPUs); elsewhere it is emulated and slower. Evaluation always runs in float32."""
    warmup_iters: int = 200
    """Linear warm-up length (iterations)."""
    warmup_ratio: float = 0.001
    """Warm-up start as a fraction of lr."""
    schedule: str = "step"
    """``step`` (x0.1 at ``step_at`` of the run) or ``cyclic`` (lr -> 10 lr over 40%, then -> 0)."""
    step_at: float = 0.8
    """Fraction of the run where the step decay happens."""
    max_steps: int = 1000
    """Training iterations (ignored when ``epochs`` > 0)."""
    epochs: int = 0
    """If > 0: train this many passes over the training split, max_steps = epochs x
    floor(samples / (batch_size x processes)) (paper presets: 24)."""
    batch_size: int = 1
    """Samples per step and process."""
    workers: int = 2
    """DataLoader workers."""
    loss_mask: str = "camera"
    """Voxels the occupancy loss counts: ``camera``, ``lidar`` or ``none`` (all)."""
    eval_mask: str = "camera"
    """Voxels the evaluation counts: ``camera``, ``lidar`` or ``none``."""
    class_balance: bool = False
    """Weight the occupancy cross-entropy by w_c = 1 / log(n_c + e), n_c the class's voxel count inside
    the loss mask over the training split (normalised to mean 1), as RenderOcc/BEVDet-occ do."""
    supervision: str = "dense"
    """``dense`` (Occ3D voxels inside ``loss_mask``) or ``sparse`` (voxelised single-sweep lidarseg
    points: a voxel is supervised with the majority class of the points in it, only where points fall)."""
    teacher_source: str = "model"
    """``model`` (the frozen teacher) or ``labels``: an oracle teacher whose logits are the ground-truth
    labels (+10 for the labelled class, -10 elsewhere), a diagnostic of the distillation losses
    themselves (what they do with perfect targets); only the rendered losses use it."""
    distill_start: float = 0.0
    """Fraction of the run trained on the labels alone before the distillation terms switch on
    (stage ``distill``); 0 = from the first step. With the same seed the first steps are the
    baseline's own, so the baseline run is the exact control."""
    init_from: str = ""
    """Checkpoint whose model weights start this run (a student's for a student stage, a teacher's
    for the teacher); "" = a fresh model. The optimizer, schedule and step start from 0. The authors'
    distillation configs start the student from a trained one (``load_from``)."""
    skip_bad_samples: bool = False
    """Train without the samples that fail to load (reported); False = refuse to start and list them."""
    checkpoint_every: int = 100
    """Write OUT/last.ckpt every this many steps (atomically) and at the end."""
    max_bad_steps: int = 10
    """Stop the run after this many steps with a non-finite loss (each one is skipped and logged)."""
    num_rays: int = 4096
    """Rays per distillation step, drawn among the pixels ``ray_pixels`` allows; 0 = every such pixel
    (the authors' recipe: every pixel with a LiDAR return)."""
    ray_pixels: str = "all"
    """Pixels rays are drawn from: ``all`` (the paper's text: any pixel, sky included) or ``lidar``
    (the authors' code: only pixels where a keyframe LiDAR return projects at 1-45 m z-depth, in the
    augmented image, through the same ``img_aug`` / ``bda`` as the rays)."""
    render_scale: float = 1.0
    """The render grid per side as a fraction of the training images, in (0, 1]: rays (and, with
    ``ray_pixels = "lidar"``, the LiDAR pixels) are the centres of a ``(round(H s), round(W s))`` grid
    over each augmented image. 1 = every image pixel (the paper's text; the authors' R50 configs, whose
    ``render_size`` is their input size). The authors' Swin-B config renders 225 x 400, a quarter of
    the 900 x 1600 camera per side: ``configs/recipes/authors_swinb.toml`` sets 0.25 (the ``study``
    preset takes the synthetic world's cameras at their own size, so there a quarter of the image is a
    quarter of the camera)."""
    sampler: str = "voxel"
    """Samples of the rendered rays: ``voxel`` (exact traversal), ``uniform`` (Alg. 1, 0.2 m midpoints
    inside the box) or ``fixed`` (the authors' code: the same N samples on every ray, at z-depth steps
    of 0.5 voxel, out-of-box samples kept at weight 0; N from the grid)."""
    density: str = "prob"
    """Density from the logits for rendering: ``prob`` (sigma = -ln p_free / voxel, DESIGN.md's
    default) or ``softplus`` (sigma = softplus(-logit_free), the authors' code)."""
    lambda_rdc: float = 100.0
    """RDC weight (0 = off)."""
    rdc_variant: str = "kl"
    """``kl`` (the paper: KL over (w_1..w_N, T_{N+1}), DESIGN.md), ``authors`` (the authors' code:
    tempered softmax of the render weights over the ray's samples, mean over bins, times T^2; use it
    with ``sampler = "fixed"``) or ``softmax`` (tempered softmax over the samples a ray has, no T^2;
    formerly ``authors_softmax``)."""
    rdc_temperature: float = 1.0
    """Temperature T of the ``authors`` and ``softmax`` RDC variants (> 0; the authors' default: 10)."""
    kl_reduction: str = "ray"
    """``ray``: RDC and rendered-semantics KL are each ray's KL averaged over rays (DESIGN.md);
    ``bin``: each ray's KL is also divided by its number of bins (N + 1 samples, C classes), the
    convention of the authors' code (``F.kl_div(reduction="mean")``, mmdet's KD loss), under which
    the paper's weights 100 / 10 / 10 were chosen."""
    ray_balance: float = 0.0
    """Not in the paper: weight each ray's RDC and rendered-semantics KL by n_g ** -ray_balance, n_g
    the number of this step's rays on which the teacher renders the same class (or escapes), scaled
    to mean 1 (``radocc.distill.ray_class_weights``). 0 = the plain mean over rays (paper, DESIGN.md);
    1 = every class the teacher renders weighs the same, so the few rays ending on objects are not
    outweighed by the many ending on the ground. SAD is unchanged."""
    lambda_sad: float = 10.0
    """SAD weight (0 = off)."""
    lambda_kl: float = 10.0
    """Rendered-semantics KL weight (0 = off)."""
    lambda_prob_kd: float = 0.0
    """Hinton KD on voxel probabilities (baseline distiller); the authors' Swin-B recipe's
    occupancy-logit KD with ``prob_kd_temperature = 10``, ``prob_kd_axis = "x"``, ``prob_kd_reduction = "mean"``."""
    prob_kd_temperature: float = 1.0
    """T of the probability KD (> 0); the loss is multiplied by T^2."""
    prob_kd_axis: str = "class"
    """Axis of the softmax: ``class`` (Hinton, DESIGN.md) or ``x``: along the grid's x axis, which is
    what the authors' code computes (mmdet's KD loss softmaxes dim 1 of (B, X, Y, Z, C) logits); their bug."""
    prob_kd_reduction: str = "sum"
    """Over the softmax axis: ``sum`` (the KL) or ``mean`` (mmdet's ``.mean(1)``), then the mean over the rest."""
    lambda_feature_kd: float = 0.0
    """Feature MSE (baseline distiller)."""
    lambda_silog: float = 0.0
    """RDC(-): SILog on rendered depth."""
    lambda_render_depth: float = 0.0
    """The student's own rendering supervision (RenderOcc-style; the authors' ``use_nerf_loss``, weight 0.5
    in some R50 configs): SILog between the student's rendered z-depth and the LiDAR z-depth on the
    rendered rays whose pixel has a return. 0 = off (the paper)."""
    lambda_render_sem: float = 0.0
    """CE of the student's rendered semantics against the class of the LiDAR return in the ray's pixel
    (lidarseg 1..16; 'others' and pixels without a return ignored). 0 = off."""
    ema_decay: float = 0.0
    """Exponential moving average of the weights (Lightning's ``EMAWeightAveraging``), evaluated and
    saved in place of the raw weights; 0 = off. The authors use MEGVII's EMA (0.999 over ~21k
    iterations); a 400-step run needs a shorter memory (e.g. 0.95) to average the same share of the run."""
    lambda_lovasz: float = 0.0
    """Lovasz-softmax, a surrogate of 1 - IoU that weighs every present class alike, added to the
    occupancy CE; 0 = off. The TPV student: on its logits at the keyframe's lidarseg points
    (TPVFormer's lidarseg recipe: voxel CE + point Lovasz, weight 1; the 16 classes, 'others'
    ignored). The LSS student: over the voxels of the loss mask, every class including free
    (OccFormer / SurroundOcc add it to the voxel CE). A student term: a teacher trained from the
    same preset ignores it."""
    lambda_depth: float = 0.0
    """The student's depth supervision from LiDAR (BEVDet/BEVDepth): binary cross-entropy between each
    feature pixel's depth distribution and the one-hot bin of the nearest keyframe point projected
    into its patch, summed over bins, averaged over pixels with a point. BEVDet-occ, the paper's
    baseline, uses 0.05; 0 switches it off. Applies to the baseline and the distilled student alike."""
    segments: str = "instance"
    """Segments for SAD: ``instance`` or a folder of ``radocc segments`` maps."""
    image_scale: tuple[float, float] = (0.94, 1.11)
    """Range of the random rescale of each training image (the paper's supp.), drawn per image. The
    crop keeps the image's bottom, as BEVDet's does, so a rescale also moves the horizon's row:
    without being told (nothing in the lift is), the depth branch sees the same wall at a rescaled
    size and height. (1, 1) = no rescale. Measured in the study regime (docs/results.md, nineteenth
    part): training with (1, 1) and ``image_rotate_deg = (0, 0)`` gives 24.88 mIoU over 3 seeds against
    22.29 (+2.59 ± 0.48 paired; manmade 28.2 against 21.0), so the ``study`` preset sets (1, 1) since
    2026-12-22; the other presets keep the paper's ranges. Occupancy training only: ``radocc pretrain``
    keeps the paper's ranges, so its cached backbone is shared."""
    image_rotate_deg: tuple[float, float] = (-5.4, 5.4)
    """Range of the random in-plane rotation of each training image, in degrees; (0, 0) = none. The
    horizontal flip (p = 0.5) and the BEV flips stay on whatever these are."""
    seed: int = 0
    """Seed of everything random."""


@dataclass
class ModelConfig:
    """A preset: grid, student, teacher, training."""

    name: str = "custom"
    """Preset name."""
    recipe: str = ""
    """The distillation recipe whose [train] table the preset starts from (``configs/recipes/<name>.toml``:
    ``paper``, ``authors_r50``, ``authors_swinb``); "" = none. The preset's own [train] fields win."""
    grid: GridConfig = field(default_factory=GridConfig)
    student: StudentConfig = field(default_factory=StudentConfig)
    teacher: TeacherConfig = field(default_factory=TeacherConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    pretrain: PretrainConfig = field(default_factory=PretrainConfig)
    tpv: TPVConfig = field(default_factory=TPVConfig)


def _build(cls, data: dict, where: str):
    if not isinstance(data, dict):
        raise ValueError(f"{where}: expected a table, got {type(data).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ValueError(f"{where}: unknown field(s) {unknown}; known: {sorted(fields)}")
    kwargs = {}
    for name, value in data.items():
        f = fields[name]
        sub = {"grid": GridConfig, "student": StudentConfig, "teacher": TeacherConfig, "train": TrainConfig,
               "pretrain": PretrainConfig, "tpv": TPVConfig}.get(name) if cls is ModelConfig else None
        if sub is not None:
            kwargs[name] = _build(sub, value, f"{where}.{name}")
            continue
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
        if isinstance(default, tuple):
            if not isinstance(value, (list, tuple)) or len(value) != len(default):
                raise ValueError(f"{where}.{name}: expected a list of {len(default)} numbers, got {value!r}")
            value = tuple(value)
        elif isinstance(default, bool) and not isinstance(value, bool):
            raise ValueError(f"{where}.{name}: expected true/false, got {value!r}")
        elif isinstance(default, int) and not isinstance(default, bool) and (not isinstance(value, int) or isinstance(value, bool)):
            raise ValueError(f"{where}.{name}: expected an integer, got {value!r}")
        elif isinstance(default, float) and (not isinstance(value, (int, float)) or isinstance(value, bool)):
            raise ValueError(f"{where}.{name}: expected a number, got {value!r}")
        elif isinstance(default, float):
            value = float(value)
        kwargs[name] = value
    return cls(**kwargs)


RECIPES_DIR = Path(__file__).resolve().parents[3] / "configs" / "recipes"


def recipe_names() -> list[str]:
    """The recipes in ``configs/recipes/``."""
    return sorted(p.stem for p in RECIPES_DIR.glob("*.toml"))


def load_recipe(name: str) -> dict:
    """The [train] overrides of recipe ``name`` (``configs/recipes/<name>.toml``), checked against
    TrainConfig's fields; an unknown recipe or field is refused with the allowed names."""
    path = RECIPES_DIR / f"{name}.toml"
    if not name or not path.exists():
        raise ValueError(f"unknown recipe {name!r}; known: {recipe_names()}")
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as err:
        raise ValueError(f"{path}: not valid TOML ({err})") from err
    extra = sorted(set(data) - {"train"})
    if extra:
        raise ValueError(f"{path}: a recipe holds only a [train] table, got {extra}")
    train = dict(data.get("train", {}))
    _build(TrainConfig, train, f"{path}.train")  # refuses unknown or mistyped fields
    return train


def apply_recipe(cfg: ModelConfig, name: str) -> ModelConfig:
    """``cfg`` with recipe ``name``'s [train] fields set (they win over the preset's)."""
    train = dataclasses.asdict(cfg.train)
    train.update(load_recipe(name))
    return dataclasses.replace(cfg, recipe=name, train=_build(TrainConfig, train, f"recipe {name}"))


def load_config(path: str | Path) -> ModelConfig:
    """Read a TOML preset; unknown or mistyped fields are refused with the field named. A top-level
    ``recipe = "<name>"`` starts [train] from that recipe (the preset's own [train] fields win)."""
    path = Path(path)
    if not path.exists():
        builtin = Path(__file__).resolve().parents[3] / "configs" / f"{path.name}.toml"
        if builtin.exists():
            path = builtin
        else:
            raise FileNotFoundError(f"{path}: config not found")
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as err:
        raise ValueError(f"{path}: not valid TOML ({err})") from err
    if data.get("recipe"):
        if not isinstance(data["recipe"], str):
            raise ValueError(f"{path}.recipe: expected a recipe name, got {data['recipe']!r}")
        data = dict(data, train={**load_recipe(data["recipe"]), **data.get("train", {})})
    return _build(ModelConfig, data, str(path))
