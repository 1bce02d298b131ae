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
    """torchvision ``resnet18/34/50/101`` or timm ``swin_base_patch4_window12_384``."""
    backbone_weights: str | None = None
    """Path to backbone weights (.pth); None = random init. Nothing is downloaded."""
    image_size: tuple[int, int] = (256, 704)
    """Network input (H, W)."""
    neck_channels: int = 256
    """FPN output channels (stride 16)."""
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
    context_channels: int = 64
    """Channels of the lifted volume."""
    history: int = 0
    """History frames fused by warping (paper: 3 on val, 8 on test)."""
    decoder: str = "ssc"
    """``ssc`` (3D conv blocks, concatenated, linear projection) or ``bev`` (FlashOcc channel-to-height)."""
    decoder_channels: int = 64
    """Channels inside the decoder."""
    decoder_blocks: int = 3
    """Number of decoder blocks."""
    num_classes: int = 18
    """C + 1 (free is the last class)."""


@dataclass
class TeacherConfig:
    """LiDAR (+ camera) teacher (paper Sec. 3.2, supp. Table 3)."""

    use_camera: bool = True
    """False = LiDAR-only variant."""
    lidar_channels: int = 32
    """Channels of the SECOND-style encoder."""
    fusion_channels: int = 64
    """Channels after camera-LiDAR fusion."""


@dataclass
class TrainConfig:
    """Training and evaluation (paper supp.: AdamW 1e-4, wd 1e-2, grad clip, warm-up, step decay)."""

    lr: float = 1e-4
    """AdamW learning rate."""
    weight_decay: float = 1e-2
    """AdamW weight decay."""
    grad_clip: float = 5.0
    """Gradient-norm clip."""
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
    """Rays per distillation step."""
    lambda_rdc: float = 100.0
    """RDC weight (0 = off)."""
    rdc_variant: str = "kl"
    """``kl`` (DESIGN.md: KL over (w_1..w_N, T_{N+1})) or ``authors_softmax`` (softmax of the raw
    weights / ``rdc_temperature`` over each ray's samples, no escaped mass, as the authors' code)."""
    rdc_temperature: float = 1.0
    """Temperature of the ``authors_softmax`` variant."""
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
    """Hinton KD on voxel probabilities (baseline distiller)."""
    lambda_feature_kd: float = 0.0
    """Feature MSE (baseline distiller)."""
    lambda_silog: float = 0.0
    """RDC(-): SILog on rendered depth."""
    lambda_depth: float = 0.0
    """The student's depth supervision from LiDAR (BEVDet/BEVDepth): binary cross-entropy between each
    feature pixel's depth distribution and the one-hot bin of the nearest keyframe point projected
    into its patch, summed over bins, averaged over pixels with a point. BEVDet-occ, the paper's
    baseline, uses 0.05; 0 switches it off. Applies to the baseline and the distilled student alike."""
    segments: str = "instance"
    """Segments for SAD: ``instance`` or a folder of ``radocc segments`` maps."""
    seed: int = 0
    """Seed of everything random."""


@dataclass
class ModelConfig:
    """A preset: grid, student, teacher, training."""

    name: str = "custom"
    """Preset name."""
    grid: GridConfig = field(default_factory=GridConfig)
    student: StudentConfig = field(default_factory=StudentConfig)
    teacher: TeacherConfig = field(default_factory=TeacherConfig)
    train: TrainConfig = field(default_factory=TrainConfig)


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
        sub = {"grid": GridConfig, "student": StudentConfig, "teacher": TeacherConfig, "train": TrainConfig}.get(name) if cls is ModelConfig else None
        if sub is not None:
            kwargs[name] = _build(sub, value, f"{where}.{name}")
            continue
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
        if isinstance(default, tuple):
            if not isinstance(value, list) or len(value) != len(default):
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


def load_config(path: str | Path) -> ModelConfig:
    """Read a TOML preset; unknown or mistyped fields are refused with the field named."""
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
    return _build(ModelConfig, data, str(path))
