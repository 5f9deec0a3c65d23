"""Pinhole camera with OpenCV's radial-tangential ("radtan", plumb bob) or equidistant (cv2.fisheye)
distortion.

Frames and units: camera frame x right, y down, z forward (metres); pixels (u, v) = (column, row)
with pixel centres at integer coordinates. "Normalised" coordinates are (x, y) = (X/Z, Y/Z);
"undistorted pixels" are the ideal pinhole pixels ``K @ (x, y, 1)`` of the same ``K``, "distorted
pixels" are what the real image shows.

Distortion models, on normalised coordinates (x, y), r² = x² + y²:

* radtan, dist = (k1, k2, p1, p2[, k3]):
  ``x_d = x (1 + k1 r² + k2 r⁴ + k3 r⁶) + 2 p1 x y + p2 (r² + 2 x²)`` and
  ``y_d = y (1 + k1 r² + k2 r⁴ + k3 r⁶) + p1 (r² + 2 y²) + 2 p2 x y`` (cv2.projectPoints).
* equidistant, dist = (k1, k2, k3, k4): theta = atan(r),
  ``theta_d = theta (1 + k1 theta² + k2 theta⁴ + k3 theta⁶ + k4 theta⁸)``, ``(x_d, y_d) = theta_d / r (x, y)``
  (cv2.fisheye.projectPoints).
"""
from __future__ import annotations

import math
import numbers
from pathlib import Path

import numpy as np

from momentba_plugin import checks
from momentba_plugin.errors import ConfigError, GeometryError

MODELS = ("none", "radtan", "equidistant")
#: accepted numbers of distortion coefficients per model
_DIST_LENGTHS = {"none": (0,), "radtan": (4, 5), "equidistant": (4,)}
_REQUIRED_KEYS = ("fx", "fy", "cx", "cy", "width", "height")
_OPTIONAL_KEYS = ("distortion_model", "distortion")

#: undistortion stops when the re-distorted point is this close (pixels) to the input
UNDISTORT_TOL_PX = 1e-9
UNDISTORT_MAX_ITERS = 30
#: below this normalised radius the equidistant Jacobian uses its r -> 0 limit
_SMALL_RADIUS = 1e-6


# --------------------------------------------------------------------------------------------------
# Distortion models on normalised coordinates: each returns distorted points and d(distorted)/d(xy)
# --------------------------------------------------------------------------------------------------
def _radtan(xy: np.ndarray, dist: tuple):
    """Plumb-bob distortion of normalised points (N, 2) -> (xy_d (N, 2), Jacobian (N, 2, 2))."""
    k1, k2, p1, p2, k3 = (tuple(dist) + (0.0,))[:5]
    x, y = xy[:, 0], xy[:, 1]
    r2 = x * x + y * y
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    g = 2.0 * k1 + r2 * (4.0 * k2 + 6.0 * k3 * r2)  # d(radial)/dx = g x
    xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
    yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
    off = g * x * y + 2.0 * p1 * x + 2.0 * p2 * y
    J = np.stack([
        np.stack([radial + g * x * x + 2.0 * p1 * y + 6.0 * p2 * x, off], -1),
        np.stack([off, radial + g * y * y + 6.0 * p1 * y + 2.0 * p2 * x], -1),
    ], -2)
    return np.stack([xd, yd], -1), J


def _equidistant_theta_d(theta: np.ndarray, dist: tuple):
    """theta_d(theta) and its derivative d theta_d / d theta for the equidistant model."""
    k1, k2, k3, k4 = dist
    t2 = theta * theta
    poly = 1.0 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4)))
    dpoly = 1.0 + t2 * (3.0 * k1 + t2 * (5.0 * k2 + t2 * (7.0 * k3 + t2 * 9.0 * k4)))
    return theta * poly, dpoly


def _equidistant(xy: np.ndarray, dist: tuple):
    """Fisheye distortion of normalised points (N, 2) -> (xy_d (N, 2), Jacobian (N, 2, 2)).

    With s(r) = theta_d(atan r) / r, (x_d, y_d) = s (x, y) and J = s I + (s'(r)/r) (x, y)(x, y)^T.
    """
    r = np.linalg.norm(xy, axis=1)
    small = r < _SMALL_RADIUS
    rs = np.where(small, 1.0, r)
    theta = np.arctan(rs)
    theta_d, dtheta_d = _equidistant_theta_d(theta, dist)
    # as r -> 0: s = 1 + (k1 - 1/3) r² + O(r⁴), so s'(r)/r -> 2 (k1 - 1/3)
    s = np.where(small, 1.0, theta_d / rs)
    ds_over_r = np.where(small, 2.0 * (dist[0] - 1.0 / 3.0),
                         (dtheta_d / (1.0 + rs * rs) - theta_d / rs) / (rs * rs))
    J = s[:, None, None] * np.eye(2) + ds_over_r[:, None, None] * (xy[:, :, None] * xy[:, None, :])
    return s[:, None] * xy, J


def _det_2x2(J: np.ndarray) -> np.ndarray:
    return J[:, 0, 0] * J[:, 1, 1] - J[:, 0, 1] * J[:, 1, 0]


def _inverse_2x2(J: np.ndarray) -> np.ndarray:
    """Batched inverse of (N, 2, 2) matrices (0 where singular; callers check det separately)."""
    det = _det_2x2(J)
    inv_det = np.where(det != 0.0, 1.0 / np.where(det != 0.0, det, 1.0), 0.0)
    inv = np.stack([np.stack([J[:, 1, 1], -J[:, 0, 1]], -1), np.stack([-J[:, 1, 0], J[:, 0, 0]], -1)], -2)
    return inv * inv_det[:, None, None]


# --------------------------------------------------------------------------------------------------
# Validation helpers
# --------------------------------------------------------------------------------------------------
def _number(value, field: str, source: str, *, positive: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise ConfigError(f"{source}: field '{field}' must be a number, got {value!r}")
    v = float(value)
    if not math.isfinite(v):
        raise ConfigError(f"{source}: field '{field}' must be finite, got {value!r}")
    if positive and v <= 0.0:
        raise ConfigError(f"{source}: field '{field}' must be > 0, got {value!r}")
    return v


def _size(value, field: str, source: str) -> int:
    v = _number(value, field, source, positive=True)
    if v != int(v):
        raise ConfigError(f"{source}: field '{field}' must be a positive integer (pixels), got {value!r}")
    return int(v)


class PinholeCamera:
    """Pinhole intrinsics (fx, fy, cx, cy in pixels, image width x height) plus a distortion model.

    ``model`` is "none", "radtan" (dist = k1, k2, p1, p2[, k3], as OpenCV) or "equidistant"
    (dist = k1, k2, k3, k4, as cv2.fisheye). ``source`` names where the values came from and
    appears in the ConfigError raised for invalid values.
    """

    def __init__(self, fx, fy, cx, cy, width, height, model: str = "none", dist=(), *,
                 source: str = "PinholeCamera"):
        self.fx = _number(fx, "fx", source, positive=True)
        self.fy = _number(fy, "fy", source, positive=True)
        self.cx = _number(cx, "cx", source)
        self.cy = _number(cy, "cy", source)
        self.width = _size(width, "width", source)
        self.height = _size(height, "height", source)
        if model not in MODELS:
            raise ConfigError(f"{source}: field 'distortion_model' must be one of {', '.join(MODELS)}, got {model!r}")
        self.model = model
        if isinstance(dist, (str, bytes)) or not hasattr(dist, "__len__"):
            raise ConfigError(f"{source}: field 'distortion' must be a list of numbers, got {dist!r}")
        self.dist = tuple(_number(d, f"distortion[{i}]", source) for i, d in enumerate(dist))
        if len(self.dist) not in _DIST_LENGTHS[model]:
            expected = " or ".join(str(n) for n in _DIST_LENGTHS[model])
            raise ConfigError(f"{source}: field 'distortion' must have {expected} coefficients for model "
                              f"{model!r}, got {len(self.dist)}")

    # ---------------------------------------------------------------------------------- properties
    @property
    def K(self) -> np.ndarray:
        """3x3 float64 intrinsic matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def params(self) -> tuple:
        """(fx, fy, cx, cy) in pixels."""
        return (self.fx, self.fy, self.cx, self.cy)

    @property
    def is_distorted(self) -> bool:
        """Whether the model distorts at all (a model with all-zero coefficients counts as none)."""
        return self.model != "none" and any(d != 0.0 for d in self.dist)

    def __repr__(self) -> str:
        dist = f", model={self.model!r}, dist={self.dist}" if self.model != "none" else ""
        return (f"PinholeCamera(fx={self.fx}, fy={self.fy}, cx={self.cx}, cy={self.cy}, "
                f"width={self.width}, height={self.height}{dist})")

    def __eq__(self, other) -> bool:
        return isinstance(other, PinholeCamera) and self.to_dict() == other.to_dict()

    __hash__ = None

    # ------------------------------------------------------------------------- pixel <-> normalised
    def _to_normalised(self, uv: np.ndarray) -> np.ndarray:
        return (uv - np.array([self.cx, self.cy])) / np.array([self.fx, self.fy])

    def _to_pixels(self, xy: np.ndarray) -> np.ndarray:
        return xy * np.array([self.fx, self.fy]) + np.array([self.cx, self.cy])

    def _distort_normalised(self, xy: np.ndarray):
        """(distorted normalised points, d distorted / d xy) for normalised points (N, 2)."""
        if self.model == "radtan":
            return _radtan(xy, self.dist)
        if self.model == "equidistant":
            return _equidistant(xy, self.dist)
        return xy.copy(), np.broadcast_to(np.eye(2), (len(xy), 2, 2)).copy()

    # ---------------------------------------------------------------------------------- projection
    def project_undistorted(self, P_c, min_depth: float = 1e-6):
        """Ideal pinhole pixels of camera-frame points P_c (N, 3) (metres).

        Returns (uv (N, 2), valid (N,)): valid where z > min_depth; the rows that are not valid
        are set to 0 and must not be used.
        """
        P = _check_points(P_c, 3, "project(P_c)")
        valid = P[:, 2] > min_depth
        z = np.where(valid, P[:, 2], 1.0)
        xy = np.where(valid[:, None], P[:, :2] / z[:, None], 0.0)
        return np.where(valid[:, None], self._to_pixels(xy), 0.0), valid

    def project(self, P_c, min_depth: float = 1e-6):
        """Distorted pixels (what the image shows) of camera-frame points P_c (N, 3).

        Returns (uv (N, 2), valid (N,)) as `project_undistorted`.
        """
        P = _check_points(P_c, 3, "project(P_c)")
        valid = P[:, 2] > min_depth
        z = np.where(valid, P[:, 2], 1.0)
        xy = np.where(valid[:, None], P[:, :2] / z[:, None], 0.0)
        xy_d, _ = self._distort_normalised(xy)
        return np.where(valid[:, None], self._to_pixels(xy_d), 0.0), valid

    # -------------------------------------------------------------------------------- distortion
    def distort_points(self, uv_undist) -> np.ndarray:
        """Distorted pixels (N, 2) of ideal pinhole pixels (N, 2) of the same K."""
        uv = _check_points(uv_undist, 2, "distort_points(uv_undist)")
        if not self.is_distorted:
            return uv.copy()
        xy_d, _ = self._distort_normalised(self._to_normalised(uv))
        return self._to_pixels(xy_d)

    def distortion_jacobian(self, uv_undist) -> np.ndarray:
        """d(distorted px)/d(undistorted px) (N, 2, 2) at ideal pinhole pixels (N, 2)."""
        uv = _check_points(uv_undist, 2, "distortion_jacobian(uv_undist)")
        _, J = self._distort_normalised(self._to_normalised(uv))
        return self._jacobian_to_pixels(J)

    def _jacobian_to_pixels(self, J_norm: np.ndarray) -> np.ndarray:
        """Normalised-coordinate Jacobian -> pixel Jacobian: diag(f) J diag(1/f)."""
        f = np.array([self.fx, self.fy])
        return J_norm * f[None, :, None] / f[None, None, :]

    def _undistort_normalised(self, uv: np.ndarray):
        """(undistorted normalised points (N, 2), converged (N,)) of distorted pixels (N, 2)."""
        xy_d = self._to_normalised(uv)
        if not self.is_distorted:
            return xy_d, np.ones(len(uv), dtype=bool)
        if self.model == "equidistant":
            return self._undistort_equidistant(xy_d)
        return self._undistort_gauss_newton(xy_d)

    def _residual_px(self, xy: np.ndarray, xy_d: np.ndarray):
        """(distort(xy) - xy_d in normalised units, its largest component in pixels, Jacobian)."""
        pred, J = self._distort_normalised(xy)
        res = pred - xy_d
        res_px = np.max(np.abs(res) * np.array([self.fx, self.fy]), axis=1)
        return res, res_px, J

    def _undistort_gauss_newton(self, xy_d: np.ndarray):
        """Invert the distortion by Gauss-Newton (here Newton: the system is square), per point."""
        xy = xy_d.copy()
        res, res_px, J = self._residual_px(xy, xy_d)
        for _ in range(UNDISTORT_MAX_ITERS):
            active = res_px >= UNDISTORT_TOL_PX
            if not np.any(active):
                break
            J_inv = _inverse_2x2(J[active])
            xy[active] -= np.einsum("nij,nj->ni", J_inv, res[active])
            res_a, res_px_a, J_a = self._residual_px(xy[active], xy_d[active])
            res[active], res_px[active], J[active] = res_a, np.nan_to_num(res_px_a, nan=np.inf), J_a
        converged = (res_px < UNDISTORT_TOL_PX * 100) & np.all(np.isfinite(xy), axis=1) & (_det_2x2(J) > 0)
        return np.where(np.isfinite(xy), xy, 0.0), converged

    def _undistort_equidistant(self, xy_d: np.ndarray):
        """Invert the fisheye model: Newton on theta_d(theta) = |xy_d| (1-D), then r = tan(theta)."""
        target = np.linalg.norm(xy_d, axis=1)
        theta = np.minimum(target, 0.5 * np.pi - 1e-6)
        for _ in range(UNDISTORT_MAX_ITERS):
            theta_d, dtheta_d = _equidistant_theta_d(theta, self.dist)
            step = (theta_d - target) / np.where(dtheta_d > 0, dtheta_d, 1.0)
            theta = np.clip(theta - step, 0.0, 0.5 * np.pi - 1e-9)
            if np.all(np.abs(step) * max(self.fx, self.fy) < UNDISTORT_TOL_PX):
                break
        theta_d, dtheta_d = _equidistant_theta_d(theta, self.dist)
        res_px = np.abs(theta_d - target) * max(self.fx, self.fy)
        converged = (res_px < UNDISTORT_TOL_PX * 100) & (dtheta_d > 0) & (theta < 0.5 * np.pi - 1e-6)
        # (x, y) = tan(theta) / theta_d * (x_d, y_d); the ratio tends to 1 as theta -> 0
        ratio = np.where(target > _SMALL_RADIUS, np.tan(theta) / np.where(target > _SMALL_RADIUS, target, 1.0), 1.0)
        return ratio[:, None] * xy_d, converged

    def undistort_points(self, uv, return_mask: bool = False):
        """Ideal pinhole pixels (N, 2) of distorted pixels uv (N, 2), same K; exact to ~1e-9 px.

        Where the distortion model folds over (radtan far outside the calibrated field of view),
        a point has several preimages; Newton's iteration starts at the distorted point itself and
        only a preimage with det J > 0 counts as converged (in practice the principal point's branch).

        Points whose undistortion does not converge (outside the region where the distortion is
        invertible) raise GeometryError, unless ``return_mask`` is set: then returns
        ``(uv_undist, converged)`` and the rows where ``converged`` is False hold the last
        iterate and must not be used.
        """
        uv = _check_points(uv, 2, "undistort_points(uv)")
        if not self.is_distorted:
            return (uv.copy(), np.ones(len(uv), dtype=bool)) if return_mask else uv.copy()
        xy, converged = self._undistort_normalised(uv)
        if return_mask:
            return self._to_pixels(xy), converged
        _raise_unconverged(converged, uv, "undistort_points")
        return self._to_pixels(xy)

    def undistortion_jacobian(self, uv) -> np.ndarray:
        """d(undistorted px)/d(distorted px) (N, 2, 2) at distorted pixels uv (N, 2).

        The inverse of the distortion Jacobian at the undistorted point. Carries a covariance
        measured in the distorted image to the undistorted pixels the BA uses:
        ``Sigma_u = J @ Sigma_d @ J.T`` (px²).
        """
        uv = _check_points(uv, 2, "undistortion_jacobian(uv)")
        xy, converged = self._undistort_normalised(uv)
        _raise_unconverged(converged, uv, "undistortion_jacobian")
        _, J = self._distort_normalised(xy)
        return _inverse_2x2(self._jacobian_to_pixels(J))

    def unproject(self, uv, depth=None) -> np.ndarray:
        """Camera-frame rays (N, 3) with z = 1 through distorted pixels uv (N, 2), or the points at
        ``depth`` (scalar or (N,), metres along z) when given."""
        uv = _check_points(uv, 2, "unproject(uv)")
        xy, converged = self._undistort_normalised(uv)
        _raise_unconverged(converged, uv, "unproject")
        rays = np.concatenate([xy, np.ones((len(xy), 1))], axis=1)
        if depth is None:
            return rays
        d = np.asarray(depth, dtype=np.float64)
        if d.ndim > 1 or (d.ndim == 1 and len(d) != len(rays)) or not np.all(np.isfinite(d)):
            raise GeometryError(f"unproject(depth): expected a finite scalar or ({len(rays)},) array, got shape {d.shape}")
        return rays * (d[:, None] if d.ndim == 1 else d)

    # ------------------------------------------------------------------------------- derived cameras
    def undistorted(self) -> "PinholeCamera":
        """The same K and image size without distortion (the camera of undistorted pixels)."""
        return PinholeCamera(self.fx, self.fy, self.cx, self.cy, self.width, self.height)

    def scaled(self, s: float) -> "PinholeCamera":
        """The camera of the image resized by ``s`` (e.g. 0.5 per pyramid level).

        Pixel centres stay at integers: c' = (c + 0.5) s - 0.5, f' = f s; size rounds half up
        (753 px at 0.5 -> 377, as cv2.pyrDown). Distortion acts on normalised coordinates and is kept.
        """
        s = _number(s, "s", "PinholeCamera.scaled", positive=True)
        return PinholeCamera(self.fx * s, self.fy * s, (self.cx + 0.5) * s - 0.5, (self.cy + 0.5) * s - 0.5,
                             max(1, math.floor(self.width * s + 0.5)), max(1, math.floor(self.height * s + 0.5)),
                             self.model, self.dist)

    def in_image(self, uv, border: float = 0.0) -> np.ndarray:
        """Bool mask (N,): finite and ``border <= u <= width - 1 - border`` (same for v), i.e. the
        point and its bilinear neighbours lie ``border`` pixels inside the image."""
        uv = np.asarray(uv, dtype=np.float64)
        if uv.ndim != 2 or uv.shape[1] != 2:
            raise GeometryError(f"in_image(uv): expected an (N, 2) array, got shape {uv.shape}")
        with np.errstate(invalid="ignore"):
            return ((uv[:, 0] >= border) & (uv[:, 0] <= self.width - 1 - border)
                    & (uv[:, 1] >= border) & (uv[:, 1] <= self.height - 1 - border))

    # ------------------------------------------------------------------------------------ (de)serialise
    def to_dict(self) -> dict:
        """{fx, fy, cx, cy, width, height[, distortion_model, distortion]} (plain Python types)."""
        d = {"fx": self.fx, "fy": self.fy, "cx": self.cx, "cy": self.cy, "width": self.width, "height": self.height}
        if self.model != "none":
            d["distortion_model"] = self.model
            d["distortion"] = list(self.dist)
        return d

    @classmethod
    def from_dict(cls, d, source: str = "<dict>") -> "PinholeCamera":
        """Camera from a `to_dict`-style mapping; ConfigError naming ``source`` and the field otherwise."""
        if not isinstance(d, dict):
            raise ConfigError(f"{source}: expected a mapping with keys {', '.join(_REQUIRED_KEYS)}, got {type(d).__name__}")
        unknown = sorted(str(k) for k in d if k not in _REQUIRED_KEYS + _OPTIONAL_KEYS)
        if unknown:
            raise ConfigError(f"{source}: unknown field(s) {', '.join(unknown)}; allowed: "
                              f"{', '.join(_REQUIRED_KEYS + _OPTIONAL_KEYS)}")
        missing = [k for k in _REQUIRED_KEYS if k not in d]
        if missing:
            raise ConfigError(f"{source}: missing field(s) {', '.join(missing)}")
        model = d.get("distortion_model", "none")
        dist = d.get("distortion", [])
        if dist is None:
            dist = []
        if "distortion" in d and "distortion_model" not in d and len(dist) > 0:
            raise ConfigError(f"{source}: field 'distortion' given without 'distortion_model' "
                              f"(one of {', '.join(MODELS)})")
        if not isinstance(dist, (list, tuple)):
            raise ConfigError(f"{source}: field 'distortion' must be a list of numbers, got {dist!r}")
        return cls(*(d[k] for k in _REQUIRED_KEYS), model=model, dist=dist, source=source)

    @classmethod
    def from_yaml(cls, path) -> "PinholeCamera":
        """Camera from a camera.yaml file (the `to_dict` keys); ConfigError naming the file otherwise."""
        from momentba_plugin.yamlfile import read_yaml

        return cls.from_dict(read_yaml(path, "camera file"), source=str(Path(path)))

    def to_yaml(self, path) -> None:
        """Write the camera as camera.yaml (`to_dict` keys)."""
        import yaml

        path = Path(path)
        try:
            path.write_text(yaml.safe_dump(self.to_dict(), sort_keys=False))
        except OSError as exc:
            raise ConfigError(f"{path}: cannot write camera file ({exc.strerror or exc})") from None


def _check_points(a, k: int, name: str) -> np.ndarray:
    """``a`` as a finite float64 (N, k) array; GeometryError naming ``name`` otherwise."""
    return checks.real_array(a, name, (k,), error=GeometryError)


def _raise_unconverged(converged: np.ndarray, uv: np.ndarray, what: str) -> None:
    if not np.all(converged):
        bad = np.flatnonzero(~converged)
        raise GeometryError(
            f"{what}: undistortion did not converge for {len(bad)} of {len(uv)} point(s) (first at "
            f"pixel ({uv[bad[0], 0]:.3f}, {uv[bad[0], 1]:.3f})), outside the region where the distortion "
            f"model is invertible; use undistort_points(..., return_mask=True) to filter them")
