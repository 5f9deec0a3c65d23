"""MomentBA: correspondence covariances from second-order response moments, and a g2o-free,
differentiable anisotropic bundle adjustment for monocular visual odometry.

The public names below are imported lazily, so `import momentba_plugin` stays cheap (no torch
until a name that needs it is used).
"""
from __future__ import annotations

import importlib

from momentba_plugin.errors import (  # noqa: F401  (re-exported)
    ConfigError,
    DatasetError,
    GeometryError,
    MomentBAError,
    SolverError,
)

__version__ = "0.1.0"

#: public name -> module that defines it
_PUBLIC = {
    "load_sequence": "momentba_plugin.io",
    "Sequence": "momentba_plugin.io.base",
    "Frame": "momentba_plugin.io.base",
    "PinholeCamera": "momentba_plugin.geometry.camera",
    "moment_covariance": "momentba_plugin.covariance",
    "SimilarityTracker": "momentba_plugin.frontend",
    "solve_ba": "momentba_plugin.ba",
    "ba_layer": "momentba_plugin.ba",
    "VisualOdometry": "momentba_plugin.vo",
    "rpe": "momentba_plugin.metrics",
    "ate": "momentba_plugin.metrics",
}

__all__ = sorted(_PUBLIC) + ["MomentBAError", "DatasetError", "ConfigError", "GeometryError", "SolverError"]


def __getattr__(name):
    if name in _PUBLIC:
        return getattr(importlib.import_module(_PUBLIC[name]), name)
    raise AttributeError(f"module 'momentba_plugin' has no attribute {name!r}")
