"""Tell a sequence's dataset format from its folder layout (or a `synthetic:` spec)."""
from __future__ import annotations

from pathlib import Path

from momentba_plugin.errors import DatasetError

SYNTHETIC_PREFIX = "synthetic:"

#: (format, what in the folder marks it), checked in this order; the text appears in errors.
LAYOUTS = (
    ("euroc", "mav0/ (or the folder is mav0/)"),
    ("tartanair", "image_left/"),
    ("kitti", "sequences/, or image_0/ with calib.txt"),
    ("tum", "rgb.txt"),
    ("synthetic", "images/, labels/, camera.yaml and groundtruth.txt"),
    ("folder", "camera.yaml or image files"),
)


def _is_synthetic_folder(p: Path) -> bool:
    return all((p / name).exists() for name in ("images", "labels", "camera.yaml", "groundtruth.txt"))


def _has_images(p: Path) -> bool:
    from momentba_plugin.io.folder import folder_images  # cv2 only when a folder gets this far

    return bool(folder_images(p))


def detect_format(path) -> str:
    """One of FORMATS for a sequence folder or 'synthetic:SCENE[:frames]'; DatasetError naming
    the path when it is missing, not a folder, or matches no known layout."""
    if str(path).startswith(SYNTHETIC_PREFIX):
        return "synthetic"
    p = Path(path)
    if not p.exists():
        raise DatasetError(f"sequence folder not found: {p}")
    if not p.is_dir():
        raise DatasetError(f"expected a sequence folder (or synthetic:SCENE[:frames]), got a file: {p}")
    if p.name == "mav0" or (p / "mav0").is_dir():
        return "euroc"
    if (p / "image_left").is_dir():
        return "tartanair"
    if (p / "sequences").is_dir() or ((p / "image_0").is_dir() and (p / "calib.txt").is_file()):
        return "kitti"
    if (p / "rgb.txt").is_file():
        return "tum"
    if _is_synthetic_folder(p):
        return "synthetic"
    if (p / "camera.yaml").is_file() or _has_images(p):
        return "folder"
    looked_for = "; ".join(f"{fmt}: {marks}" for fmt, marks in LAYOUTS)
    raise DatasetError(f"unknown dataset layout in {p}: found none of the marks ({looked_for})")
