"""The synthetic renderer against independent geometry: a brute-force ray caster for depth and
visibility, photometric consistency of ground-truth correspondences, labels per texture class,
anti-aliasing against a supersampled reference, trajectories inside the scenes."""
import cv2
import numpy as np
import pytest

from momentba_plugin.errors import ConfigError
from momentba_plugin.geometry.correspondence import true_correspondences
from momentba_plugin.synth import default_camera, make_scene, render_sequence, scene_names
from momentba_plugin.synth.scenes import Builder
from momentba_plugin.synth.trajectories import MOTIONS, Trajectory
from momentba_plugin.synth.world import CameraSpace

SMALL = default_camera(80, 60)
#: classes of the single-class textures (texture key -> label), as their generators define them
SINGLE_CLASS = {"plaster": 0, "sky": 0, "blobs": 1, "carpet": 1, "boards": 2, "planks": 2,
                "tiles": 3, "hospital_tiles": 3, "checker": 3, "bricks": 3, "ceiling": 3, "facade": 3}


def test_scene_names():
    names = scene_names()
    assert len(names) >= 6
    assert {"room", "corridor", "boxes", "hospital", "office", "street"} <= set(names)
    with pytest.raises(ConfigError, match="known scenes: room"):
        make_scene("moon")


def _brute_force(scene, T_wc, camera):
    """Independent ray caster: for every pixel and every rectangle, intersect ray and plane,
    keep hits inside the rectangle on its visible side; nearest wins. Returns (index, z)."""
    K_inv = np.linalg.inv(camera.K)
    u, v = np.meshgrid(np.arange(camera.width), np.arange(camera.height))
    d = (np.stack([u.ravel(), v.ravel(), np.ones(u.size)], 1) @ K_inv.T) @ T_wc[:3, :3].T  # world rays, z_cam = 1
    c = T_wc[:3, 3]
    best_z = np.full(len(d), np.inf)
    best = np.full(len(d), -1)
    for k, s in enumerate(scene.surfaces):
        n = np.cross(s.ev, s.eu)
        if n @ (c - s.p0) <= 0:
            continue
        denom = d @ n
        with np.errstate(divide="ignore", invalid="ignore"):
            z = (n @ (s.p0 - c)) / denom  # camera-frame depth, since d has unit camera z
        X = c + z[:, None] * d - s.p0
        a, b = X @ s.eu, X @ s.ev
        ok = (z > 0) & (a >= 0) & (a <= s.size[0]) & (b >= 0) & (b <= s.size[1]) & (z < best_z)
        best_z[ok], best[ok] = z[ok], k
    return best.reshape(u.shape), best_z.reshape(u.shape)


@pytest.mark.parametrize("name", ["room", "boxes", "street"])
def test_depth_and_visible_surface_match_brute_force_ray_casting(name):
    seq = render_sequence(name, 40, width=80, height=60)
    scene = seq.scene
    for i in (0, 39):
        index = scene.surface_index(seq.T_wc[i], seq.camera)
        ref_index, ref_z = _brute_force(scene, seq.T_wc[i], seq.camera)
        assert (index == ref_index).mean() > 0.995  # ties along shared edges may go either way
        _, depth, _ = scene.radiance(seq.T_wc[i], seq.camera)
        np.testing.assert_allclose(depth, ref_z, rtol=2e-4)


@pytest.mark.parametrize("name", scene_names())
def test_camera_stays_inside_every_scene_for_every_motion(name):
    """Every pixel hits a surface over whole long trajectories, and the camera space keeps
    0.3 m from every surface (so the camera is never inside furniture)."""
    scene = make_scene(name)
    lo, hi = scene.space.lo - 0.3, scene.space.hi + 0.3
    g = np.linspace(0, 1, 25)
    for s in scene.surfaces:
        P = s.p0 + g[:, None, None] * s.size[0] * s.eu + g[None, :, None] * s.size[1] * s.ev
        assert not ((P > lo) & (P < hi)).all(-1).any(), f"{name}: surface {s.texture} enters the camera space"
    for motion in MOTIONS:
        traj = Trajectory(scene.space, motion, seed=3, duration=60.0)
        T = traj.pose(np.linspace(0, 60.0, 120))
        assert ((T[:, :3, 3] >= scene.space.lo - 1e-9) & (T[:, :3, 3] <= scene.space.hi + 1e-9)).all()
        for T_wc in T[::4]:
            assert (scene.surface_index(T_wc, SMALL) >= 0).all(), f"{name}/{motion}: hole in the scene"


def test_trajectories_are_smooth_and_move():
    space = CameraSpace(np.zeros(3), np.array([4.0, 3.0, 0.5]))
    for motion, fps in (("handheld", 30), ("aggressive", 30), ("car", 10)):
        T = Trajectory(space, motion, seed=0, duration=20).pose(np.arange(0, 20, 1 / fps))
        step = np.linalg.norm(np.diff(T[:, :3, 3], axis=0), axis=1)
        cos = (np.einsum("nij,nij->n", T[1:, :3, :3], T[:-1, :3, :3]) - 1) / 2
        angle = np.degrees(np.arccos(np.clip(cos, -1, 1)))
        assert step.max() < 0.5 and step.sum() > 2.0, motion
        assert angle.max() < (10.0 if motion == "aggressive" else 2.0), motion
        if motion == "aggressive":
            assert angle.max() > 3.0  # fast rotations, as promised


def _ncc(a, b):
    a, b = a - a.mean(), b - b.mean()
    den = np.sqrt((a * a).sum() * (b * b).sum())
    return float((a * b).sum() / den) if den > 0 else 0.0


def _patch_scores(seq, k, rng, warped, n=600):
    """NCC between 9x9 patches around random pixels of frame k and frame k+1 at their true
    correspondences: a patch centred on the corresponding point (warped=False) or the image
    sampled at the true correspondence of every patch pixel (warped=True). Textureless patches
    (std < 2 grey levels) are checked for equal brightness instead."""
    a, b = seq.render(k), seq.render(k + 1)
    W, H = seq.camera.width, seq.camera.height
    uv = np.stack([rng.integers(6, W - 6, n), rng.integers(6, H - 6, n)], 1).astype(float)
    off = np.stack(np.meshgrid(np.arange(-4, 5), np.arange(-4, 5)), -1).reshape(-1, 2)
    pts = (uv[:, None, :] + off[None]).reshape(-1, 2)
    uv_b, vis = true_correspondences(pts, a.depth, seq.T_wc[k], seq.T_wc[k + 1], seq.camera, depth_b=b.depth)
    uv_b, vis = uv_b.reshape(n, 81, 2), vis.reshape(n, 81)
    centre = uv_b[:, 40]
    ok = vis[:, 40] & (centre[:, 0] > 6) & (centre[:, 0] < W - 7) & (centre[:, 1] > 6) & (centre[:, 1] < H - 7)
    if warped:
        ok &= vis.all(1)
    img_a, img_b = a.image.astype(np.float32), b.image.astype(np.float32)
    scores, flat_ok, residual = [], [], []
    for (u, v), q in zip(uv[ok].astype(int), uv_b[ok]):
        pa = img_a[v - 4:v + 5, u - 4:u + 5]
        if warped:
            m = q.reshape(9, 9, 2).astype(np.float32)
            pb = cv2.remap(img_b, m[..., 0], m[..., 1], cv2.INTER_LINEAR)
        else:
            pb = cv2.getRectSubPix(img_b, (9, 9), (float(q[40, 0]), float(q[40, 1])))
        if pa.std() < 2.0:
            flat_ok.append(abs(pa.mean() - pb.mean()) < 6.0)
        else:
            scores.append(_ncc(pa, pb))
            residual.append(np.abs(pa - pb).mean())
    return np.array(scores), np.array(flat_ok, bool), ok.mean(), np.array(residual)


RESIDUAL_LIMIT = {"handheld": 1.2, "aggressive": 1.5, "car": 1.4}  # grey levels


@pytest.mark.parametrize("name,motion", [("room", "handheld"), ("hospital", "handheld"), ("corridor", "handheld"),
                                         ("boxes", "aggressive"), ("street", "car"), ("warehouse", "car")])
def test_true_correspondences_land_on_the_same_texture(name, motion):
    seq = render_sequence(name, 12, motion=motion, width=320, height=240, noise_sigma=0,
                          exposure_jitter=0, vignetting=0)
    rng = np.random.default_rng(0)
    # plain 9x9 patches for camera-like motion; per-pixel warped patches when the car's 0.8 m
    # per frame foreshortens the road too much for an unwarped patch
    warped = motion == "car"
    results = [_patch_scores(seq, k, rng, warped) for k in (0, 10)]
    scores = np.concatenate([r[0] for r in results])
    flat_ok = np.concatenate([r[1] for r in results])
    residual = np.concatenate([r[3] for r in results])
    assert min(r[2] for r in results) > 0.4  # enough pixels stay visible
    assert len(scores) > 200
    assert np.median(scores) > 0.9 and (scores > 0.9).mean() > 0.8, (np.median(scores), (scores > 0.9).mean())
    if len(flat_ok):
        assert flat_ok.mean() > 0.95
    # sub-pixel agreement: with no noise, textured patches differ by a few grey levels at most
    # (a 0.5 degree or 2 cm error in the pose of frame k+1 exceeds these limits)
    assert np.median(residual) < RESIDUAL_LIMIT[motion], np.median(residual)


def _single_texture_scene(texture, floor):
    b = Builder(np.random.default_rng(0))
    b.room([0, 0, 0], [6, 6, 3], floor, texture, [texture] * 4)
    return b.scene("test", [[3, 3, 2.5]], [3.0], 0.3, CameraSpace(np.array([2, 2, 1]), np.array([4, 4, 2])),
                   "handheld", 0)


def test_a_checkerboard_surface_is_repetitive_wherever_visible():
    scene = _single_texture_scene("checker", "blobs")
    cam = default_camera(160, 120)
    for yaw in (0.3, 2.0, 4.0):
        T = Trajectory(scene.space, "handheld", 0, 10).pose([yaw])[0]
        index = scene.surface_index(T, cam)
        _, _, labels = scene.radiance(T, cam)
        is_floor = index == 0
        assert (labels[~is_floor] == 3).all() and (labels[is_floor] == 1).all()
        assert (~is_floor).mean() > 0.3


@pytest.mark.parametrize("name", ["room", "office", "hospital", "street"])
def test_labels_follow_the_texture_classes(name):
    seq = render_sequence(name, 30, width=160, height=120, noise_sigma=0, vignetting=0, exposure_jitter=0)
    texture_of = np.array([s.texture for s in seq.scene.surfaces])
    for i in (0, 29):
        f = seq.render(i)
        tex = texture_of[seq.scene.surface_index(seq.T_wc[i], seq.camera)]
        for key, label in SINGLE_CLASS.items():
            assert (f.labels[tex == key] == label).all(), key
        # flat-labelled pixels carry little image gradient compared to the others
        gx = cv2.Sobel(f.image.astype(np.float32), cv2.CV_32F, 1, 0)
        gy = cv2.Sobel(f.image.astype(np.float32), cv2.CV_32F, 0, 1)
        g = np.hypot(gx, gy)
        interior = cv2.erode((f.labels == 0).astype(np.uint8), np.ones((5, 5))) > 0
        textured = cv2.erode((f.labels > 0).astype(np.uint8), np.ones((3, 3))) > 0
        if interior.sum() > 100 and textured.sum() > 100:
            assert np.median(g[interior]) < 0.5 * np.median(g[textured])


def test_texture_sampling_is_anti_aliased():
    """A checkerboard floor seen at grazing angles: the direct render agrees with a 4x4
    supersampled, box-filtered render (an aliased sampler differs by tens of grey levels)."""
    scene = _single_texture_scene("plaster", "checker")
    T = Trajectory(scene.space, "handheld", 0, 10).pose([0.0])[0]
    T[:3, :3] = np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]]) @ np.array(  # look along +x, tilted down
        [[1, 0, 0], [0, np.cos(0.3), -np.sin(0.3)], [0, np.sin(0.3), np.cos(0.3)]])
    small, big = default_camera(160, 120), default_camera(640, 480)
    direct = scene.render(T, small).image.astype(np.float32)
    reference = cv2.resize(scene.render(T, big).image.astype(np.float32), (160, 120), interpolation=cv2.INTER_AREA)
    assert np.abs(direct - reference)[10:-10, 10:-10].mean() < 4.0


def test_blur_noise_vignetting():
    kw = dict(width=160, height=120, motion="aggressive", exposure_jitter=0)
    sharp = render_sequence("room", 20, noise_sigma=0, vignetting=0, **kw)
    blurred = render_sequence("room", 20, blur=6, noise_sigma=0, vignetting=0, **kw)
    a, b = sharp.render(15), blurred.render(15)
    np.testing.assert_array_equal(a.depth, b.depth)
    energy = [np.abs(cv2.Laplacian(x.image.astype(np.float32), cv2.CV_32F)).mean() for x in (a, b)]
    assert energy[1] < 0.8 * energy[0]
    noisy = render_sequence("room", 20, noise_sigma=3.0, vignetting=0, **kw).render(15)
    diff = noisy.image.astype(float) - a.image.astype(float)
    assert 2.7 < diff[(a.image > 20) & (a.image < 235)].std() < 3.3
    dark = render_sequence("room", 20, noise_sigma=0, vignetting=0.4, **kw).render(15)
    ratio = dark.image.astype(float) / np.maximum(a.image.astype(float), 1)
    assert ratio[:10, :10].mean() < 0.7 and ratio[55:65, 75:85].mean() > 0.95


def test_rgb_frames_and_grey_agree():
    grey = render_sequence("office", 3, width=160, height=120, noise_sigma=0, vignetting=0, exposure_jitter=0)
    rgb = render_sequence("office", 3, width=160, height=120, noise_sigma=0, vignetting=0, exposure_jitter=0, rgb=True)
    g, c = grey.render(1).image, rgb.render(1).image
    assert c.shape == (120, 160, 3) and g.shape == (120, 160)
    luma = c.astype(float) @ [0.299, 0.587, 0.114]
    assert np.abs(luma - g).mean() < 2.0


def test_bad_arguments():
    with pytest.raises(ConfigError, match="frames"):
        render_sequence("room", 0)
    with pytest.raises(ConfigError, match="motion"):
        render_sequence("room", 3, motion="flying")
    with pytest.raises(ConfigError, match="blur"):
        render_sequence("room", 3, blur=-1)
    with pytest.raises(ConfigError, match="noise_sigma"):
        render_sequence("room", 3, noise_sigma=-1)
