"""SE(3) helpers, camera intrinsics, projection and PnP. Depends on nothing else in ctrnetx."""

from ctrnetx.geometry.intrinsics import Intrinsics, project_points, unproject_points
from ctrnetx.geometry.se3 import (
    axis_angle_to_matrix,
    compose,
    inverse,
    make_transform,
    matrix_to_axis_angle,
    matrix_to_quaternion,
    quaternion_to_matrix,
    rotation_angle_deg,
    transform_points,
)

__all__ = [
    "Intrinsics",
    "axis_angle_to_matrix",
    "compose",
    "inverse",
    "make_transform",
    "matrix_to_axis_angle",
    "matrix_to_quaternion",
    "project_points",
    "quaternion_to_matrix",
    "rotation_angle_deg",
    "transform_points",
    "unproject_points",
]
