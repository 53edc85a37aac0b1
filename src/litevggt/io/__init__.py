"""File exports of VGGT predictions: PLY point clouds, COLMAP models (binary and text), cameras JSON, depth maps.

numpy arrays in, files out; every writer is atomic (see `atomic_write`; `atomic_write_json` and
`atomic_write_bytes` are the one-call forms the rest of litevggt writes with). Conventions are in
`litevggt.io.export` (cameras, pixels) and `litevggt.io.colmap` (COLMAP's half-pixel shift).
"""

from .colmap import (
    PIXEL_CENTER_OFFSET,
    ColmapCamera,
    ColmapImage,
    ColmapPoints3D,
    ColmapTracks,
    colmap_image_names,
    write_colmap_binary,
    write_colmap_model,
    write_colmap_text,
)
from ._common import atomic_write, atomic_write_bytes, atomic_write_json
from .export import (
    points_from_depth,
    read_cameras_json,
    read_depth_preview,
    unique_stems,
    write_cameras_json,
    write_depth,
    write_input_images,
)
from .ply import read_ply, read_ply_vertices, write_ply

__all__ = [
    "atomic_write", "atomic_write_json", "atomic_write_bytes", "unique_stems",
    "write_ply", "read_ply", "read_ply_vertices",
    "write_colmap_text", "write_colmap_binary", "write_colmap_model", "colmap_image_names",
    "ColmapCamera", "ColmapImage", "ColmapPoints3D", "ColmapTracks", "PIXEL_CENTER_OFFSET",
    "write_cameras_json", "read_cameras_json", "write_depth", "write_input_images", "read_depth_preview", "points_from_depth",
]
