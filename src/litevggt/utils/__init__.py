"""Utilities users rely on: camera geometry (pose encoding, unprojection) and image I/O/preprocessing."""

from .geometry import (
    closed_form_inverse_se3,
    depth_to_cam_points,
    extri_intri_to_pose_encoding,
    extrinsics_to_4x4,
    mat_to_quat,
    pose_encoding_to_extri_intri,
    quat_to_mat,
    unproject_depth_map_to_point_map,
)
from .images import (
    IMAGE_EXTENSIONS,
    PreprocessInfo,
    image_hw,
    is_image_file,
    list_images,
    load_and_preprocess_images,
    load_image,
    natural_key,
    preprocess_images,
)

__all__ = [
    "closed_form_inverse_se3",
    "depth_to_cam_points",
    "extri_intri_to_pose_encoding",
    "extrinsics_to_4x4",
    "mat_to_quat",
    "pose_encoding_to_extri_intri",
    "quat_to_mat",
    "unproject_depth_map_to_point_map",
    "IMAGE_EXTENSIONS",
    "PreprocessInfo",
    "image_hw",
    "is_image_file",
    "list_images",
    "load_and_preprocess_images",
    "load_image",
    "natural_key",
    "preprocess_images",
]
