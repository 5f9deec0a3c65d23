"""vo/relocalisation.py: PnP + RANSAC against ground truth (known pose, known outliers), its
determinism, and the relocaliser's bookkeeping of candidate keyframes."""
import numpy as np
import pytest

from momentba_plugin.errors import ConfigError
from momentba_plugin.geometry.lie import se3_exp
from momentba_plugin.vo import config_from_dict
from momentba_plugin.vo.config import RelocalisationConfig, TrackingConfig
from momentba_plugin.vo.relocalisation import Relocaliser, pnp_ransac
from momentba_plugin.vo.simulation import GeometricWorld

K = (320.0, 320.0, 319.5, 239.5)


def _scene(seed, n=200, outlier_fraction=0.3, noise_px=0.5):
    """World points in front of a camera at a random pose, their pixels with noise, and a
    fraction of them replaced by uniform random pixels (outliers)."""
    rng = np.random.default_rng(seed)
    T = se3_exp(np.concatenate([rng.normal(0, 0.3, 3), rng.normal(0, 0.2, 3)]))
    Xc = np.column_stack([rng.uniform(-2, 2, n), rng.uniform(-1.5, 1.5, n), rng.uniform(2, 8, n)])
    xyz = (Xc - T[:3, 3]) @ T[:3, :3]  # camera -> world with T = T_cw
    fx, fy, cx, cy = K
    uv = np.column_stack([fx * Xc[:, 0] / Xc[:, 2] + cx, fy * Xc[:, 1] / Xc[:, 2] + cy]) + rng.normal(0, noise_px, (n, 2))
    bad = rng.random(n) < outlier_fraction
    uv[bad] = rng.uniform([0, 0], [640, 480], (bad.sum(), 2))
    return T, xyz, uv, ~bad


@pytest.mark.parametrize("seed", range(5))
def test_pnp_ransac_recovers_the_pose_and_the_outliers(seed):
    T, xyz, uv, good = _scene(seed)
    T_est, inl = pnp_ransac(xyz, uv, K, RelocalisationConfig())
    dR = T_est[:3, :3] @ T[:3, :3].T
    angle = np.degrees(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1)))
    # 0.5 px noise on 140 inliers at f = 320 px: the minimal-set pose is within ~0.5 deg, a few cm
    assert angle < 1.0 and np.linalg.norm(T_est[:3, 3] - T[:3, 3]) < 0.1
    assert inl[good].mean() > 0.95 and inl[~good].mean() < 0.05


def test_pnp_ransac_is_deterministic_and_refuses_too_few_points():
    T, xyz, uv, _ = _scene(0)
    cfg = RelocalisationConfig()
    a, b = pnp_ransac(xyz, uv, K, cfg), pnp_ransac(xyz, uv, K, cfg)
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])
    T_none, inl = pnp_ransac(xyz[:3], uv[:3], K, cfg)
    assert T_none is None and not inl.any()


def test_the_relocaliser_keeps_the_newest_keyframes_and_skips_those_gone():
    world = GeometricWorld(5, seed=0)
    reloc = Relocaliser(RelocalisationConfig(keyframes=2), TrackingConfig(), tracker=None, camera=world.camera)
    for kf_id in range(4):
        reloc.remember(kf_id, None, np.zeros((8, 8), np.uint8), np.arange(3), np.zeros((3, 2)))
    assert [v.kf_id for v in reloc._views] == [2, 3]

    class EmptyMap:
        keyframes = {}

    assert reloc.relocalise(None, np.zeros((8, 8), np.uint8), EmptyMap(), None) is None  # both gone: no tracker call
    reloc.forget()
    assert not reloc._views


@pytest.mark.parametrize("key, value", [("max_lost_frames", -1), ("keyframes", 0), ("min_inliers", 0),
                                        ("ransac_threshold_px", 0.0), ("ransac_confidence", 1.0),
                                        ("min_variance_px2", -1.0), ("orb_features", 0)])
def test_relocalisation_settings_outside_their_domain_are_config_errors(key, value):
    with pytest.raises(ConfigError, match=f"relocalisation.{key}"):
        config_from_dict({"relocalisation": {key: value}})
