"""Models: the camera-only student and the LiDAR(+camera) teacher, built from TOML presets."""
from radocc.models.config import GridConfig, ModelConfig, StudentConfig, TeacherConfig, load_config
from radocc.models.student import CameraStudent
from radocc.models.teacher import FusionTeacher, voxelize_points

__all__ = ["ModelConfig", "GridConfig", "StudentConfig", "TeacherConfig", "load_config", "CameraStudent",
           "FusionTeacher", "voxelize_points"]
