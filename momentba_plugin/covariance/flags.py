"""Per-match quality flags of the covariance step (bits of an int32 tensor)."""
from __future__ import annotations

import enum

import torch


class CovFlag(enum.IntFlag):
    """Why a covariance is not an ordinary moment estimate. 0 = ordinary."""

    FLAT = 1  #: the response is constant over the map: no information, Sigma = eig_max * I
    NAN = 2  #: a valid cell holds NaN or +inf: Sigma = eig_max * I
    EMPTY = 4  #: no valid cell (map entirely cut by the image border): Sigma = eig_max * I
    UNDERFLOW = 8  #: softmax x window vanished numerically (mu far from every peak): Sigma = eig_max * I
    BORDER_PEAK = 16  #: the argmax lies on the map edge or next to a masked cell: no sub-pixel fit,
    #: and the true peak may lie outside the search window
    CLAMPED_MAX = 32  #: the largest eigenvalue was clamped to eig_max (the spread is at least that)
    INPUT = 64  #: set by the tracker: the row's keypoint or search centre was not finite (or beyond
    #: +-1e6 px), so it was not tracked: valid False, kps NaN, Sigma = eig_max * I

    #: flags that replace the covariance by eig_max * I
    UNINFORMATIVE = FLAT | NAN | EMPTY | UNDERFLOW | INPUT


def describe(flags: int) -> str:
    """'FLAT|BORDER_PEAK' style text for one flags value ('OK' for 0)."""
    names = [f.name for f in CovFlag if f.value & int(flags) and f is not CovFlag.UNINFORMATIVE and f.name]
    return "|".join(names) if names else "OK"


def has(flags: torch.Tensor, flag: CovFlag) -> torch.Tensor:
    """Boolean tensor: which entries of an int flags tensor carry any bit of `flag`."""
    return (flags & int(flag)) != 0
