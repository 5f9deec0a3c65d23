"""Front-ends: detector, similarity trackers (`ncc`, `learned`), ORB and LK baselines.

`SimilarityTracker` (DESIGN.md) is the main entry; `make_frontend(kind)` builds any of them behind
the same detect/track interface. Heavy modules (torch, the network) load on first use.
"""
from momentba_plugin.frontend.factory import FRONTENDS, make_frontend
from momentba_plugin.frontend.result import TrackResult


def __getattr__(name):
    import importlib
    where = {"SimilarityTracker": "tracker", "PreparedImage": "tracker", "TrackerOptions": "tracker",
             "OrbFrontend": "orb", "LKFrontend": "lk", "DetectorOptions": "detector",
             "select_keypoints": "detector", "load_network": "learned"}
    if name in where:
        return getattr(importlib.import_module(f"momentba_plugin.frontend.{where[name]}"), name)
    raise AttributeError(f"module 'momentba_plugin.frontend' has no attribute {name!r}")


__all__ = ["FRONTENDS", "make_frontend", "TrackResult", "SimilarityTracker", "PreparedImage", "TrackerOptions",
           "OrbFrontend", "LKFrontend", "DetectorOptions", "select_keypoints", "load_network"]
