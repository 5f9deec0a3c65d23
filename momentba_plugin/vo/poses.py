"""Small pose helpers for the VO host (4x4 rigid motions, float64)."""
from __future__ import annotations

import numpy as np

from momentba_plugin.geometry.lie import se3_exp, se3_log


def orthonormalised(T: np.ndarray) -> np.ndarray:
    """T with its rotation projected onto SO(3) (SVD). Products of many solver updates drift off
    the group (about 1e-7 per keyframe was seen), and the solvers refuse poses beyond 1e-6."""
    U, _, Vt = np.linalg.svd(T[:3, :3])
    R = U @ Vt
    if np.linalg.det(R) < 0:
        R = U @ np.diag([1.0, 1.0, -1.0]) @ Vt
    out = np.array(T, dtype=np.float64)
    out[:3, :3] = R
    return out


def power(V: np.ndarray, s: float) -> np.ndarray:
    """V^s for a rigid motion V (4, 4), through the SE(3) logarithm (s may be fractional)."""
    return se3_exp(s * se3_log(V))
