"""adapters.pyslam.install / uninstall against pyslam's module layout.

pyslam read at luigifreda/pyslam commit e7a0628acc71469a950096fa267d9bf76d22a04f: map.py and
tracking.py look the optimizer functions up on the module (``from . import optimizer_g2o`` /
``from pyslam.slam import optimizer_g2o``), relocalizer.py binds ``pose_optimization`` at import,
``pyslam.slam.USE_CPP`` follows ``PYSLAM_USE_CPP`` (else ``Parameters.USE_CPP_CORE``), Frame.__init__
runs the shared tracker's detectAndCompute, KeyFrame(frame) shares the frame's keypoint arrays.
The stand-in modules below reproduce that layout with `pyslam_contract` objects; the last test
imports the real pyslam when it is installed.
"""
import importlib.util
import sys
import types

import numpy as np
import pytest

import adapters.pyslam as adapter
from adapters.pyslam import optimizer
from adapters.pyslam.tracker import MomentBAFeatureTracker
from momentba_plugin.errors import ConfigError
from momentba_plugin.synth import render_sequence

import pyslam_contract as pc


def original_lba(*args, **kwargs):
    return "g2o-lba"


def original_lba_parallel(*args, **kwargs):
    return "g2o-lba-process"


def original_pose(*args, **kwargs):
    return "g2o-pose"


def original_factory(**kwargs):
    return ("pyslam-factory", kwargs)


@pytest.fixture
def fake_pyslam(monkeypatch):
    """A stand-in pyslam package in sys.modules with pyslam's names and import bindings."""
    monkeypatch.delenv("PYSLAM_USE_CPP", raising=False)
    mods = {}

    def module(name, **attrs):
        m = types.ModuleType(name)
        m.__dict__.update(attrs)
        monkeypatch.setitem(sys.modules, name, m)
        mods[name] = m
        return m

    params = type("Parameters", (), dict(USE_CPP_CORE=False, kUseLoopClosing=False,
                                         kMaxOutliersRatioInPoseOptimization=0.9))
    module("pyslam")
    module("pyslam.config", cfg=None)  # imported first: its Config() puts pyslam's native modules on sys.path
    module("pyslam.config_parameters", Parameters=params)
    opt = module("pyslam.slam.optimizer_g2o", local_bundle_adjustment=original_lba,
                 local_bundle_adjustment_parallel=original_lba_parallel, pose_optimization=original_pose)
    module("pyslam.slam", USE_CPP=False, optimizer_g2o=opt)
    module("pyslam.slam.frame", Frame=pc.Frame)
    module("pyslam.slam.keyframe", KeyFrame=pc.KeyFrame)
    module("pyslam.slam.feature_tracker_shared", FeatureTrackerShared=pc.FeatureTrackerShared)
    module("pyslam.local_features.feature_tracker", feature_tracker_factory=original_factory)
    module("pyslam.local_features.feature_tracker_configs",
           FeatureTrackerConfigs=type("FeatureTrackerConfigs", (), dict(ORB2=dict(tracker_type="DES_BF"))))
    module("pyslam.slam.relocalizer", pose_optimization=original_pose)  # bound at import, as relocalizer.py
    module("main_slam_script", feature_tracker_factory=original_factory)  # a user script's `from ... import`
    yield mods
    adapter.uninstall()


def test_install_patches_every_binding_and_uninstall_restores(fake_pyslam):
    m = fake_pyslam
    frame_init, keyframe_init = pc.Frame.__init__, pc.KeyFrame.__init__
    adapter.install()
    assert adapter.is_installed()
    opt = m["pyslam.slam.optimizer_g2o"]
    assert opt.local_bundle_adjustment is optimizer.local_bundle_adjustment
    assert opt.local_bundle_adjustment_parallel is optimizer.local_bundle_adjustment_parallel
    assert opt.pose_optimization is optimizer.pose_optimization
    assert m["pyslam.slam.relocalizer"].pose_optimization is optimizer.pose_optimization
    factory = m["pyslam.local_features.feature_tracker"].feature_tracker_factory
    assert m["main_slam_script"].feature_tracker_factory is factory
    configs = m["pyslam.local_features.feature_tracker_configs"].FeatureTrackerConfigs
    assert factory(**configs.ORB2) == ("pyslam-factory", configs.ORB2)  # other trackers: pyslam's own
    tracker = factory(**dict(configs.MOMENTBA_NCC, num_features=80))
    assert isinstance(tracker, MomentBAFeatureTracker)

    # end to end on the stand-ins: a frame built from an image carries kps_cov, its keyframe shares it
    pc.FeatureTrackerShared.set_feature_tracker(tracker)
    img = render_sequence("room", 1, seed=5, width=160, height=120, noise_sigma=0.0).render(0).image
    frame = pc.Frame(pc.Camera(80.0, 80.0, 79.5, 59.5, 160, 120), img)
    assert frame.kps_cov.shape == (len(frame.kps), 2, 2)
    kf = pc.KeyFrame(frame, kid=0)
    assert kf.kps_info is frame.kps_info
    assert pc.Frame(frame.camera, None).kps_cov is None

    adapter.uninstall()
    assert not adapter.is_installed()
    assert opt.local_bundle_adjustment is original_lba and opt.pose_optimization is original_pose
    assert opt.local_bundle_adjustment_parallel is original_lba_parallel
    assert m["pyslam.slam.relocalizer"].pose_optimization is original_pose
    assert m["main_slam_script"].feature_tracker_factory is original_factory
    assert not hasattr(configs, "MOMENTBA_NCC")
    assert pc.Frame.__init__ is frame_init and pc.KeyFrame.__init__ is keyframe_init


@pytest.mark.parametrize("env", ["true", "1", "ON"])
def test_install_refuses_cpp_core_from_env(fake_pyslam, monkeypatch, env):
    monkeypatch.setenv("PYSLAM_USE_CPP", env)
    with pytest.raises(adapter.PyslamCppCoreError, match="PYSLAM_USE_CPP=false"):
        adapter.install()
    assert not adapter.is_installed()
    assert fake_pyslam["pyslam.slam.optimizer_g2o"].local_bundle_adjustment is original_lba


def test_install_refuses_cpp_core_from_parameters(fake_pyslam):
    fake_pyslam["pyslam.config_parameters"].Parameters.USE_CPP_CORE = True
    with pytest.raises(adapter.PyslamCppCoreError, match="USE_CPP_CORE"):
        adapter.install()


def test_env_false_wins_over_parameters(fake_pyslam, monkeypatch):
    fake_pyslam["pyslam.config_parameters"].Parameters.USE_CPP_CORE = True
    monkeypatch.setenv("PYSLAM_USE_CPP", "false")
    adapter.install()
    assert adapter.is_installed()


def test_install_refuses_loaded_cpp_optimizer(fake_pyslam):
    fake_pyslam["pyslam.slam"].optimizer_g2o = type("OptimizerG2o", (), {})  # what cpp_core exposes
    with pytest.raises(adapter.PyslamCppCoreError):
        adapter.install()
    assert issubclass(adapter.PyslamCppCoreError, ConfigError)


def test_install_without_pyslam_names_the_fix(monkeypatch):
    monkeypatch.delenv("PYSLAM_USE_CPP", raising=False)
    for name in [n for n in sys.modules if n == "pyslam" or n.startswith("pyslam.")] + ["pyslam"]:
        monkeypatch.setitem(sys.modules, name, None)  # import of pyslam fails (also where it was imported)
    try:
        with pytest.raises(adapter.PyslamImportError, match="PYTHONPATH"):
            adapter.install()
    finally:
        adapter.uninstall()


def test_install_imports_pyslam_config_first(fake_pyslam, monkeypatch):
    """pyslam.slam needs the native modules that importing pyslam.config puts on the path."""
    order = []
    real_import = adapter.importlib.import_module
    monkeypatch.setattr(adapter.importlib, "import_module", lambda name: order.append(name) or real_import(name))
    adapter.install()
    assert order.index("pyslam.config") < order.index("pyslam.slam")


@pytest.mark.parametrize("failure", [AttributeError("'NoneType' object has no attribute 'items'"),
                                     SystemExit(1), RuntimeError("boom")])
def test_every_import_failure_is_a_momentba_error(fake_pyslam, monkeypatch, failure):
    """pyslam masks a missing native module as an AttributeError and exits when its C++ core is
    missing; install() turns each into a PyslamImportError naming the module."""
    def fail(name):
        raise failure

    monkeypatch.delitem(sys.modules, "pyslam.slam.frame")
    real_import = adapter.importlib.import_module
    monkeypatch.setattr(adapter.importlib, "import_module",
                        lambda name: fail(name) if name == "pyslam.slam.frame" else real_import(name))
    with pytest.raises(adapter.PyslamImportError, match="cannot import pyslam.slam.frame") as info:
        adapter.install()
    if isinstance(failure, AttributeError):
        assert "import pyslam.config before pyslam.slam" in str(info.value)
    assert not adapter.is_installed()


def test_install_names_a_missing_pyslam_function(fake_pyslam):
    del fake_pyslam["pyslam.slam.optimizer_g2o"].pose_optimization
    with pytest.raises(ConfigError, match="pyslam.slam.optimizer_g2o has no pose_optimization"):
        adapter.install()
    assert not adapter.is_installed()


@pytest.mark.skipif(importlib.util.find_spec("pyslam") is None,
                    reason="pyslam is not installed here (optional: put luigifreda/pyslam on PYTHONPATH with "
                           "PYSLAM_USE_CPP=false to run the adapters on the real modules)")
def test_real_pyslam_modules(monkeypatch):
    monkeypatch.setenv("PYSLAM_USE_CPP", "false")
    adapter.install()
    try:
        import pyslam.slam.optimizer_g2o as opt
        from pyslam.local_features.feature_tracker import feature_tracker_factory
        from pyslam.local_features.feature_tracker_configs import FeatureTrackerConfigs
        from pyslam.slam.feature_tracker_shared import FeatureTrackerShared

        assert opt.local_bundle_adjustment is optimizer.local_bundle_adjustment
        tracker = feature_tracker_factory(**dict(FeatureTrackerConfigs.MOMENTBA_NCC, num_features=100))
        FeatureTrackerShared.set_feature_tracker(tracker, force=True)
        img = render_sequence("room", 1, seed=5, width=160, height=120).render(0).image
        kps, des = tracker.detectAndCompute(img)
        assert len(kps) == len(des) > 0
        assert np.all(FeatureTrackerShared.feature_manager.inv_level_sigmas2[[k.octave for k in kps]] > 0)
    finally:
        adapter.uninstall()
