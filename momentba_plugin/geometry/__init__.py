"""Geometry: SO(3)/SE(3) on numpy (`lie`) and torch (`lie_torch`), and the pinhole camera with
radtan / equidistant distortion (`camera`).

This package namespace re-exports the numpy Lie functions and `PinholeCamera`; the torch versions
carry the same names and live in `momentba_plugin.geometry.lie_torch` (imported explicitly, so that
importing the geometry package never pulls in torch).
"""
from momentba_plugin.geometry.camera import PinholeCamera  # noqa: F401  (re-exported)
from momentba_plugin.geometry.lie import (  # noqa: F401  (re-exported)
    check_pose,
    hat,
    is_valid_pose,
    make_pose,
    pose_from_tq,
    pose_to_tq,
    quaternion_to_rotation,
    rotation_angle,
    rotation_to_quaternion,
    se3_adjoint,
    se3_compose,
    se3_exp,
    se3_inverse,
    se3_log,
    so3_exp,
    so3_left_jacobian,
    so3_left_jacobian_inv,
    so3_log,
    transform_points,
    vee,
)
