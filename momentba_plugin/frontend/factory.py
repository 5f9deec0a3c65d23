"""One switch over every front-end: make_frontend("learned" | "ncc" | "orb" | "lk", ...)."""
from __future__ import annotations

from momentba_plugin.errors import ConfigError

FRONTENDS = ("learned", "ncc", "orb", "lk")


def make_frontend(kind: str, num_features: int = 1000, covariance: str = "anisotropic", **options):
    """A front-end with .detect(image) and .track(ref, cur, ref_kps, predicted=None) -> TrackResult.
    `covariance` applies to the similarity trackers; ORB and LK have fixed covariance models."""
    if kind in ("learned", "ncc"):
        from momentba_plugin.frontend.tracker import SimilarityTracker
        return SimilarityTracker(kind, num_features, covariance, **options)
    if kind == "orb":
        from momentba_plugin.frontend.orb import OrbFrontend
        return OrbFrontend(num_features, **_known(options, kind))
    if kind == "lk":
        from momentba_plugin.frontend.lk import LKFrontend
        return LKFrontend(num_features, **_known(options, kind))
    raise ConfigError(f"front-end {kind!r}: expected one of {', '.join(FRONTENDS)}")


def _known(options, kind):
    import inspect

    from momentba_plugin.frontend import lk, orb
    cls = orb.OrbFrontend if kind == "orb" else lk.LKFrontend
    allowed = set(inspect.signature(cls.__init__).parameters) - {"self", "num_features"}
    unknown = sorted(set(options) - allowed)
    if unknown:
        raise ConfigError(f"{kind} front-end: unknown option(s) {', '.join(unknown)}; known: {', '.join(sorted(allowed))}")
    return options
