"""Pure tensor operations: grid, rays, samplers, rendering. Imports no model, config or data set."""
from radocc.ops.density import density_from_labels, density_from_logits, semantics_from_logits
from radocc.ops.grid import VoxelGrid
from radocc.ops.rays import (
    Rays,
    generate_rays,
    pixel_to_ray,
    ray_aabb_intersect,
    ray_depth_scale,
    rays_from_pixels,
    resize_images,
    sample_pixels,
    scale_image_grid,
)
from radocc.ops.render import (
    RenderOutput,
    VolumeRenderer,
    make_samples,
    packed_to_padded,
    render_samples,
    render_volume,
    render_weight_from_density,
)
from radocc.ops.samplers import (
    RaySamples,
    authors_num_samples,
    authors_step,
    sample_fixed,
    sample_uniform,
    traverse_voxels,
)
from radocc.ops.visibility import voxels_in_view

__all__ = [
    "VoxelGrid", "Rays", "generate_rays", "pixel_to_ray", "ray_aabb_intersect", "rays_from_pixels",
    "sample_pixels", "scale_image_grid", "resize_images", "RaySamples", "sample_uniform", "sample_fixed", "authors_num_samples",
    "authors_step", "traverse_voxels", "ray_depth_scale", "RenderOutput",
    "VolumeRenderer", "make_samples", "packed_to_padded", "render_samples", "render_volume",
    "render_weight_from_density", "density_from_labels", "density_from_logits",
    "semantics_from_logits", "voxels_in_view",
]
