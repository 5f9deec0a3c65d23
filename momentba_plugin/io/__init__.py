"""Dataset sequences and trajectory files.

`load_sequence(path, format="auto", **options)` returns an `io.base.Sequence` for EuRoC,
TartanAir, KITTI odometry, TUM RGB-D, a plain image folder, or a synthetic sequence (a folder
written by `momentba synth`, or the spec `synthetic:SCENE[:frames]`). Loaders are imported only
when used, so importing this package stays cheap.
"""
from __future__ import annotations

import importlib
import inspect

from momentba_plugin.errors import ConfigError
from momentba_plugin.io.base import Frame, Sequence
from momentba_plugin.io.detect import detect_format

FORMATS = ("euroc", "tartanair", "kitti", "tum", "folder", "synthetic")

#: format -> (module, loader function). Options of each loader (all keyword, all with defaults):
#: euroc: camera="cam0", gt_max_diff=0.005; kitti: sequence=None; tum: max_diff=0.02;
#: folder: rate_hz=10.0, max_diff=0.02; all file formats: grey=None (True grey, False RGB, None as stored).
_LOADERS = {
    "euroc": ("momentba_plugin.io.euroc", "load_euroc"),
    "tartanair": ("momentba_plugin.io.tartanair", "load_tartanair"),
    "kitti": ("momentba_plugin.io.kitti", "load_kitti"),
    "tum": ("momentba_plugin.io.tum", "load_tum"),
    "folder": ("momentba_plugin.io.folder", "load_folder"),
    "synthetic": ("momentba_plugin.io.synthetic", "load_synthetic"),
}


def load_sequence(path, format: str = "auto", **options) -> Sequence:
    """Load the sequence at `path` (a folder, or 'synthetic:SCENE[:frames]').

    format: 'auto' (from the folder layout, see `detect_format`) or one of FORMATS. Options go
    to the format's loader; an option it does not take is a ConfigError naming it.
    """
    if format != "auto" and format not in FORMATS:
        raise ConfigError(f"unknown sequence format {format!r}: expected auto or one of {', '.join(FORMATS)}")
    fmt = detect_format(path) if format == "auto" else format
    module, name = _LOADERS[fmt]
    loader = getattr(importlib.import_module(module), name)
    accepted = [p for p in inspect.signature(loader).parameters if p not in ("path", "path_or_spec")]
    unknown = sorted(set(options) - set(accepted))
    if unknown:
        raise ConfigError(f"option(s) {', '.join(unknown)} not accepted by the {fmt} loader; "
                          f"accepted: {', '.join(accepted) or 'none'}")
    return loader(str(path), **options)


__all__ = ["FORMATS", "Frame", "Sequence", "detect_format", "load_sequence"]
