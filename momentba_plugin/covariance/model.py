"""The whole step response -> (mu, Sigma), and the one switch between covariance kinds.

`make_covariance(kind, **options)` is what every caller (tracker, VO host, CLI, evaluation) uses;
`covariance_from_response(...)` is the same thing as one call.

Kinds (all return px^2 of the image the response was computed in):
  anisotropic   the moment covariance (DESIGN.md)
  isotropic     tr(Sigma)/2 * I of the clamped moment covariance (magnitude, no direction)
  constant      1 px^2 * I
  structure     Förstner structure tensor of the response map around mu, scale * M^-1 (DAC's idea
                applied to the score map; `structure_covariance` does the same on an image)
Whatever the kind, a FLAT / NAN / EMPTY / UNDERFLOW map gets eig_max * I: no information.
"""
from __future__ import annotations

from dataclasses import dataclass, fields

import torch

from momentba_plugin.covariance import checks
from momentba_plugin.covariance.flags import CovFlag
from momentba_plugin.covariance.moments import compiled_step, window_moments
from momentba_plugin.covariance.peak import subpixel_peak
from momentba_plugin.covariance.structure import structure_covariance
from momentba_plugin.errors import ConfigError

KINDS = ("anisotropic", "isotropic", "constant", "structure")


@dataclass
class CovarianceResult:
    """Per-match output of the covariance step (N matches)."""

    mu: torch.Tensor  #: (N, 2) sub-pixel match in response-map cells, x = column, y = row
    Sigma: torch.Tensor  #: (N, 2, 2) covariance, full-resolution px^2
    flags: torch.Tensor  #: (N,) int32 CovFlag bits
    peak: torch.Tensor  #: (N,) response value at the integer argmax
    entropy: torch.Tensor | None = None  #: (N,) H(P) in nats, when asked for
    moment_Sigma: torch.Tensor | None = None  #: (N, 2, 2) the anisotropic moment covariance (any kind)


@dataclass
class Peaks:
    """Located peaks of N response maps: what does not depend on tau, sigma_w or the kind."""

    C: torch.Tensor  #: (N, H, W) response as given (cells outside valid may hold anything)
    valid: torch.Tensor | None  #: (N, H, W) bool or None
    mu: torch.Tensor  #: (N, 2) sub-pixel peak, map cells
    peak: torch.Tensor  #: (N,) max value
    flags: torch.Tensor  #: (N,) int32 (BORDER_PEAK)


def locate_peaks(response, valid=None) -> Peaks:
    """Check the maps, find the integer argmax over the valid cells and its sub-pixel refinement."""
    response, valid = checks.response_maps(response, valid)
    mu, peak, border = subpixel_peak(response, valid)
    return Peaks(response, valid, mu, peak, border)


@dataclass(frozen=True)
class CovarianceModel:
    """Settings of the covariance step; build with `make_covariance`."""

    kind: str = "anisotropic"
    tau: float = 0.02  #: softmax temperature, response units (NCC default; calibrate it)
    sigma_w: float = 15.0  #: window std, full-resolution px
    eig_min: float = 0.01  #: px^2
    eig_max: float = 400.0  #: px^2 (the search radius squared: "anywhere in the window")
    cell_size: float = 1.0  #: full-resolution px per response-map cell
    structure_window: int = 2  #: box radius (cells) of the structure tensor
    structure_scale: float = 1e-3  #: response-noise variance of the structure kind (uncalibrated default)

    def __post_init__(self):
        if self.kind not in KINDS:
            raise ConfigError(f"covariance: unknown kind {self.kind!r}; expected one of {', '.join(KINDS)}")
        for name in ("tau", "sigma_w", "cell_size", "structure_scale"):
            checks.positive(name, getattr(self, name))
        checks.eig_bounds(self.eig_min, self.eig_max)
        if int(self.structure_window) != self.structure_window or self.structure_window < 1:
            raise ConfigError(f"structure_window: expected an integer >= 1, got {self.structure_window!r}")

    def from_response(self, response, valid=None, *, return_entropy: bool = False) -> CovarianceResult:
        """Sub-pixel match and covariance of N response maps (N, H, W); valid: optional bool mask.
        Where the compiled kernel is eligible (no entropy asked for), peaks and moments come from
        one pass over each map."""
        response, valid = checks.response_maps(response, valid)
        fast = None if return_entropy else compiled_step(response, valid, None, **self._moment_settings())
        if fast is None:
            return self.covariance_at(locate_peaks(response, valid), return_entropy=return_entropy)
        (mu, peak, border), mom = fast
        return self._result(Peaks(response, valid, mu, peak, border), mom)

    def covariance_at(self, peaks: "Peaks", *, return_entropy: bool = False) -> CovarianceResult:
        """The covariance step on already located peaks (the part that depends on tau, sigma_w, kind)."""
        mom = window_moments(peaks.C, peaks.mu, peaks.peak, peaks.valid, **self._moment_settings(),
                             want_entropy=return_entropy)
        return self._result(peaks, mom)

    def _moment_settings(self) -> dict:
        """The keyword arguments of `window_moments` / `compiled_step` this model fixes."""
        return dict(tau=self.tau, sigma_w=self.sigma_w, eig_bounds=(self.eig_min, self.eig_max), cell_size=self.cell_size)

    def _result(self, peaks: "Peaks", mom) -> CovarianceResult:
        """CovarianceResult of this kind from the located peaks and their moment covariance."""
        C, valid, mu = peaks.C, peaks.valid, peaks.mu
        flags = mom.flags | peaks.flags
        if self.kind == "anisotropic":  # window_moments already gave the uninformative maps eig_max * I
            Sigma = mom.Sigma
        else:
            Sigma = self._other_kind(C, valid, mu, mom.Sigma)
            uninformative = (flags & int(CovFlag.UNINFORMATIVE)) != 0
            eye = torch.eye(2, dtype=C.dtype, device=C.device)
            Sigma = torch.where(uninformative[:, None, None], self.eig_max * eye, Sigma)
        return CovarianceResult(mu=mu, Sigma=Sigma, flags=flags, peak=peaks.peak, entropy=mom.entropy,
                                moment_Sigma=mom.Sigma)

    def _other_kind(self, C, valid, mu, moment_Sigma) -> torch.Tensor:
        """(N, 2, 2) covariance of the isotropic, constant or structure kind (before the uninformative override)."""
        eye = torch.eye(2, dtype=C.dtype, device=C.device).expand(C.shape[0], 2, 2)
        if self.kind == "isotropic":
            return 0.5 * (moment_Sigma[:, 0, 0] + moment_Sigma[:, 1, 1])[:, None, None] * eye
        if self.kind == "constant":
            return eye.clone()
        if not C.shape[0]:
            return C.new_zeros(0, 2, 2)
        finite = torch.isfinite(C) if valid is None else (valid & torch.isfinite(C))
        Sigma = structure_covariance(
            torch.where(finite, C, torch.zeros_like(C)), mu, window=self.structure_window, scale=self.structure_scale,
            eig_min=self.eig_min, eig_max=self.eig_max, valid=finite,
        )
        return Sigma * (self.cell_size**2) if self.cell_size != 1.0 else Sigma

    def options(self) -> dict:
        """The settings as a plain dict (for YAML / run.json)."""
        return {f.name: getattr(self, f.name) for f in fields(self)}


def make_covariance(kind: str = "anisotropic", **options) -> CovarianceModel:
    """The covariance step of the given kind ('anisotropic', 'isotropic', 'constant', 'structure').

    options: tau, sigma_w, eig_min, eig_max, cell_size, structure_window, structure_scale (see
    `CovarianceModel`). Unknown kind or option -> ConfigError naming the valid ones.
    """
    known = {f.name for f in fields(CovarianceModel)} - {"kind"}
    unknown = sorted(set(options) - known)
    if unknown:
        raise ConfigError(f"covariance options: unknown {', '.join(unknown)}; expected any of {', '.join(sorted(known))}")
    return CovarianceModel(kind=kind, **options)


def covariance_from_response(response, *, tau, sigma_w=15.0, eig_min, eig_max, valid=None, kind="anisotropic",
                             return_entropy=False, **options) -> CovarianceResult:
    """Response maps (N, H, W) -> CovarianceResult (sub-pixel mu, Sigma, flags, peak); see `make_covariance`."""
    model = make_covariance(kind, tau=tau, sigma_w=sigma_w, eig_min=eig_min, eig_max=eig_max, **options)
    return model.from_response(response, valid, return_entropy=return_entropy)
