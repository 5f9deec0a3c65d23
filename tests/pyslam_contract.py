"""Stand-ins for the pyslam objects the adapters touch, following pyslam's attribute and method
contract at commit e7a0628acc71469a950096fa267d9bf76d22a04f (luigifreda/pyslam:
pyslam/slam/frame.py, keyframe.py, map_point.py, camera.py, feature_tracker_shared.py,
local_features/feature_tracker.py). Written from the contract, not copied: only what the adapters
read or call, with pyslam's names, shapes, dtypes and side effects.

- `FeatureManager`: num_levels, scale_factor, scale_factors, level_sigmas2, inv_level_sigmas2.
- `FeatureTrackerShared`: class attributes feature_tracker, feature_manager (set_feature_tracker).
- `Camera`: fx, fy, cx, cy, width, height, D (k1 k2 p1 p2 k3), K, undistort_points (cv2).
- `Frame(camera, img)`: calls FeatureTrackerShared.feature_tracker.detectAndCompute(img) and unpacks
  the cv2.KeyPoint list into kps (N, 2) float32, octaves uint8, sizes, angles; kpsu via the camera;
  points (object array), outliers (bool); Tcw() / pose() copies, update_pose(T);
  get/set/remove_point_match.
- `KeyFrame(frame)`: shares kps, kpsu, octaves, des, kps_ur with the frame; kid, lba_count, is_bad().
- `MapPoint`: pt(), observations() -> [(kf, idx)], add_observation, remove_observation(kf, idx,
  map_no_lock) (the keyframe forgets the match; bad at <= 2 observations), update_position,
  update_normal_and_depth(force), global_lock.
"""
from __future__ import annotations

import threading

import cv2
import numpy as np


class FeatureManager:
    def __init__(self, num_levels=1, scale_factor=1.2, sigma_level0=1.0):
        self.num_levels = num_levels
        self.scale_factor = scale_factor
        self.scale_factors = scale_factor ** np.arange(num_levels)
        self.level_sigmas2 = (sigma_level0 * self.scale_factors) ** 2
        self.inv_level_sigmas2 = 1.0 / self.level_sigmas2


class FeatureTrackerShared:
    feature_tracker = None
    feature_manager = None

    @staticmethod
    def set_feature_tracker(tracker, force=False):
        FeatureTrackerShared.feature_tracker = tracker
        FeatureTrackerShared.feature_manager = tracker.feature_manager


class Camera:
    def __init__(self, fx, fy, cx, cy, width, height, D=(0.0, 0.0, 0.0, 0.0, 0.0)):
        self.fx, self.fy, self.cx, self.cy = float(fx), float(fy), float(cx), float(cy)
        self.width, self.height = int(width), int(height)
        self.D = np.array(D, dtype=float)
        self.is_distorted = np.linalg.norm(self.D) > 1e-10
        self.K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], dtype=np.float64)
        self.bf = None

    def undistort_points(self, uvs):
        if not self.is_distorted:
            return np.asarray(uvs).copy()
        pts = np.asarray(uvs, dtype=np.float64).reshape(-1, 1, 2)
        return cv2.undistortPoints(pts, self.K, self.D, P=self.K).reshape(-1, 2)


class Frame:
    _next_id = 0

    def __init__(self, camera, img=None, pose=None, id=None):
        self.camera = camera
        self._Tcw = np.eye(4) if pose is None else np.array(pose, dtype=np.float64)
        self.id = Frame._next_id if id is None else id
        Frame._next_id += 1
        self.is_keyframe = False
        self.kps = self.kpsu = self.octaves = self.sizes = self.angles = self.des = None
        self.kps_ur = None
        self.points = None
        self.outliers = None
        if img is not None:
            kps, self.des = FeatureTrackerShared.feature_tracker.detectAndCompute(img)
            if kps is not None and len(kps) > 0:
                data = np.array([[k.pt[0], k.pt[1], k.octave, k.size, k.angle] for k in kps], dtype=np.float32)
                self.kps = data[:, :2]
                self.octaves = np.uint8(data[:, 2])
                self.sizes, self.angles = data[:, 3], data[:, 4]
                self.kpsu = self.camera.undistort_points(self.kps)
                self.points = np.full(len(kps), None, dtype=object)
                self.outliers = np.full(len(kps), False, dtype=bool)

    @classmethod
    def from_arrays(cls, camera, kps, Tcw, octaves=None):
        """A frame whose keypoints are given (no detector), as after Frame.__init__ on an image."""
        f = cls(camera, None, Tcw)
        f.kps = np.asarray(kps, dtype=np.float32)
        f.kpsu = camera.undistort_points(f.kps)
        f.octaves = np.zeros(len(kps), np.uint8) if octaves is None else np.asarray(octaves, np.uint8)
        f.points = np.full(len(kps), None, dtype=object)
        f.outliers = np.full(len(kps), False, dtype=bool)
        return f

    def __hash__(self):
        return self.id

    def __eq__(self, other):
        return isinstance(other, Frame) and self.id == other.id

    def Tcw(self):
        return self._Tcw.copy()

    def pose(self):
        return self._Tcw.copy()

    def update_pose(self, pose):
        self._Tcw = np.array(pose, dtype=np.float64)

    def get_point_match(self, idx):
        return self.points[idx]

    def set_point_match(self, p, idx):
        self.points[idx] = p

    def remove_point_match(self, idx):
        self.points[idx] = None

    def get_points(self):
        return self.points.copy()


class KeyFrame(Frame):
    def __init__(self, frame, img=None, kid=None):
        super().__init__(frame.camera, None, frame.pose(), frame.id)
        self.is_keyframe = True
        self.kid = kid
        self._is_bad = False
        self.lba_count = 0
        self.kps, self.kpsu, self.octaves = frame.kps, frame.kpsu, frame.octaves
        self.sizes, self.angles, self.des, self.kps_ur = frame.sizes, frame.angles, frame.des, frame.kps_ur
        self.points = frame.get_points()
        self.outliers = np.full(len(self.kpsu), False, dtype=bool)

    def is_bad(self):
        return self._is_bad


class MapPoint:
    global_lock = threading.Lock()
    _next_id = 0

    def __init__(self, position):
        self.id = MapPoint._next_id
        MapPoint._next_id += 1
        self._pt = np.asarray(position, dtype=np.float64)
        self._observations = {}
        self._is_bad = False
        self.normal_updates = []  # record of update_normal_and_depth(force) calls (test probe)

    def __hash__(self):
        return self.id

    def __eq__(self, other):
        return isinstance(other, MapPoint) and self.id == other.id

    def pt(self):
        return self._pt.copy()

    def is_bad(self):
        return self._is_bad

    def observations(self):
        return list(self._observations.items())

    def add_observation(self, kf, idx):
        if kf in self._observations:
            return False
        self._observations[kf] = idx
        kf.set_point_match(self, idx)
        return True

    def remove_observation(self, kf, idx=None, map_no_lock=False):
        if self._observations.pop(kf, None) is not None and idx is not None:
            kf.remove_point_match(idx)
        if len(self._observations) <= 2:
            self._is_bad = True

    def update_position(self, position):
        self._pt = np.asarray(position, dtype=np.float64)

    def update_normal_and_depth(self, frame=None, idxf=None, force=False):
        self.normal_updates.append(force)
