"""MomentBA inside pyslam (github luigifreda/pyslam), without forking it: `install()` patches
pyslam's Python modules at run time, `uninstall()` puts everything back.

Read against pyslam commits e7a0628acc71469a950096fa267d9bf76d22a04f and
8a7b88b9e6be3f823d4330122ab6c7b3dcc89b8c (`PYSLAM_COMMITS`; run inside the real 8a7b88b by
``make test-pyslam``). What `install` replaces:

- ``pyslam.slam.optimizer_g2o.local_bundle_adjustment`` / ``local_bundle_adjustment_parallel`` /
  ``pose_optimization`` -> `adapters.pyslam.optimizer` (MomentBA solvers, per-keypoint 2x2
  information). pyslam looks these up as module attributes (map.py ``from . import
  optimizer_g2o``; tracking.py ``from pyslam.slam import optimizer_g2o``) and binds one by name
  (relocalizer.py ``pose_optimization = ... optimizer_g2o.pose_optimization``): every module already
  imported that holds one of the original objects under any name gets the replacement too.
- ``pyslam.local_features.feature_tracker.feature_tracker_factory`` (and its imported bindings)
  -> `config.wrap_factory` (``tracker_type="MOMENTBA"`` builds `MomentBAFeatureTracker`);
  ``FeatureTrackerConfigs.MOMENTBA_NCC`` / ``MOMENTBA_LEARNED`` are added.
- ``Frame.__init__`` / ``KeyFrame.__init__`` are wrapped to attach ``kps_cov`` / ``kps_info``
  (`attach`).

The replacements only matter on pyslam's Python core. With the C++ core (``PYSLAM_USE_CPP=true``,
or ``Parameters.USE_CPP_CORE = True`` without the variable) tracking, mapping and optimisation
run in C++ and never call them, so `install` refuses with `PyslamCppCoreError`.

Import order: ``pyslam.config`` first. Importing it builds pyslam's ``Config()``, which puts
``cpp/lib`` (pyslam_utils, ...) and ``thirdparty/g2opy/lib`` on ``sys.path``; without it
``pyslam.slam`` fails on a native module, and pyslam reports that as ``AttributeError: 'NoneType'
object has no attribute 'items'`` (``pyslam/slam/cpp/__init__.py``). Every failure while importing
pyslam (an exception, or pyslam's own ``sys.exit``) becomes a `PyslamImportError` naming the module.
"""
from __future__ import annotations

import importlib
import inspect
import logging
import os
import sys

from momentba_plugin.errors import ConfigError

log = logging.getLogger(__name__)

#: pyslam commits the adapters were read against; the last one is built and run by ``make test-pyslam``
PYSLAM_COMMITS = ("e7a0628acc71469a950096fa267d9bf76d22a04f", "8a7b88b9e6be3f823d4330122ab6c7b3dcc89b8c")
PYSLAM_COMMIT = PYSLAM_COMMITS[-1]  #: the pyslam commit tested for real

#: imported in this order (a dict keeps it): pyslam.config first, see the module docstring
_MODULES = dict(config="pyslam.config", params="pyslam.config_parameters", slam="pyslam.slam",
                optimizer="pyslam.slam.optimizer_g2o",
                frame="pyslam.slam.frame", keyframe="pyslam.slam.keyframe",
                shared="pyslam.slam.feature_tracker_shared", tracker="pyslam.local_features.feature_tracker",
                configs="pyslam.local_features.feature_tracker_configs")
_TRUE = ("true", "1", "yes", "on")


class PyslamCppCoreError(ConfigError):
    """pyslam runs its C++ core, which the Python-level adapters cannot reach."""


class PyslamImportError(ConfigError):
    """A pyslam module could not be imported (not on the path, or a native module of it missing)."""


_installed: dict | None = None


def cpp_core_requested() -> bool:
    """Whether pyslam will select its C++ core: ``PYSLAM_USE_CPP`` when set (as pyslam/slam/__init__.py
    reads it), else ``pyslam.config_parameters.Parameters.USE_CPP_CORE``."""
    env = os.environ.get("PYSLAM_USE_CPP")
    if env is not None:
        return env.strip().lower() in _TRUE
    return bool(getattr(_import(_MODULES["params"]).Parameters, "USE_CPP_CORE", False))


def _refuse_cpp(reason: str):
    raise PyslamCppCoreError(
        f"pyslam's C++ core is selected ({reason}); the MomentBA adapters replace pyslam's Python tracker, "
        "local BA and pose optimisation, which the C++ core never calls. Run pyslam with PYSLAM_USE_CPP=false "
        "(or set USE_CPP_CORE = False in pyslam/config_parameters.py) before importing pyslam.slam")


def _import(name: str):
    try:
        return importlib.import_module(name)
    except (Exception, SystemExit) as exc:  # pyslam calls sys.exit(1) when its C++ core is missing
        what = f"exit status {exc.code}" if isinstance(exc, SystemExit) else f"{type(exc).__name__}: {exc}"
        hint = ""
        if isinstance(exc, AttributeError) and "'NoneType' object has no attribute 'items'" in str(exc):
            hint = (" (pyslam masks a missing native module such as g2o or pyslam_utils this way: build pyslam "
                    "with shared/pyslam/build.sh and import pyslam.config before pyslam.slam)")
        raise PyslamImportError(
            f"adapters.pyslam: cannot import {name} ({what}){hint}; put pyslam's repository and its stubs on "
            "PYTHONPATH and activate its environment, e.g. `source $PYSLAM_HOME/env.sh` "
            "(see adapters/pyslam/README.md)") from exc


def _import_pyslam() -> dict:
    return {key: _import(name) for key, name in _MODULES.items()}


def _attr(module, name: str):
    """``module.name``, or a ConfigError saying which pyslam name the adapters did not find."""
    try:
        return getattr(module, name)
    except AttributeError:
        raise ConfigError(f"adapters.pyslam: {module.__name__} has no {name}; the adapters were read against "
                          f"pyslam commits {', '.join(c[:7] for c in PYSLAM_COMMITS)} (see adapters/pyslam/README.md)") \
            from None


def _rebind(replacements: dict, patches: list) -> None:
    """Replace every module-level binding of an original object (identity) by its replacement."""
    originals = {id(orig): (orig, new) for orig, new in replacements.items()}
    for module in list(sys.modules.values()):
        namespace = getattr(module, "__dict__", None)
        if not isinstance(namespace, dict) or getattr(module, "__name__", "").startswith("adapters.pyslam"):
            continue
        for name, value in list(namespace.items()):
            hit = originals.get(id(value))
            if hit is not None and value is hit[0]:
                setattr(module, name, hit[1])
                patches.append((module, name, value))


def _frame_init(original, tracker_of):
    from adapters.pyslam.attach import attach_detection

    signature = inspect.signature(original)

    def __init__(self, *args, **kwargs):
        original(self, *args, **kwargs)
        img = signature.bind(self, *args, **kwargs).arguments.get("img")
        tracker = tracker_of()
        if img is None or tracker is None:
            self.kps_cov, self.kps_info = None, None
        else:
            attach_detection(self, tracker.detection_for(img))

    __init__.momentba_wrapped = original
    return __init__


def _keyframe_init(original):
    from adapters.pyslam.attach import copy_to_keyframe

    signature = inspect.signature(original)

    def __init__(self, *args, **kwargs):
        original(self, *args, **kwargs)
        copy_to_keyframe(self, signature.bind(self, *args, **kwargs).arguments["frame"])

    __init__.momentba_wrapped = original
    return __init__


def install() -> None:
    """Patch pyslam (Python core) to use the MomentBA tracker config, covariances and local BA.

    Call after ``import pyslam...`` setup and before building ``Slam`` (or at least before the first
    frame). Idempotent. Raises `PyslamCppCoreError` on the C++ core, `PyslamImportError` when pyslam (or a
    module it needs) cannot be imported, ConfigError when a name the adapters patch is missing; pyslam is
    left unchanged then.
    """
    global _installed
    if _installed is not None:
        return
    from adapters.pyslam import optimizer
    from adapters.pyslam.config import CONFIGS, wrap_factory
    from adapters.pyslam.tracker import MomentBAFeatureTracker

    if cpp_core_requested():
        env = os.environ.get("PYSLAM_USE_CPP")
        _refuse_cpp(f"PYSLAM_USE_CPP={env}" if env is not None else "Parameters.USE_CPP_CORE = True")
    m = _import_pyslam()
    if getattr(m["slam"], "USE_CPP", False) or not inspect.ismodule(getattr(m["slam"], "optimizer_g2o", None)):
        _refuse_cpp("pyslam.slam.USE_CPP is True / pyslam.slam.optimizer_g2o is the C++ OptimizerG2o")
    params, shared = _attr(m["params"], "Parameters"), _attr(m["shared"], "FeatureTrackerShared")
    if getattr(params, "kUseLoopClosing", False):
        log.warning("pyslam Parameters.kUseLoopClosing is True: loop closing and global BA keep pyslam's g2o "
                    "code and octave weights; the adapters are meant for kUseLoopClosing: False")
    opt = m["optimizer"]
    factory = _attr(m["tracker"], "feature_tracker_factory")
    replacements = {_attr(opt, "local_bundle_adjustment"): optimizer.local_bundle_adjustment,
                    _attr(opt, "pose_optimization"): optimizer.pose_optimization,
                    factory: wrap_factory(factory)}
    if hasattr(opt, "local_bundle_adjustment_parallel"):
        replacements[opt.local_bundle_adjustment_parallel] = optimizer.local_bundle_adjustment_parallel
    frame_cls, keyframe_cls = _attr(m["frame"], "Frame"), _attr(m["keyframe"], "KeyFrame")
    configs_cls = _attr(m["configs"], "FeatureTrackerConfigs")
    patches: list = []  # nothing is changed before every name above was found
    _rebind(replacements, patches)

    def tracker_of():
        t = shared.feature_tracker
        return t if isinstance(t, MomentBAFeatureTracker) else None

    inits = [(frame_cls, frame_cls.__dict__["__init__"]), (keyframe_cls, keyframe_cls.__dict__["__init__"])]
    frame_cls.__init__ = _frame_init(inits[0][1], tracker_of)
    keyframe_cls.__init__ = _keyframe_init(inits[1][1])
    added = [name for name in CONFIGS if not hasattr(configs_cls, name)]
    for name in added:
        setattr(configs_cls, name, dict(CONFIGS[name]))
    optimizer.configure(shared, getattr(params, "kMaxOutliersRatioInPoseOptimization", 0.9))
    _installed = dict(patches=patches, inits=inits, configs=(configs_cls, added))
    log.info("adapters.pyslam: installed (%d bindings patched)", len(patches))


def uninstall() -> None:
    """Undo `install` (bindings, Frame/KeyFrame constructors, added configs)."""
    global _installed
    if _installed is None:
        return
    from adapters.pyslam import optimizer

    for module, name, original in reversed(_installed["patches"]):
        setattr(module, name, original)
    for cls, init in _installed["inits"]:
        cls.__init__ = init
    configs_cls, added = _installed["configs"]
    for name in added:
        delattr(configs_cls, name)
    optimizer.reset()
    _installed = None


def is_installed() -> bool:
    return _installed is not None


__all__ = ["PYSLAM_COMMIT", "PYSLAM_COMMITS", "PyslamCppCoreError", "PyslamImportError", "cpp_core_requested",
           "install", "is_installed", "uninstall"]
