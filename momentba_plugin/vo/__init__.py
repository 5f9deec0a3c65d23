"""The monocular VO host (ORB-SLAM-style, loop closure off): `VisualOdometry` and its `VOConfig`.

Modules: config (YAML -> dataclasses), twoview + initializer (two-view initialisation),
triangulation, map (keyframes, points, covisibility, culling), tracks (live feature tracks),
measurements (distorted -> undistorted pixels and covariances), tracking (prediction, pose-only),
local_mapping (keyframes, new points, local BA), odometry (the state machine), frame_source (frames
read and prepared ahead on background threads), runner (`momentba run`).
"""
from momentba_plugin.vo.config import VOConfig, config_from_dict, load_config
from momentba_plugin.vo.odometry import VisualOdometry

__all__ = ["VOConfig", "VisualOdometry", "config_from_dict", "load_config"]
