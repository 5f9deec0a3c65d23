"""Per-keypoint covariances on pyslam Frames and KeyFrames: ``kps_cov`` / ``kps_info``.

``frame.kps_cov`` (N, 2, 2) float64 px^2 and ``frame.kps_info`` = its inverse (px^-2) run parallel
to ``frame.kps`` / ``frame.kpsu`` and are expressed in the *undistorted* pixels ``kpsu`` that
pyslam's optimizer compares with projections: ``Sigma_u = J Sigma_d J^T`` with J the undistortion
Jacobian at the distorted keypoint (`PinholeCamera.undistortion_jacobian`). A row of NaN means
"no covariance for this keypoint"; the optimizer then falls back to ``inv_level_sigmas2[octave]``.

How a covariance reaches its frame: pyslam's ``Frame.__init__(camera, img, ...)`` calls
``feature_tracker.detectAndCompute(img)`` and keeps only ``pt, octave, size, angle`` of each
``cv2.KeyPoint``. The MomentBA tracker records each detection (`Detection`: the keypoint list and
the (N, 2, 2) distorted-image covariances, indexed by ``cv2.KeyPoint.class_id``) under the image
it came from; `install` wraps ``Frame.__init__`` so that, once pyslam has built the frame, the
detection of that same image object is looked up and attached (`attach_detection`), and wraps
``KeyFrame.__init__`` so that a keyframe shares its frame's arrays (`copy_to_keyframe`), as it
shares ``kps`` and ``kpsu``. Read against pyslam commit e7a0628acc71469a950096fa267d9bf76d22a04f
(``pyslam/slam/frame.py``, ``keyframe.py``).
"""
from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from momentba_plugin.errors import ConfigError
from momentba_plugin.geometry.camera import PinholeCamera

log = logging.getLogger(__name__)


@dataclass
class Detection:
    """One ``detectAndCompute`` result: ``keypoints`` (list of cv2.KeyPoint, class_id = row of
    ``cov``) and ``cov`` (N, 2, 2) float64 px^2 in the distorted image the keypoints lie in."""

    keypoints: list
    cov: np.ndarray


def camera_of(pyslam_camera) -> PinholeCamera:
    """Our camera model for a pyslam camera (fx, fy, cx, cy, width, height, D = OpenCV k1 k2 p1 p2 [k3])."""
    c = pyslam_camera
    D = np.zeros(0) if getattr(c, "D", None) is None else np.asarray(c.D, dtype=np.float64).ravel()
    distorted = D.size > 0 and np.linalg.norm(D) > 1e-10
    if distorted and D.size not in (4, 5):
        raise ConfigError(f"camera.D: expected 4 or 5 radtan coefficients (k1, k2, p1, p2[, k3]), got {D.size}")
    return PinholeCamera(c.fx, c.fy, c.cx, c.cy, c.width, c.height, "radtan" if distorted else "none",
                         tuple(D) if distorted else (), source="pyslam camera")


def undistorted_covariances(pyslam_camera, kps_distorted, cov_distorted) -> np.ndarray:
    """``J Sigma_d J^T`` (N, 2, 2) px^2 in undistorted pixels for keypoints (N, 2) in the distorted image."""
    cov = np.asarray(cov_distorted, dtype=np.float64)
    cam = camera_of(pyslam_camera)
    if not cam.is_distorted or len(cov) == 0:
        return cov.copy()
    J = cam.undistortion_jacobian(np.asarray(kps_distorted, dtype=np.float64))
    return J @ cov @ np.swapaxes(J, 1, 2)


def set_covariances(frame, cov_undistorted) -> None:
    """Set ``frame.kps_cov`` (N, 2, 2) px^2 and ``frame.kps_info`` (its inverse, NaN rows kept NaN)."""
    cov = np.ascontiguousarray(cov_undistorted, dtype=np.float64)
    n = 0 if frame.kps is None else len(frame.kps)
    if cov.shape != (n, 2, 2):
        raise ConfigError(f"frame {getattr(frame, 'id', '?')}: kps_cov must be ({n}, 2, 2), parallel to kps; "
                          f"got {cov.shape}")
    info = np.full_like(cov, np.nan)
    ok = np.isfinite(cov).all(axis=(1, 2))
    if ok.any():
        info[ok] = np.linalg.inv(cov[ok])
    frame.kps_cov, frame.kps_info = cov, info


def attach_detection(frame, detection: Detection | None) -> bool:
    """Attach a recorded detection to a freshly built pyslam frame. Returns whether it was attached.

    The rows are ordered by the keypoints' ``class_id`` and checked against ``frame.kps`` (positions
    to 1e-3 px); a mismatch, or no detection, leaves ``kps_cov`` / ``kps_info`` at None with a
    warning (the optimizer then uses pyslam's octave weighting for this frame).
    """
    frame.kps_cov, frame.kps_info = None, None
    if frame.kps is None or len(frame.kps) == 0:
        return False
    if detection is None:
        log.warning("frame %s: no MomentBA detection recorded for its image; its keypoints get pyslam's "
                    "octave weights", getattr(frame, "id", "?"))
        return False
    rows = np.array([kp.class_id for kp in detection.keypoints], dtype=np.int64)
    pts = np.array([kp.pt for kp in detection.keypoints], dtype=np.float64).reshape(-1, 2)
    kps = np.asarray(frame.kps, dtype=np.float64)
    if len(rows) != len(kps) or rows.min() < 0 or rows.max() >= len(detection.cov) or \
            np.abs(pts - kps).max() > 1e-3:
        log.warning("frame %s: its %d keypoints do not match the recorded detection (%d keypoints); its "
                    "keypoints get pyslam's octave weights", getattr(frame, "id", "?"), len(kps), len(rows))
        return False
    set_covariances(frame, undistorted_covariances(frame.camera, kps, detection.cov[rows]))
    return True


def copy_to_keyframe(keyframe, frame) -> None:
    """Share the frame's ``kps_cov`` / ``kps_info`` with the keyframe made from it (None if it has none)."""
    keyframe.kps_cov = getattr(frame, "kps_cov", None)
    keyframe.kps_info = getattr(frame, "kps_info", None)
