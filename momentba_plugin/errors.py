"""The exception hierarchy. Every error caused by bad input derives from `MomentBAError`.

Messages name the file (or the option), the field, and what was expected, so that a user can
fix the input without reading a traceback.
"""


class MomentBAError(Exception):
    """Root of every error MomentBA raises on purpose."""


class DatasetError(MomentBAError):
    """A sequence folder, image, pose or calibration file is missing, malformed or inconsistent."""


class ConfigError(MomentBAError):
    """A configuration file or option is malformed, unknown or out of range."""


class GeometryError(MomentBAError):
    """A geometric quantity is invalid (non-finite pose, non-SPD matrix, degenerate camera)."""


class SolverError(MomentBAError):
    """An optimisation problem is malformed or its solution cannot be trusted."""
