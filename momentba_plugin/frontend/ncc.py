"""The `ncc` similarity: zero-mean NCC of grey patches (no weights), on a Gaussian pyramid."""
from __future__ import annotations

from momentba_plugin.frontend.ncc_response import NccImage, ncc_maps
from momentba_plugin.frontend.pyramid import build_pyramid


class NccSimilarity:
    """Backend of SimilarityTracker(kind="ncc"). Prepared image: list of pyramid levels (`NccImage`)."""

    name = "ncc"
    default_tau = 0.02  #: METHOD_NOTES: tau 0.02 gave the best BA on the TartanAir clip with NCC
    default_min_score = 0.7  #: minimum NCC peak of a valid track

    def __init__(self, patch_radius: int = 4):
        self.patch_radius = int(patch_radius)

    def prepare(self, grey, levels: int):
        """Pyramid levels with their patch norms (every frame is searched as a current image)."""
        return [NccImage(level, self.patch_radius, precompute=True) for level in build_pyramid(grey, levels)]

    def num_levels(self, prepared) -> int:
        return len(prepared)

    def responses(self, ref, cur, level, ref_points, centres, radius):
        """(response (N, S, S) torch float32, valid (N, S, S) torch bool) at pyramid `level`
        (points in that level's px)."""
        return ncc_maps(ref[level], cur[level], ref_points, centres, radius)

    def detection_score(self, prepared, texture):
        """(score map, stride): the Shi-Tomasi map `texture` itself, at full resolution."""
        return texture, 1
