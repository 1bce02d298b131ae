"""Models: the camera-only student and the LiDAR(+camera) teacher, built from TOML presets."""
from radocc.models.config import GridConfig, ModelConfig, StudentConfig, TeacherConfig, load_config
from radocc.models.student import CameraStudent
from radocc.models.teacher import FusionTeacher, voxelize_points
from radocc.models.tpv import TPVStudent

STUDENT_KINDS = ("lss", "tpv")


def build_student(cfg: ModelConfig):
    """The camera-only student of ``[student] kind``: ``CameraStudent`` (lss) or ``TPVStudent`` (tpv)."""
    if cfg.student.kind not in STUDENT_KINDS:
        raise ValueError(f"[student] kind must be one of {STUDENT_KINDS}, got {cfg.student.kind!r}")
    return TPVStudent(cfg) if cfg.student.kind == "tpv" else CameraStudent(cfg)


__all__ = ["ModelConfig", "GridConfig", "StudentConfig", "TeacherConfig", "load_config", "CameraStudent",
           "FusionTeacher", "TPVStudent", "build_student", "voxelize_points"]
