"""Geometry for patchalign: point sampling, rotations, cameras, workspace bounds.

Pure tensor maths with no knowledge of images, CLIP or policies; the API is
the "Geometry API" of docs/contracts.md.

* :mod:`.sampling` - farthest point sampling, k nearest neighbours, gathers
  (the region construction of method.md §2b and the lookup of §2c).
* :mod:`.rotations` - quaternion / matrix / 6D conversions with an explicit
  quaternion order.
* :mod:`.cameras` - depth images to world points (OpenCV convention) and back.
* :mod:`.bounds` - the workspace box and the [-1, 1] normalisation.
"""

from patchalign.geometry.bounds import GNFACTOR_BOUNDS, WorkspaceBounds
from patchalign.geometry.cameras import depth_to_world, intrinsics_from_fovy, pixel_grid, project_to_pixels
from patchalign.geometry.rotations import (
    QuaternionOrder,
    check_unit_quaternion,
    matrix_to_quaternion,
    matrix_to_rotation_6d,
    normalize_quaternion,
    quaternion_angle_distance,
    quaternion_to_matrix,
    quaternion_to_rotation_6d,
    reorder_quaternion,
    rotation_6d_to_matrix,
    rotation_6d_to_quaternion,
    standardize_quaternion,
)
from patchalign.geometry.sampling import (
    farthest_point_sample,
    fpsample_available,
    gather,
    k_nearest,
    kdtree_available,
    nearest_index,
    random_valid_subset,
    valid_point_mask,
)

__all__ = [
    "GNFACTOR_BOUNDS",
    "WorkspaceBounds",
    "depth_to_world",
    "intrinsics_from_fovy",
    "pixel_grid",
    "project_to_pixels",
    "QuaternionOrder",
    "check_unit_quaternion",
    "matrix_to_quaternion",
    "matrix_to_rotation_6d",
    "normalize_quaternion",
    "quaternion_angle_distance",
    "quaternion_to_matrix",
    "quaternion_to_rotation_6d",
    "reorder_quaternion",
    "rotation_6d_to_matrix",
    "rotation_6d_to_quaternion",
    "standardize_quaternion",
    "farthest_point_sample",
    "fpsample_available",
    "gather",
    "k_nearest",
    "kdtree_available",
    "nearest_index",
    "random_valid_subset",
    "valid_point_mask",
]
