"""Data: camera rigs, synthetic world, nuScenes/Occ3D loading."""
