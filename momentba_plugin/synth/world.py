"""A scene of textured rectangles and point lights, and how one view of it is rendered.

World frame: z up, metres. Rendering is deferred: the rasteriser finds the nearest rectangle per
pixel (`raster.nearest_surface`), then every pixel is shaded once from that rectangle's
homography: depth (camera-frame z, metres), texture coordinates and their derivatives (the pixel
footprint that picks the mip level), albedo (trilinear), label (nearest texel) and Lambertian
light from point lights with inverse-square falloff.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import List, Sequence, Tuple

import functools

import cv2
import numpy as np

from momentba_plugin.geometry.lie import se3_inverse
from momentba_plugin.synth import raster
from momentba_plugin.synth.sensor import Sensor
from momentba_plugin.synth.textures import TextureBank, TextureSpec, lut, generate

#: cv2.LUT tables have 256 entries; the last marks "no surface"
MAX_SURFACES, NONE = 255, 255
#: radius (m) within which a point light's inverse-square falloff is softened (no hot spots)
LIGHT_RADIUS = 0.5


@functools.lru_cache(maxsize=3)
def _bank(specs: Tuple[TextureSpec, ...], seed: int) -> TextureBank:
    """Texture banks are shared by scenes with the same textures and seed (they are read-only)."""
    return TextureBank([generate(spec, seed) for spec in specs])


@dataclass
class RenderedFrame:
    """One rendered view. image: uint8 (H, W) grey or (H, W, 3) RGB; depth: float32 (H, W)
    camera-frame z in metres, 0 where no surface; labels: uint8 (H, W) texture class
    (0 flat, 1 corner-rich, 2 edge, 3 repetitive)."""

    image: np.ndarray
    depth: np.ndarray
    labels: np.ndarray


@dataclass
class Surface:
    """A textured rectangle: corner p0, unit axes eu (columns, viewer's right) and ev (rows,
    down), size (width, height) in metres; texture key, metres per texel, texel offset of p0 in
    the texture, and an albedo factor."""

    p0: np.ndarray
    eu: np.ndarray
    ev: np.ndarray
    size: Tuple[float, float]
    texture: str
    texel_m: float
    offset: Tuple[float, float] = (0.0, 0.0)
    albedo: float = 1.0


@dataclass
class CameraSpace:
    """Where trajectories may put the camera centre (axis-aligned box lo..hi, world metres) and
    where they look: base yaw (rad, about world z, 0 = +x), sweep amplitude and drift (rad/s)."""

    lo: np.ndarray
    hi: np.ndarray
    yaw0: float = 0.0
    yaw_amplitude: float = 1.0
    yaw_drift: float = 0.0


@dataclass
class Scene:
    """Textured rectangles, lights and the free space for the camera.

    lights: (L, 3) positions (m) with powers (L,) (radiance at 1 m, normal incidence);
    ambient: light reaching every surface; default_motion: 'handheld' | 'car' | 'aggressive'.
    """

    name: str
    surfaces: List[Surface]
    textures: Sequence[TextureSpec]
    lights: np.ndarray
    powers: np.ndarray
    ambient: float
    space: CameraSpace
    default_motion: str = "handheld"
    seed: int = 0
    _cache: dict = field(default_factory=dict, repr=False)

    # -- prepared arrays (built once) ------------------------------------------------------
    def _prepared(self):
        if "rects" not in self._cache:
            if len(self.surfaces) > MAX_SURFACES:
                raise ValueError(f"scene '{self.name}': at most {MAX_SURFACES} surfaces, got {len(self.surfaces)}")
            keys = [t.key for t in self.textures]
            S = self.surfaces
            rects = raster.Rectangles(
                p0=np.array([s.p0 for s in S], float), eu=np.array([s.eu for s in S], float),
                ev=np.array([s.ev for s in S], float), size=np.array([s.size for s in S], float))
            # (s, t, 1) metres -> (x, y, 1) level-0 texels of the surface's texture
            A = np.zeros((len(S), 3, 3))
            A[:, 0, 0] = A[:, 1, 1] = [1.0 / s.texel_m for s in S]
            A[:, :2, 2] = [s.offset for s in S]
            A[:, 2, 2] = 1.0
            # light height above each plane (negative: light behind it, no contribution)
            height = np.einsum("pi,pli->pl", rects.normal, self.lights[None, :, :] - rects.p0[:, None, :])
            self._cache.update(
                rects=rects, to_texels=A,
                column=lut([TextureBank.column(keys.index(s.texture)) for s in S]),
                albedo=lut([s.albedo for s in S]),
                light_height=[lut(h) for h in np.maximum(height, 0.0).T])
        return self._cache

    @property
    def bank(self) -> TextureBank:
        """The scene's textures, generated from its seed on first use."""
        if "bank" not in self._cache:
            self._cache["bank"] = _bank(tuple(self.textures), self.seed)
        return self._cache["bank"]

    # -- rendering ---------------------------------------------------------------------------
    def surface_index(self, T_wc: np.ndarray, camera) -> np.ndarray:
        """(H, W) int32 index into `surfaces` of the surface seen at each pixel, -1 for none."""
        prep = self._prepared()
        T_cw = se3_inverse(T_wc)
        H = raster.plane_homographies(prep["rects"], T_cw, camera.K)
        return raster.nearest_surface(prep["rects"], H, T_cw, camera.K, camera.width, camera.height)

    def radiance(self, T_wc: np.ndarray, camera, rgb: bool = False):
        """Ideal linear image (float32, ~[0, 1], (H, W) or (H, W, 3)), depth (float32 metres,
        camera z, 0 = no surface) and labels (uint8) of the view from pose T_wc."""
        prep = self._prepared()
        T_cw = se3_inverse(T_wc)
        K = camera.K
        H = raster.plane_homographies(prep["rects"], T_cw, K)
        index = raster.nearest_surface(prep["rects"], H, T_cw, K, camera.width, camera.height)
        surface = index.astype(np.uint8)  # -1 (no surface) becomes NONE
        # per-pixel rows of the pixel -> texel homography, looked up by surface
        tables = np.zeros((9, 256), np.float32)
        tables[:, :len(H)] = (prep["to_texels"] @ H).reshape(-1, 9).T
        tables[:, NONE] = np.eye(3).ravel()  # harmless values where nothing is hit
        h = [cv2.LUT(surface, tables[j:j + 1]) for j in range(9)]
        u = np.arange(camera.width, dtype=np.float32)[None, :]
        v = np.arange(camera.height, dtype=np.float32)[:, None]
        iw = 1.0 / (h[6] * u + h[7] * v + h[8])  # camera-frame depth z
        x = (h[0] * u + h[1] * v + h[2]) * iw
        y = (h[3] * u + h[4] * v + h[5]) * iw
        # derivatives of the texel coordinates along image columns (u) and rows (v)
        xu, yu = (h[0] - x * h[6]) * iw, (h[3] - y * h[6]) * iw
        xv, yv = (h[1] - x * h[7]) * iw, (h[4] - y * h[7]) * iw
        footprint2 = np.maximum(xu * xu + yu * yu, xv * xv + yv * yv)
        column = cv2.LUT(surface, prep["column"])
        bank = self.bank
        x, y = bank.wrap(x), bank.wrap(y)
        albedo = bank.sample(column, x, y, footprint2, rgb=rgb)
        shade = self._irradiance(T_wc, K, u, v, iw, surface) * cv2.LUT(surface, prep["albedo"])
        image = albedo * (shade[..., None] if rgb else shade)
        labels = bank.label(column, x, y)
        none = index < 0
        if none.any():
            image[none] = 0
            iw[none] = 0
            labels[none] = 0
        return image, iw, labels

    def _irradiance(self, T_wc, K, u, v, z, surface) -> np.ndarray:
        """Ambient + sum over lights of power * height / (r^2 + r0^2)^1.5: Lambert with an
        inverse-square falloff softened within r0 = LIGHT_RADIUS of the light.

        With ray d = R_wc K^-1 (u, v, 1) the hit is X = c + z d, so |X - L|^2 =
        |c - L|^2 + 2 z (c - L).d + z^2 |d|^2: one dot product per light and pixel."""
        prep = self._prepared()
        R, c = T_wc[:3, :3], T_wc[:3, 3]
        Kinv = np.linalg.inv(K)
        ray_x = np.float32(Kinv[0, 0]) * u + np.float32(Kinv[0, 2])  # (1, W)
        ray_y = np.float32(Kinv[1, 1]) * v + np.float32(Kinv[1, 2])  # (H, 1)
        z2d2 = z * z * (ray_x * ray_x + ray_y * ray_y + 1.0)
        light = np.full(z.shape, self.ambient, np.float32)
        for l, (L, power) in enumerate(zip(self.lights, self.powers)):
            a = (R.T @ (c - L)).astype(np.float32)  # (c - L).d = a . K^-1 (u, v, 1)
            r2 = np.float32((c - L) @ (c - L) + LIGHT_RADIUS ** 2) + 2.0 * z * (a[0] * ray_x + (a[1] * ray_y + a[2])) + z2d2
            light += (np.float32(power) * cv2.LUT(surface, prep["light_height"][l])) / (r2 * np.sqrt(r2))
        return light

    def render(self, T_wc: np.ndarray, camera, rgb: bool = False) -> RenderedFrame:
        """Render one view with an ideal sensor (no noise, gain 1, no vignetting)."""
        image, depth, labels = self.radiance(T_wc, camera, rgb=rgb)
        return RenderedFrame(Sensor().expose(image, 1.0, None, None), depth, labels)
