"""Segment providers for SAD: SLIC superpixels, SAM masks, data-set instance masks; storage and warping.

A segment map is an int32 (H, W) array per image; -1 means "no segment".
"""
from radocc.segments.maps import (
    instance_segments,
    load_segment_map,
    masks_to_segment_map,
    save_segment_map,
    warp_segment_map,
)
from radocc.segments.sam import SamSegmenter
from radocc.segments.slic import slic_segments

__all__ = [
    "masks_to_segment_map", "warp_segment_map", "instance_segments", "save_segment_map", "load_segment_map",
    "slic_segments", "SamSegmenter",
]
