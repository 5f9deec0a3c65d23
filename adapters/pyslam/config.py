"""Feature-tracker configurations in the style of pyslam's ``FeatureTrackerConfigs`` and the
factory hook that builds the MomentBA tracker from them.

pyslam builds its tracker with ``feature_tracker_factory(**FeatureTrackerConfigs.NAME)``
(``pyslam/local_features/feature_tracker_configs.py`` at commit
e7a0628acc71469a950096fa267d9bf76d22a04f). `install` adds the entries below as attributes of
``FeatureTrackerConfigs`` (so ``FeatureTrackerConfigs.get_config_from_name("MOMENTBA_NCC")`` finds
them) and wraps the factory with `wrap_factory`: a config with ``tracker_type == "MOMENTBA"`` makes
a `MomentBAFeatureTracker`, any other goes to pyslam's own factory.
"""
from __future__ import annotations

import functools
from dataclasses import fields

from adapters.pyslam.tracker import TRACKER_TYPE, MomentBAFeatureTracker
from momentba_plugin.errors import ConfigError
from momentba_plugin.frontend.tracker import TrackerOptions

#: eig_min = 1 px^2: no keypoint is weighted tighter than pyslam's level-0 sigma (1 px), so the 5.991
#: outlier test is never stricter than with ORB; the self-similarity moments are not calibrated against
#: cross-frame match errors (their smallest eigenvalues are ~0.01-0.1 px^2).
_COMMON = dict(num_features=1000, num_levels=1, scale_factor=1.2, sigma_level0=1.0, match_ratio_test=0.8,
               max_descriptor_distance=1.0, tracker_type=TRACKER_TYPE, covariance="anisotropic", eig_min=1.0)

#: NCC similarity, anisotropic moment covariances (no trained weights needed).
MOMENTBA_NCC = dict(_COMMON, kind="ncc")
#: Learned descriptor similarity (needs the shipped or a trained set of weights).
MOMENTBA_LEARNED = dict(_COMMON, kind="learned")

CONFIGS = {"MOMENTBA_NCC": MOMENTBA_NCC, "MOMENTBA_LEARNED": MOMENTBA_LEARNED}

#: keys pyslam's configs and callers may pass that name pyslam's own types; ignored for ours
_PYSLAM_ONLY = {"tracker_type", "detector_type", "descriptor_type"}
_TRACKER_KEYS = {"num_features", "kind", "covariance", "num_levels", "scale_factor", "sigma_level0",
                 "match_ratio_test", "max_descriptor_distance", "tracker_options"}


def build_tracker(**config) -> MomentBAFeatureTracker:
    """A `MomentBAFeatureTracker` from a config dict; unknown keys are a ConfigError. Keys not
    named in `MomentBAFeatureTracker` but in `TrackerOptions` (e.g. tau, search_radius) go to the
    SimilarityTracker."""
    options = dict(config.pop("tracker_options", None) or {})
    known_options = {f.name for f in fields(TrackerOptions)}
    for key in list(config):
        if key in _PYSLAM_ONLY:
            config.pop(key)
        elif key in known_options:
            options[key] = config.pop(key)
        elif key not in _TRACKER_KEYS:
            raise ConfigError(f"MomentBA tracker config: unknown key {key!r}; known: "
                              f"{', '.join(sorted(_TRACKER_KEYS | known_options))}")
    return MomentBAFeatureTracker(tracker_options=options, **config)


def wrap_factory(pyslam_factory):
    """pyslam's ``feature_tracker_factory`` that also understands ``tracker_type="MOMENTBA"``."""

    @functools.wraps(pyslam_factory)
    def feature_tracker_factory(*args, **kwargs):
        if kwargs.get("tracker_type") == TRACKER_TYPE:
            if args:
                raise ConfigError("MomentBA tracker config: pass the config as keywords (**config)")
            return build_tracker(**kwargs)
        return pyslam_factory(*args, **kwargs)

    feature_tracker_factory.momentba_wrapped = pyslam_factory
    return feature_tracker_factory
