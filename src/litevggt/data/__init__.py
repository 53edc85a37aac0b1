"""Data for demos, benchmarks and evaluation: deterministic synthetic multi-view scenes with exact ground truth."""

from .synthetic import (
    TEXTURE_NAMES,
    TRAJECTORIES,
    Box,
    Material,
    Poster,
    Scene,
    Sphere,
    SyntheticScene,
    camera_trajectory,
    load_textures,
    pinhole_intrinsics,
    render_scene,
    write_image_folder,
)

__all__ = [
    "TEXTURE_NAMES",
    "TRAJECTORIES",
    "Box",
    "Material",
    "Poster",
    "Scene",
    "Sphere",
    "SyntheticScene",
    "camera_trajectory",
    "load_textures",
    "pinhole_intrinsics",
    "render_scene",
    "write_image_folder",
]
