"""Correspondence covariances: response map -> (sub-pixel mu, Sigma px^2), variants, statistics.

Modules: `moments` (the paper's moment covariance), `peak` (argmax + sub-pixel fit), `spectral`
(closed-form 2x2 eigenvalue clamp), `structure` (Förstner / DAC baseline), `model` (the kind
switch used everywhere), `statistics`, `flags`, `fastpath` (the optional compiled kernel of the
no-autograd float32 CPU step, `_fastpeaks.c`; `MOMENTBA_NO_FASTPATH=1` turns it off).
"""
from momentba_plugin.covariance.flags import CovFlag, describe as describe_flags
from momentba_plugin.covariance.model import (
    KINDS,
    CovarianceModel,
    CovarianceResult,
    Peaks,
    covariance_from_response,
    locate_peaks,
    make_covariance,
)
from momentba_plugin.covariance.moments import MomentResult, moment_covariance
from momentba_plugin.covariance.peak import subpixel_peak
from momentba_plugin.covariance.spectral import clamp_eigenvalues
from momentba_plugin.covariance.statistics import covariance_statistics, entropy
from momentba_plugin.covariance.structure import structure_covariance

__all__ = [
    "KINDS", "CovFlag", "CovarianceModel", "CovarianceResult", "MomentResult", "Peaks", "locate_peaks", "clamp_eigenvalues",
    "covariance_from_response", "covariance_statistics", "describe_flags", "entropy", "make_covariance",
    "moment_covariance", "structure_covariance", "subpixel_peak",
]
