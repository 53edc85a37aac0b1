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
    list_images,
    load_and_preprocess_images,
    load_and_preprocess_images_with_info,
    load_image,
    preprocess_images,
    preprocess_images_with_info,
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
    "list_images",
    "load_and_preprocess_images",
    "load_and_preprocess_images_with_info",
    "load_image",
    "preprocess_images",
    "preprocess_images_with_info",
]
