"""The embedded synthetic driving world, written as a nuScenes + Occ3D data set."""
from radocc.data.synth.generate import PRESETS, VERSION, synthesize

__all__ = ["synthesize", "PRESETS", "VERSION"]
