"""The named scenes: closed rooms, corridors, a warehouse and a street canyon built of textured
rectangles, so every ray from the camera space hits a surface.

World frame z up, metres. Each builder takes a `numpy.random.Generator` (seeded from the scene
seed) for texture offsets, box placement and similar choices, and returns a `Scene`.
"""
from __future__ import annotations

from typing import Callable, Dict, List

import numpy as np

from momentba_plugin.synth.textures import SIZE, TextureSpec
from momentba_plugin.synth.world import CameraSpace, Scene, Surface

#: Texture key -> (spec, metres per texel). Texel sizes set the physical scale of each pattern.
#: Image-space periods of the repetitive ones, at f = 320 px (640 px wide, 90 degree view) and 2-3 m:
#: tiles 16-25 px, checker 11-16, bricks 7-10 (courses) and 14-20 (half-brick offset), perforated
#: ceiling 4-6 (holes; 9 at 1.3 m overhead) and 64-96 (grid), perforated plate 4-6, mosaic 4-6; so
#: they repeat inside a +-20 px search window, as tiles, brick and grilles do in real footage
#: (hospital_tiles, 0.6 m, and facade windows, 3.8 m, are the large-period exceptions).
LIBRARY: Dict[str, tuple] = {
    "plaster": (TextureSpec("plaster", "plaster"), 0.004),
    "concrete": (TextureSpec("concrete", "concrete"), 0.004),          # joints every 4.1 m
    "tiles": (TextureSpec("tiles", "tiles"), 0.0012),                  # 0.15 m floor tiles
    "hospital_tiles": (TextureSpec("hospital_tiles", "tiles", (("per_period", 4), ("grout_width", 4),
                                                                ("color", (0.80, 0.80, 0.76)),
                                                                ("grout", (0.62, 0.62, 0.60)))), 0.0024),
    "mosaic": (TextureSpec("mosaic", "tiles", (("per_period", 32), ("grout_width", 4),
                                                ("color", (0.55, 0.70, 0.78)), ("grout", (0.85, 0.85, 0.82)))),
               0.0011),                                                  # 3.5 cm mosaic tiles
    "checker": (TextureSpec("checker", "checker", (("per_period", 32),)), 0.0016),  # 5 cm squares
    "bricks": (TextureSpec("bricks", "bricks"), 0.001),                # 0.25 x 0.064 m bricks
    "ceiling": (TextureSpec("ceiling", "ceiling_grid"), 0.00234),      # 0.6 m panels
    "perforated_ceiling": (TextureSpec("perforated_ceiling", "ceiling_grid", (("perforation_pitch", 16),
                                                                              ("hole_radius", 4.5))),
                           0.00234),                                   # 0.6 m panels, holes every 3.7 cm
    "perforated": (TextureSpec("perforated", "perforated"), 0.0025),   # holes every 4 cm
    "boards": (TextureSpec("boards", "boards"), 0.002),                # 20-50 cm boards
    "planks": (TextureSpec("planks", "boards", (("horizontal", True),)), 0.0015),  # 15-37 cm
    "blobs": (TextureSpec("blobs", "blobs"), 0.003),
    "carpet": (TextureSpec("carpet", "carpet"), 0.0015),
    "posters": (TextureSpec("posters", "posters"), 0.004),
    "doors": (TextureSpec("doors", "doors", (("wall_height", 2.7),)), 0.004),
    "asphalt": (TextureSpec("asphalt", "asphalt"), 0.01),
    "facade": (TextureSpec("facade", "facade"), 0.015),
    "sky": (TextureSpec("sky", "sky"), 0.08),
}

UP = np.array([0.0, 0.0, 1.0])


def _unit(v) -> np.ndarray:
    v = np.asarray(v, float)
    return v / np.linalg.norm(v)


class Builder:
    """Collects surfaces; picks random texture offsets from the scene's generator."""

    def __init__(self, rng: np.random.Generator):
        self.rng = rng
        self.surfaces: List[Surface] = []

    def face(self, centre, normal, up, width, height, texture, *, albedo=1.0, offset=None):
        """Rectangle centred at `centre`, visible from side `normal`, rows running against `up`."""
        n = _unit(normal)
        up = np.asarray(up, float)
        ev = -_unit(up - (up @ n) * n)
        eu = np.cross(n, ev)
        p0 = np.asarray(centre, float) - eu * width / 2 - ev * height / 2
        texel = LIBRARY[texture][1]
        if offset is None:
            offset = self.rng.uniform(0, SIZE, 2)
        self.surfaces.append(Surface(p0, eu, ev, (float(width), float(height)), texture, texel,
                                     tuple(float(o) for o in offset), float(albedo)))

    def room(self, lo, hi, floor, ceiling, walls, *, overlap=0.02, wall_offsets=None, ceiling_albedo=1.0):
        """Inward-facing box lo..hi: floor, ceiling, walls (-x, +x, -y, +y) textures. Floor and
        ceiling overlap the walls and walls overlap each other, so corners have no cracks."""
        lo, hi = np.asarray(lo, float), np.asarray(hi, float)
        c, d = (lo + hi) / 2, hi - lo
        self.face([c[0], c[1], lo[2]], UP, [0, 1, 0], d[0] + 2 * overlap, d[1] + 2 * overlap, floor)
        self.face([c[0], c[1], hi[2]], -UP, [0, 1, 0], d[0] + 2 * overlap, d[1] + 2 * overlap, ceiling,
                  albedo=ceiling_albedo)
        specs = [([lo[0], c[1], c[2]], [1, 0, 0], d[1]), ([hi[0], c[1], c[2]], [-1, 0, 0], d[1]),
                 ([c[0], lo[1], c[2]], [0, 1, 0], d[0]), ([c[0], hi[1], c[2]], [0, -1, 0], d[0])]
        for (centre, normal, width), tex in zip(specs, walls):
            off = None if wall_offsets is None else (self.rng.uniform(0, SIZE), wall_offsets)
            self.face(centre, normal, UP, width + 2 * overlap, d[2], tex, offset=off)

    def wall_segments(self, y, normal_y, x0, x1, z0, z1, textures, *, offset_y=None):
        """A wall at y (facing +-y) from x0 to x1 split into equal segments of the given textures."""
        edges = np.linspace(x0, x1, len(textures) + 1)
        for a, b, tex in zip(edges[:-1], edges[1:], textures):
            off = None if offset_y is None else (self.rng.uniform(0, SIZE), offset_y)
            self.face([(a + b) / 2, y, (z0 + z1) / 2], [0, normal_y, 0], UP, b - a + 0.02, z1 - z0, tex, offset=off)

    def box(self, lo, hi, sides, top):
        """Outward-facing box resting on the floor (no bottom face)."""
        lo, hi = np.asarray(lo, float), np.asarray(hi, float)
        c, d = (lo + hi) / 2, hi - lo
        self.face([c[0], c[1], hi[2]], UP, [1, 0, 0], d[1], d[0], top)
        for centre, normal, width in (([lo[0], c[1], c[2]], [-1, 0, 0], d[1]), ([hi[0], c[1], c[2]], [1, 0, 0], d[1]),
                                      ([c[0], lo[1], c[2]], [0, -1, 0], d[0]), ([c[0], hi[1], c[2]], [0, 1, 0], d[0])):
            self.face(centre, normal, UP, width, d[2], sides)

    def scene(self, name, lights, powers, ambient, space, motion, seed) -> Scene:
        keys = sorted({s.texture for s in self.surfaces})
        return Scene(name, self.surfaces, [LIBRARY[k][0] for k in keys], np.asarray(lights, float),
                     np.asarray(powers, float), float(ambient), space, motion, seed)


def _ceiling_lights(x0, x1, y, z, count):
    return [[x, y, z] for x in np.linspace(x0, x1, count)]


# ----------------------------------------------------------------------------- scenes

def room(rng, seed):
    """Living-room sized box (7 x 5 x 2.8 m): tiled floor, panel ceiling, brick, poster, wooden
    and blob walls, three pieces of furniture along the walls."""
    b = Builder(rng)
    b.room([0, 0, 0], [7, 5, 2.8], "tiles", "perforated_ceiling", ["bricks", "posters", "boards", "blobs"])
    b.box([0.2, 3.6, 0], [1.0, 4.8, 0.9], "planks", "checker")       # cabinet
    b.box([5.8, 0.3, 0], [6.7, 1.4, 0.75], "perforated", "carpet")    # metal table with clutter
    b.box([3.0, 4.3, 0], [4.6, 4.8, 1.6], "boards", "blobs")          # shelf
    space = CameraSpace(np.array([1.6, 1.4, 1.1]), np.array([5.4, 3.6, 1.7]), 0.0, 1.2, 0.12)
    return b.scene("room", [[2.3, 2.5, 2.5], [4.7, 2.5, 2.5]], [3.0, 3.0], 0.25, space, "handheld", seed)


def corridor(rng, seed):
    """Office corridor (24 x 2.6 x 2.7 m) with alternating wall treatments and end walls."""
    b = Builder(rng)
    L, Wd, Hh = 24.0, 2.6, 2.7
    b.face([L / 2, Wd / 2, 0], UP, [0, 1, 0], L + 0.04, Wd + 0.04, "tiles")
    b.face([L / 2, Wd / 2, Hh], -UP, [0, 1, 0], L + 0.04, Wd + 0.04, "perforated_ceiling")
    b.wall_segments(0.0, 1, 0, L, 0, Hh, ["posters", "boards", "bricks", "posters", "blobs", "boards"])
    b.wall_segments(Wd, -1, 0, L, 0, Hh, ["bricks", "posters", "blobs", "boards", "posters", "bricks"])
    b.face([0, Wd / 2, Hh / 2], [1, 0, 0], UP, Wd + 0.04, Hh, "posters")
    b.face([L, Wd / 2, Hh / 2], [-1, 0, 0], UP, Wd + 0.04, Hh, "bricks")
    space = CameraSpace(np.array([1.5, 0.9, 1.3]), np.array([L - 1.5, Wd - 0.9, 1.7]), 0.0, 0.7, 0.0)
    return b.scene("corridor", _ceiling_lights(2, L - 2, Wd / 2, Hh - 0.3, 6), [1.8] * 6, 0.3, space,
                   "handheld", seed)


def boxes(rng, seed):
    """Storage room (9 x 9 x 3.5 m) with crates of many textures stacked around a free centre."""
    b = Builder(rng)
    b.room([0, 0, 0], [9, 9, 3.5], "concrete", "plaster", ["checker", "bricks", "blobs", "posters"])
    sides = ["planks", "checker", "blobs", "boards", "carpet", "bricks", "perforated"]
    # crates in slots of a band 0.3..2.6 m (and 6.4..8.7 m) from the walls; the centre stays free
    band, middle = (0.3, 1.5, 6.4, 7.6), (3.3, 4.6)
    for x in band + middle:
        for y in band + middle:
            if (x in middle and y in middle) or rng.random() < 0.3:
                continue
            w, d, h = rng.uniform(0.6, 1.1), rng.uniform(0.6, 1.1), rng.uniform(0.5, 1.8)
            b.box([x, y, 0], [x + w, y + d, h], sides[int(rng.integers(len(sides)))],
                  sides[int(rng.integers(len(sides)))])
    space = CameraSpace(np.array([3.2, 3.2, 1.0]), np.array([5.8, 5.8, 1.8]), 0.0, 1.2, 0.15)
    return b.scene("boxes", [[3, 3, 3.1], [6, 6, 3.1]], [4.5, 4.5], 0.3, space, "handheld", seed)


def hospital(rng, seed):
    """Low-texture hospital corridor (30 x 2.4 x 2.7 m): plain walls with door frames, handrails
    and skirting, a tiled floor and a panel ceiling (like TartanAir 'hospital')."""
    b = Builder(rng)
    L, Wd, Hh = 30.0, 2.4, 2.7
    b.face([L / 2, Wd / 2, 0], UP, [0, 1, 0], L + 0.04, Wd + 0.04, "hospital_tiles")
    b.face([L / 2, Wd / 2, Hh], -UP, [0, 1, 0], L + 0.04, Wd + 0.04, "ceiling")
    b.wall_segments(0.0, 1, 0, L, 0, Hh, ["doors"] * 3, offset_y=0.0)
    b.wall_segments(Wd, -1, 0, L, 0, Hh, ["doors"] * 3, offset_y=0.0)
    b.face([0, Wd / 2, Hh / 2], [1, 0, 0], UP, Wd + 0.04, Hh, "doors", offset=(0.0, 0.0))
    b.face([L, Wd / 2, Hh / 2], [-1, 0, 0], UP, Wd + 0.04, Hh, "doors", offset=(0.0, 0.0))
    space = CameraSpace(np.array([1.5, 0.8, 1.3]), np.array([L - 1.5, Wd - 0.8, 1.7]), 0.0, 0.6, 0.0)
    return b.scene("hospital", _ceiling_lights(2.5, L - 2.5, Wd / 2, Hh - 0.3, 6), [1.8] * 6, 0.35,
                   space, "handheld", seed)


def office(rng, seed):
    """Open office (8 x 6 x 2.8 m): carpet, panel ceiling, window facade wall, bookshelves,
    posters; desks and cabinets."""
    b = Builder(rng)
    b.room([0, 0, 0], [8, 6, 2.8], "carpet", "perforated_ceiling", ["posters", "facade", "boards", "plaster"])
    b.box([1.0, 0.3, 0], [2.6, 1.1, 0.75], "planks", "blobs")          # desk with papers
    b.box([3.4, 0.3, 0], [5.0, 1.1, 0.75], "planks", "blobs")
    b.box([6.6, 4.4, 0], [7.7, 5.7, 1.9], "boards", "planks")          # cabinet
    b.box([0.3, 4.6, 0], [1.2, 5.7, 1.2], "mosaic", "blobs")
    space = CameraSpace(np.array([1.8, 1.9, 1.1]), np.array([6.2, 4.2, 1.7]), 0.0, 1.2, 0.1)
    return b.scene("office", [[2.5, 3, 2.5], [5.5, 3, 2.5]], [3.0, 3.0], 0.25, space, "handheld", seed)


def warehouse(rng, seed):
    """Warehouse hall (32 x 16 x 8 m): jointed concrete floor, brick walls, two long racks of
    goods along a main aisle a forklift-like camera drives down."""
    b = Builder(rng)
    b.room([0, 0, 0], [32, 16, 8], "concrete", "plaster", ["bricks", "bricks", "bricks", "bricks"],
           ceiling_albedo=0.6)
    for y0 in (2.0, 12.0):
        for x0 in (3.0, 11.0, 19.0):
            b.box([x0, y0, 0], [x0 + 7.0, y0 + 1.6, 3.5], "blobs", "planks")
    space = CameraSpace(np.array([2.0, 5.5, 1.6]), np.array([30.0, 10.5, 2.4]), 0.0, 0.8, 0.0)
    lights = [[x, y, 5.0] for x in (6, 16, 26) for y in (5, 11)]
    return b.scene("warehouse", lights, [14.0] * len(lights), 0.3, space, "car", seed)


def street(rng, seed):
    """Street canyon (60 x 14 m, sky at 20 m): asphalt road with a dashed centre line, tiled
    sidewalks, window facades with shop-front ground floors; sunlit from one side."""
    b = Builder(rng)
    L, half, road, top = 60.0, 7.0, 4.0, 20.0
    # road rows run across the street so the texture's centre line (row SIZE/2) lies at y = 0
    b.face([L / 2, 0, 0], UP, [0, 1, 0], L + 0.04, 2 * road, "asphalt",
           offset=(rng.uniform(0, SIZE), SIZE / 2 - road / LIBRARY["asphalt"][1]))
    for sgn in (-1, 1):
        b.face([L / 2, sgn * (road + half) / 2, 0], UP, [0, 1, 0], L + 0.04, half - road + 0.04, "tiles")
        b.wall_segments(sgn * half, -sgn, 0, L, 4.0, top, ["facade"] * 2)
        b.wall_segments(sgn * half, -sgn, 0, L, 0.0, 4.02, ["posters", "blobs", "bricks", "posters"])
    for x, normal in ((0.0, 1), (L, -1)):
        b.face([x, 0, top / 2], [normal, 0, 0], UP, 2 * half + 0.04, top, "facade")
    # the sky is not lit by the sun behind it: its albedo factor stands in for its own glow
    b.face([L / 2, 0, top], -UP, [0, 1, 0], L + 0.04, 2 * half + 0.04, "sky", albedo=2.4)
    space = CameraSpace(np.array([3.0, -2.5, 1.4]), np.array([L - 3.0, 2.5, 1.7]), 0.0, 0.3, 0.0)
    return b.scene("street", [[20.0, -250.0, 300.0]], [1.1e5], 0.35, space, "car", seed)


BUILDERS: Dict[str, Callable] = {
    "room": room, "corridor": corridor, "boxes": boxes, "hospital": hospital,
    "office": office, "warehouse": warehouse, "street": street,
}
