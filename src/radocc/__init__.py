"""radocc: RadOcc (AAAI 2024) rendering-assisted distillation for 3D occupancy, in plain PyTorch."""
__version__ = "0.1.0"
