"""Procedural textures with per-texel class labels, and their mip-mapped sampling.

Every texture is a periodic `SIZE x SIZE` RGB albedo image (float32 in [0, 1]) plus a label
image of the same size (uint8: 0 flat, 1 corner-rich, 2 edge, 3 repetitive), made in code from a
seed. Periodic means the image tiles seamlessly, so a surface larger than one period repeats it
without seams. Shapes are drawn anti-aliased and the result is low-pass filtered (Gaussian,
sigma `BAND_LIMIT_SIGMA` texels, wrap-around), so level 0 holds no energy near the Nyquist rate;
the mip pyramid (2x2 box averages) removes what a coarser pixel footprint cannot represent.

`TextureBank` stores the pyramids of all textures of a scene in one flat buffer and samples
them trilinearly (bilinear in two mip levels chosen from the pixel footprint), fully vectorised.
"""
from __future__ import annotations

import zlib
from dataclasses import dataclass
from typing import Callable, Dict, Tuple

import cv2
import numpy as np

#: Texels per period along each axis (a power of two, so wrap-around is a bit mask).
SIZE = 1024
#: Gaussian low-pass applied to every level-0 texture, in texels.
BAND_LIMIT_SIGMA = 0.8

FLAT, CORNER, EDGE, REPETITIVE = 0, 1, 2, 3
LABEL_NAMES = ("flat", "corner", "edge", "repetitive")


# ----------------------------------------------------------------------------- helpers

def texture_rng(seed: int, name: str) -> np.random.Generator:
    """A generator that depends only on (seed, name); stable across processes and runs."""
    return np.random.default_rng([int(seed) & 0xFFFFFFFF, zlib.crc32(name.encode())])


def _wrap_blur(img: np.ndarray, sigma: float) -> np.ndarray:
    """Gaussian blur with periodic (wrap-around) borders."""
    if sigma <= 0:
        return img
    pad = int(np.ceil(3 * sigma)) + 1
    widths = ((pad, pad), (pad, pad)) + ((0, 0),) * (img.ndim - 2)
    padded = np.pad(img, widths, mode="wrap")
    out = cv2.GaussianBlur(padded, (0, 0), sigmaX=sigma, sigmaY=sigma, borderType=cv2.BORDER_REFLECT)
    return out[pad:-pad, pad:-pad]


def periodic_noise(rng: np.random.Generator, scale: float, aspect: float = 1.0) -> np.ndarray:
    """Zero-mean, unit-std periodic Gaussian noise with correlation length `scale` texels
    (along columns; `scale * aspect` along rows), (SIZE, SIZE) float32."""
    white = rng.standard_normal((SIZE, SIZE), dtype=np.float32)
    # separable Gaussian transfer function on the real-FFT grid (rows: full, columns: half)
    f_rows, f_cols = np.fft.fftfreq(SIZE), np.fft.rfftfreq(SIZE)
    transfer = np.outer(np.exp(-2 * (np.pi * scale * aspect * f_rows) ** 2), np.exp(-2 * (np.pi * scale * f_cols) ** 2))
    field = np.fft.irfft2(np.fft.rfft2(white) * transfer.astype(np.float32), s=(SIZE, SIZE)).astype(np.float32)
    return field / max(float(field.std()), 1e-12)


def _polygon_copies(pts: np.ndarray):
    """The polygon and its copies shifted by one period, so shapes crossing a border wrap."""
    for dy in (-SIZE, 0, SIZE):
        for dx in (-SIZE, 0, SIZE):
            yield pts + np.array([dx, dy])


_SHIFT = 4  # cv2 sub-pixel bits for drawing


def fill_polygon(rgb: np.ndarray, labels: np.ndarray, pts, color, label: int | None) -> None:
    """Draw a filled, anti-aliased polygon (texel coordinates, x = column) with wrap-around."""
    pts = np.asarray(pts, dtype=np.float64)
    for q in _polygon_copies(pts):
        if q[:, 0].max() < 0 or q[:, 1].max() < 0 or q[:, 0].min() >= SIZE or q[:, 1].min() >= SIZE:
            continue
        qi = np.round(q * (1 << _SHIFT)).astype(np.int32).reshape(-1, 1, 2)
        cv2.fillPoly(rgb, [qi], tuple(float(c) for c in color), lineType=cv2.LINE_AA, shift=_SHIFT)
        if label is not None:
            cv2.fillPoly(labels, [qi], int(label), lineType=cv2.LINE_8, shift=_SHIFT)


def fill_rect(rgb, labels, x0, y0, x1, y1, color, label=None) -> None:
    """Axis-aligned filled rectangle [x0, x1] x [y0, y1] in texels (wrap-around)."""
    fill_polygon(rgb, labels, [(x0, y0), (x1, y0), (x1, y1), (x0, y1)], color, label)


def _canvas(color, label: int) -> Tuple[np.ndarray, np.ndarray]:
    rgb = np.empty((SIZE, SIZE, 3), np.float32)
    rgb[:] = np.asarray(color, np.float32)
    return rgb, np.full((SIZE, SIZE), label, np.uint8)


def _grain(rgb: np.ndarray, rng, amplitude: float, scale: float = 1.0) -> np.ndarray:
    """Multiply by (1 + amplitude * noise): surface grain that keeps the colour."""
    return rgb * (1.0 + amplitude * periodic_noise(rng, scale))[..., None]


def _jitter(rng, color, amount: float):
    return np.clip(np.asarray(color) * (1 + amount * rng.standard_normal()), 0.02, 0.98)


# ----------------------------------------------------------------------------- generators
# Each takes (rng, **params) and returns (rgb float32 (SIZE,SIZE,3), labels uint8 (SIZE,SIZE)).

def plaster(rng, color=(0.78, 0.76, 0.72)):
    """Painted wall: smooth, very low-contrast shading variations. All flat."""
    rgb, lab = _canvas(color, FLAT)
    rgb = rgb * (1 + 0.015 * periodic_noise(rng, 60.0))[..., None]
    return _grain(rgb, rng, 0.008, 1.5), lab


def concrete(rng, color=(0.55, 0.55, 0.53), joint_every: int = 1):
    """Concrete floor: low-contrast stains and grain (flat) with dark expansion joints (edge)."""
    rgb, lab = _canvas(color, FLAT)
    rgb = rgb * (1 + 0.05 * periodic_noise(rng, 40.0) + 0.02 * periodic_noise(rng, 2.0))[..., None]
    step = SIZE // joint_every
    for k in range(joint_every):
        c = k * step
        fill_rect(rgb, lab, c - 3, -4, c + 3, SIZE + 4, (0.25, 0.25, 0.25), EDGE)
        fill_rect(rgb, lab, -4, c - 3, SIZE + 4, c + 3, (0.25, 0.25, 0.25), EDGE)
    return rgb, lab


def tiles(rng, per_period: int = 8, color=(0.85, 0.83, 0.78), grout=(0.45, 0.44, 0.42), grout_width=6):
    """Square floor tiles with grout lines. All repetitive."""
    rgb, lab = _canvas(grout, REPETITIVE)
    step = SIZE // per_period
    for i in range(per_period):
        for j in range(per_period):
            c = _jitter(rng, color, 0.04)
            fill_rect(rgb, lab, j * step + grout_width / 2, i * step + grout_width / 2,
                      (j + 1) * step - grout_width / 2, (i + 1) * step - grout_width / 2, c)
    return _grain(rgb, rng, 0.02, 1.2), lab


def checker(rng, per_period: int = 8, dark=(0.12, 0.12, 0.14), light=(0.88, 0.87, 0.84)):
    """Checkerboard. All repetitive."""
    rgb, lab = _canvas(dark, REPETITIVE)
    step = SIZE // per_period
    for i in range(per_period):
        for j in range(per_period):
            if (i + j) % 2 == 0:
                fill_rect(rgb, lab, j * step, i * step, (j + 1) * step, (i + 1) * step, light)
    return _grain(rgb, rng, 0.01), lab


def bricks(rng, rows: int = 16, per_row: int = 4, color=(0.55, 0.27, 0.18), mortar=(0.72, 0.70, 0.66),
           jitter: float = 0.05):
    """Running-bond brick wall (bricks of one batch: colour varies by `jitter`). All repetitive."""
    rgb, lab = _canvas(mortar, REPETITIVE)
    h, w, gap = SIZE // rows, SIZE // per_row, 5
    for i in range(rows):
        shift = (w // 2) * (i % 2)
        for j in range(per_row):
            x0 = j * w + shift
            fill_rect(rgb, lab, x0 + gap / 2, i * h + gap / 2, x0 + w - gap / 2, (i + 1) * h - gap / 2,
                      _jitter(rng, color, jitter))
    rgb = rgb * (1 + 0.03 * periodic_noise(rng, 3.0) + 0.03 * periodic_noise(rng, 30.0))[..., None]
    return rgb, lab


def ceiling_grid(rng, per_period: int = 4, panel=(0.86, 0.86, 0.84), frame=(0.55, 0.56, 0.58), width=8,
                 perforation_pitch: int = 0, hole_radius: float = 3.5, hole=(0.55, 0.55, 0.57)):
    """Suspended ceiling: speckled acoustic panels in a metal grid; with perforation_pitch > 0 (texels,
    a power of two) the panels are perforated metal, round holes on that square grid. All repetitive."""
    rgb, lab = _canvas(frame, REPETITIVE)
    step = SIZE // per_period
    for i in range(per_period):
        for j in range(per_period):
            fill_rect(rgb, lab, j * step + width / 2, i * step + width / 2,
                      (j + 1) * step - width / 2, (i + 1) * step - width / 2, panel)
    if perforation_pitch:
        in_panel = (np.abs(rgb - np.asarray(panel, np.float32)).max(-1) < 1e-3)[..., None]
        holes = hole_grid(perforation_pitch, hole_radius)[..., None]
        rgb = np.where(in_panel, rgb * (1 - holes) + np.asarray(hole, np.float32) * holes, rgb)
        return _grain(rgb, rng, 0.01, 1.0), lab  # pressed metal: far less speckle than mineral fibre
    return _grain(rgb, rng, 0.04, 1.0), lab


def hole_grid(pitch: int, radius: float) -> np.ndarray:
    """(SIZE, SIZE) float32 coverage in [0, 1] of round holes of `radius` texels centred on a square
    grid of `pitch` texels (pitch divides SIZE, so the pattern is periodic); edges anti-aliased."""
    if SIZE % pitch:
        raise ValueError(f"hole_grid: pitch {pitch} does not divide the texture size {SIZE}")
    c = np.arange(pitch, dtype=np.float32) + 0.5 - pitch / 2
    tile = np.clip(radius + 0.5 - np.hypot(c[:, None], c[None, :]), 0.0, 1.0)
    return np.tile(tile, (SIZE // pitch, SIZE // pitch)).astype(np.float32)


def perforated(rng, pitch: int = 16, radius: float = 4.0, plate=(0.62, 0.63, 0.66), hole=(0.08, 0.08, 0.09)):
    """Perforated metal plate (grilles, lockers, speaker covers): dark round holes on a square grid.
    All repetitive."""
    rgb, lab = _canvas(plate, REPETITIVE)
    holes = hole_grid(pitch, radius)[..., None]
    rgb = rgb * (1 - holes) + np.asarray(hole, np.float32) * holes
    return _grain(rgb, rng, 0.03, 1.5), lab


def boards(rng, horizontal: bool = False, color=(0.60, 0.42, 0.25), widths=(100, 250)):
    """Wooden boards of random widths (texels, in [widths[0], widths[1])) with dark gaps and grain
    along the boards. All edge. Wide boards keep neighbouring gaps apart, so a gap is a single
    long edge within a search window, not a grating."""
    rgb, lab = _canvas((0.15, 0.10, 0.06), EDGE)
    edges = [0]
    while edges[-1] < SIZE:
        edges.append(edges[-1] + int(rng.integers(*widths)))
    edges[-1] = SIZE  # the last board absorbs the remainder so the period closes
    if len(edges) > 2 and edges[-1] - edges[-2] < widths[0]:
        del edges[-2]  # ... and is never a sliver
    for a, b in zip(edges[:-1], edges[1:]):
        c = _jitter(rng, color, 0.15)
        if horizontal:
            fill_rect(rgb, lab, -4, a + 1.5, SIZE + 4, b - 1.5, c)
        else:
            fill_rect(rgb, lab, a + 1.5, -4, b - 1.5, SIZE + 4, c)
    grain = periodic_noise(rng, 2.0, aspect=25.0) if not horizontal else periodic_noise(rng, 2.0, aspect=1 / 25.0)
    return rgb * (1 + 0.10 * grain)[..., None], lab


def blobs(rng, count: int = 220, background=(0.5, 0.48, 0.45)):
    """Random polygons and ellipses of random colours: corner-rich. All corner."""
    rgb, lab = _canvas(background, CORNER)
    for _ in range(count):
        centre = rng.uniform(0, SIZE, 2)
        radius = rng.uniform(8, 70)
        color = rng.uniform(0.05, 0.95, 3)
        if rng.random() < 0.7:
            k = int(rng.integers(3, 8))
            ang = np.sort(rng.uniform(0, 2 * np.pi, k))
            r = radius * rng.uniform(0.4, 1.0, k)
            pts = centre + np.stack([r * np.cos(ang), r * np.sin(ang)], 1)
        else:
            ang = np.linspace(0, 2 * np.pi, 32, endpoint=False)
            ax, ay, rot = radius, radius * rng.uniform(0.3, 1.0), rng.uniform(0, np.pi)
            x, y = ax * np.cos(ang), ay * np.sin(ang)
            pts = centre + np.stack([x * np.cos(rot) - y * np.sin(rot), x * np.sin(rot) + y * np.cos(rot)], 1)
        fill_polygon(rgb, lab, pts, color, None)
    return _grain(rgb, rng, 0.02), lab


def carpet(rng, color=(0.35, 0.38, 0.45)):
    """Office carpet: fine multi-scale fleck texture, well localised everywhere. All corner."""
    rgb, lab = _canvas(color, CORNER)
    n = 0.12 * periodic_noise(rng, 1.5) + 0.08 * periodic_noise(rng, 4.0) + 0.05 * periodic_noise(rng, 20.0)
    return rgb * (1 + n)[..., None], lab


def posters(rng, count: int = 3, wall=(0.80, 0.78, 0.74)):
    """Plaster wall (flat) with framed posters of random shapes (corner)."""
    rgb, lab = plaster(rng, wall)
    cells = rng.permutation(4)[:count]  # one poster per quadrant at most, so they never overlap
    for cell in cells:
        gx, gy = (cell % 2) * SIZE // 2, (cell // 2) * SIZE // 2
        w, h = rng.uniform(180, 400), rng.uniform(200, 420)
        x0, y0 = gx + rng.uniform(40, SIZE / 2 - 40 - w), gy + rng.uniform(40, SIZE / 2 - 40 - h)
        fill_rect(rgb, lab, x0, y0, x0 + w, y0 + h, (0.08, 0.08, 0.08), CORNER)  # frame
        fill_rect(rgb, lab, x0 + 10, y0 + 10, x0 + w - 10, y0 + h - 10, rng.uniform(0.3, 0.9, 3))
        for _ in range(25):
            c = np.array([x0 + rng.uniform(20, w - 20), y0 + rng.uniform(20, h - 20)])
            r = rng.uniform(8, min(w, h) / 5)
            k = int(rng.integers(3, 7))
            ang = np.sort(rng.uniform(0, 2 * np.pi, k))
            pts = c + np.stack([r * np.cos(ang), r * np.sin(ang)], 1)
            pts = np.clip(pts, [x0 + 12, y0 + 12], [x0 + w - 12, y0 + h - 12])
            fill_polygon(rgb, lab, pts, rng.uniform(0.05, 0.95, 3), None)
    return rgb, lab


def doors(rng, texel_m: float = 0.004, wall_height: float = 2.7, wall=(0.82, 0.84, 0.80),
          frame=(0.30, 0.33, 0.38), leaf=(0.62, 0.52, 0.40)):
    """Hospital wall: flat paint with one door (frame + leaf), handrail and skirting board.

    Rows run downwards from the ceiling: the floor is at row wall_height / texel_m. Door, rail and
    skirting are edge; the rest is flat."""
    rgb, lab = plaster(rng, wall)
    floor = wall_height / texel_m
    if floor > SIZE:
        raise ValueError(f"doors: wall_height {wall_height} m exceeds one period ({SIZE * texel_m} m)")
    px = 1.0 / texel_m  # texels per metre
    x0 = rng.uniform(0.3, SIZE / px - 1.4) * px
    fill_rect(rgb, lab, x0, floor - 2.15 * px, x0 + 1.02 * px, floor, frame, EDGE)
    fill_rect(rgb, lab, x0 + 0.06 * px, floor - 2.09 * px, x0 + 0.96 * px, floor, leaf)
    fill_rect(rgb, lab, x0 + 0.3 * px, floor - 1.75 * px, x0 + 0.66 * px, floor - 1.35 * px, (0.25, 0.3, 0.35))
    fill_rect(rgb, lab, x0 + 0.80 * px, floor - 1.07 * px, x0 + 0.92 * px, floor - 1.03 * px, (0.85, 0.85, 0.88))
    # handrail and skirting board run along the wall and stop at the door frame
    for top, bottom, col in ((0.86, 0.94, (0.55, 0.45, 0.35)), (0.0, 0.10, (0.35, 0.35, 0.38))):
        fill_rect(rgb, lab, x0 + 1.04 * px, floor - bottom * px, x0 - 0.02 * px + SIZE, floor - top * px, col, EDGE)
    return rgb, lab


def asphalt(rng, texel_m: float = 0.01, color=(0.30, 0.30, 0.31)):
    """Road: asphalt grain (corner) with a dashed centre line (edge) along the columns.

    The centre line is at row SIZE/2 (so the road's v axis must span one period)."""
    rgb, lab = _canvas(color, CORNER)
    rgb = rgb * (1 + 0.18 * periodic_noise(rng, 1.2) + 0.08 * periodic_noise(rng, 15.0))[..., None]
    half = 0.06 / texel_m
    for k in range(0, SIZE, 512):
        fill_rect(rgb, lab, k, SIZE / 2 - half, k + 256, SIZE / 2 + half, (0.85, 0.85, 0.80), EDGE)
    return rgb, lab


def facade(rng, per_period: int = 4, wall=(0.70, 0.62, 0.52)):
    """Building facade: a grid of framed windows with mullions. All repetitive."""
    rgb, lab = _canvas(wall, REPETITIVE)
    rgb = _grain(rgb, rng, 0.04, 2.0)
    step = SIZE // per_period
    for i in range(per_period):
        for j in range(per_period):
            x0, y0 = j * step + step * 0.2, i * step + step * 0.15
            x1, y1 = x0 + step * 0.6, y0 + step * 0.65
            fill_rect(rgb, lab, x0, y0, x1, y1, (0.92, 0.92, 0.90))
            glass = _jitter(rng, (0.20, 0.26, 0.32), 0.15)
            fill_rect(rgb, lab, x0 + 8, y0 + 8, (x0 + x1) / 2 - 3, y1 - 8, glass)
            fill_rect(rgb, lab, (x0 + x1) / 2 + 3, y0 + 8, x1 - 8, y1 - 8, glass)
            fill_rect(rgb, lab, x0 - 6, y1, x1 + 6, y1 + 10, (0.5, 0.5, 0.5))  # sill
    return rgb, lab


def sky(rng, color=(0.62, 0.72, 0.88)):
    """Overcast sky: soft low-contrast clouds. All flat."""
    rgb, lab = _canvas(color, FLAT)
    clouds = np.clip(periodic_noise(rng, 80.0), 0, None)
    return rgb + (0.12 * clouds)[..., None] * (1 - rgb), lab


GENERATORS: Dict[str, Callable] = {
    "plaster": plaster, "concrete": concrete, "tiles": tiles, "checker": checker, "bricks": bricks,
    "ceiling_grid": ceiling_grid, "perforated": perforated, "boards": boards, "blobs": blobs, "carpet": carpet,
    "posters": posters, "doors": doors, "asphalt": asphalt, "facade": facade, "sky": sky,
}


@dataclass(frozen=True)
class TextureSpec:
    """A texture to generate: generator name, its keyword parameters, and a key naming it in a
    scene (two specs with the same generator but other params need other keys)."""

    key: str
    generator: str
    params: Tuple[Tuple[str, object], ...] = ()


def generate(spec: TextureSpec, seed: int) -> Tuple[np.ndarray, np.ndarray]:
    """(rgb float32 (SIZE,SIZE,3) in [0,1], labels uint8 (SIZE,SIZE)) for a spec and seed."""
    rng = texture_rng(seed, spec.key)
    rgb, lab = GENERATORS[spec.generator](rng, **dict(spec.params))
    rgb = _wrap_blur(np.ascontiguousarray(rgb, np.float32), BAND_LIMIT_SIGMA)
    return np.clip(rgb, 0.0, 1.0).astype(np.float32), lab


# ----------------------------------------------------------------------------- sampling

def _pyramid(img: np.ndarray):
    """Mip levels of a periodic power-of-two image: each level the 2x2 box mean of the last."""
    levels = [img]
    while levels[-1].shape[0] > 1:
        a = levels[-1]
        levels.append(0.25 * (a[0::2, 0::2] + a[1::2, 0::2] + a[0::2, 1::2] + a[1::2, 1::2]))
    return levels


def lut(values) -> np.ndarray:
    """A 256-entry float32 table for cv2.LUT (unused entries 0)."""
    table = np.zeros((1, 256), np.float32)
    table[0, :len(values)] = values
    return table


LUMA = np.array([0.299, 0.587, 0.114], np.float32)
#: atlas column width per texture: level 0 (SIZE + 2 wrap texels) above levels 1.. side by side
_COLUMN = SIZE + 32
#: cv2.remap handles images up to 32767 pixels wide
MAX_TEXTURES = 32767 // _COLUMN


class TextureBank:
    """The textures of one scene as a mip-map atlas, sampled with cv2.remap.

    Texture coordinates are continuous level-0 texel units: x along columns, y along rows, texel
    (i, j) centred at (j + 0.5, i + 0.5); everything wraps with period SIZE. Texture k occupies
    atlas columns [k * _COLUMN, (k + 1) * _COLUMN): level 0 at row 0, level m >= 1 at row
    SIZE + 2, side by side. Every tile is framed by one row and column of wrapped texels, so
    once (x, y) is wrapped into [0, SIZE) at level 0, every level's bilinear taps lie in its tile.
    """

    def __init__(self, textures):
        """textures: list of (rgb (SIZE,SIZE,3) float32, labels (SIZE,SIZE) uint8)."""
        if len(textures) > MAX_TEXTURES:
            raise ValueError(f"at most {MAX_TEXTURES} textures per scene, got {len(textures)}")
        self.count = len(textures)
        self.levels = int(np.log2(SIZE)) + 1
        sizes = SIZE >> np.arange(self.levels)
        # tile origins (first texel, inside the frame) of each level within a texture's column
        level_x = np.concatenate([[1, 1], 1 + np.cumsum(sizes[1:-1] + 2)])
        level_y = np.where(np.arange(self.levels) == 0, 1, SIZE + 3)
        self._origin_x, self._origin_y = lut(level_x - 0.5), lut(level_y - 0.5)  # texel centres
        self._scale = lut(2.0 ** -np.arange(self.levels))
        self._level_x, self._level_y = level_x, level_y
        self._shape = (SIZE + 2 + SIZE // 2 + 2, self.count * _COLUMN)
        self._sources = textures
        self.gray = self._atlas([rgb @ LUMA for rgb, _ in textures])
        self.labels = np.zeros((SIZE + 2, self.count * _COLUMN), np.uint8)
        for k, (_, lab) in enumerate(textures):
            self._put(self.labels, k * _COLUMN + 1, 1, lab)
        self._rgb = None

    @staticmethod
    def _put(atlas, x0, y0, img):
        """Write img with its top-left texel at (x0, y0), framed by one wrapped texel."""
        s = img.shape[0]
        atlas[y0 - 1:y0 + s + 1, x0 - 1:x0 + s + 1] = np.pad(img, ((1, 1), (1, 1)) + ((0, 0),) * (img.ndim - 2),
                                                             mode="wrap")

    def _atlas(self, images) -> np.ndarray:
        atlas = np.zeros(self._shape + images[0].shape[2:], np.float32)
        for k, img in enumerate(images):
            for m, level in enumerate(_pyramid(img)):
                self._put(atlas, k * _COLUMN + int(self._level_x[m]), int(self._level_y[m]), level)
        return atlas

    @property
    def rgb(self) -> np.ndarray:
        """RGB atlas (3x the memory of grey), built on first use."""
        if self._rgb is None:
            self._rgb = self._atlas([rgb for rgb, _ in self._sources])
        return self._rgb

    @staticmethod
    def column(texture: int) -> float:
        """Atlas column where texture `texture` starts (per-pixel input of `sample`)."""
        return float(texture * _COLUMN)

    @staticmethod
    def wrap(x: np.ndarray) -> np.ndarray:
        """Texel coordinates wrapped into [0, SIZE)."""
        return x - np.float32(SIZE) * np.floor(x * np.float32(1.0 / SIZE))

    def _remap(self, atlas, column, xw, yw, m):
        scale = cv2.LUT(m, self._scale)
        map_x = xw * scale + (column + cv2.LUT(m, self._origin_x))
        map_y = yw * scale + cv2.LUT(m, self._origin_y)
        return cv2.remap(atlas, map_x, map_y, cv2.INTER_LINEAR)

    def sample(self, column, xw, yw, footprint2, rgb: bool = False) -> np.ndarray:
        """Trilinear sample. Inputs float32 (H, W): atlas column of the texture (`column`),
        wrapped level-0 texel coordinates (xw, yw) (see `wrap`), footprint2 = squared number of
        level-0 texels one pixel covers (picks the mip level log2(footprint)). Returns (H, W)
        grey or (H, W, 3) RGB float32."""
        lod = np.log2(np.maximum(footprint2, 1e-12))
        lod *= 0.5
        np.clip(lod, 0.0, self.levels - 1.001, out=lod)
        m0 = lod.astype(np.uint8)
        frac = lod - m0
        atlas = self.rgb if rgb else self.gray
        a = self._remap(atlas, column, xw, yw, m0)
        b = self._remap(atlas, column, xw, yw, m0 + np.uint8(1))
        if rgb:
            frac = frac[..., None]
        b -= a
        b *= frac
        a += b
        return a

    def label(self, column, xw, yw) -> np.ndarray:
        """(H, W) uint8 class label of the level-0 texel containing wrapped (xw, yw)."""
        return cv2.remap(self.labels, xw + (column + 0.5), yw + np.float32(0.5), cv2.INTER_NEAREST)
