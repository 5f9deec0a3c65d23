"""SimilarityTracker: detection, coarse-to-fine tracking with full response maps, moment covariances.

    tracker = SimilarityTracker(kind="learned" | "ncc", num_features=1000, covariance="anisotropic", **options)
    kps = tracker.detect(image)                                   # (N, 2) (u, v) px
    res = tracker.track(ref_image, cur_image, kps, predicted=None)  # TrackResult

Tracking, per keypoint: start at `predicted` (or the keypoint itself); on each coarser pyramid level
(coarsest first) search a (2*coarse_radius+1)^2 window and move the centre to the sub-pixel peak;
at full resolution compute the final (2*search_radius+1)^2 map (41x41 by default), which gives the
match mu, the score (peak value) and the covariance (`momentba_plugin.covariance`, cells cut by the
image border masked). A track is valid when its reference patch is not blank, its peak >=
min_score, its map is informative, its peak is not on the map edge, and the reverse search
(current -> reference, a (2*fb_radius+1)^2 window where the coarse-to-fine displacement points
back to) comes back within fb_threshold px. The reverse search runs only for tracks that pass the
other gates (TrackResult.fb_error is inf for the rest).

Per-image work (pyramid, network) is cached: `prepare(image)` returns a handle that `track` and
`detect` accept in place of the array; plain arrays are also remembered in a small LRU keyed by
id(image) (the cache keeps a reference, so the id cannot be reused while cached). A VO that passes
the same array object for frame k as `cur_image` and then as `ref_image` processes it once. Do not
modify an array in place after passing it (or pass a fresh `prepare` handle). `prepare` may run on
another thread while this one tracks (the VO runner prepares the next frame ahead): the LRU is
locked, the per-image work itself only reads the network.
"""
from __future__ import annotations

import logging
import math
import threading
import time
from collections import OrderedDict
from contextlib import contextmanager
from dataclasses import dataclass, fields, replace

import numpy as np
import torch

from momentba_plugin.covariance import CovFlag, locate_peaks, make_covariance, subpixel_peak
from momentba_plugin.covariance.spectral import clamp_eigenvalues
from momentba_plugin.errors import ConfigError
from momentba_plugin.frontend import fastcorr
from momentba_plugin.frontend.ambiguity import ambiguous
from momentba_plugin.frontend.coarse_ambiguity import ambiguity_covariance
from momentba_plugin.frontend.detector import DetectorOptions, select_keypoints, shi_tomasi_score
from momentba_plugin.frontend.image import check_points, to_grey_float32
from momentba_plugin.frontend.memory import keep_freed_memory
from momentba_plugin.frontend.ncc_response import NccImage, ncc_maps
from momentba_plugin.frontend.result import TrackResult

log = logging.getLogger(__name__)

KINDS = ("learned", "ncc")
#: Shi-Tomasi floor of the detector's fill-in per kind (TrackerOptions.fill_texture). learned on the
#: TartanAir hospital clip: none 175/189 frames tracked, 1e-5 180/189, 3e-5 189/189. ncc: off, as
#: its fill-in (3e-5) lost the tiny synthetic clip of tests/test_eval_cli.py (TartanAir: 184 -> 187/189).
DEFAULT_FILL_TEXTURE = {"learned": 3e-5, "ncc": math.inf}
#: TrackerOptions.min_peak_ratio per kind (1: off). learned 1.5: the smallest ratio of the sweep in
#: `eval/tracking_accuracy.py --analyse` that lifts the fraction of valid tracks within 3 px on the
#: synthetic pairs to LK's (0.92 -> 0.96, 680 -> 579 tracks/pair); 2 gave 0.97 but kept so few tracks
#: that the learned VO needed 32 frames to initialise on TartanAir P000 (189/189 tracked at 1.5).
DEFAULT_PEAK_RATIO = {"learned": 1.5, "ncc": 1.0}
#: TrackerOptions.refine_radius per kind (0: off). The learned descriptors live on a stride-2 grid, so
#: their peak is pixel-locked (median error 0.48-0.57 px on synthetic pairs, 0.74 px on TartanAir); a
#: 5x5 full-resolution NCC search around it halves that (0.22-0.23 px, 0.46 px) and keeps the same
#: tracks within 3 px. ncc: its final map already is that search.
DEFAULT_REFINE_RADIUS = {"learned": 2, "ncc": 0}


@dataclass(frozen=True)
class TrackerOptions:
    """Every option of SimilarityTracker (all have defaults; unknown names are a ConfigError).

    search_radius: final map half-size, px (20 -> 41x41). coarse_radius: half-size on coarser levels,
    in that level's px. levels: pyramid levels including full resolution (3: searches reach about
    +-(4+2)*coarse_radius + search_radius = +-92 px in theory, but a 64 x 52 px shift is lost; levels=4
    with coarse_radius=8 tracks it, costs 30% less, and is as accurate on TartanAir, but loses a few
    55 px tracks on 320x240 images, docs/frontend-and-training.md). coarse_margin: a coarse level moves the centre
    only when its peak beats the response at the current centre by this much (a small motion is not
    thrown onto a repeated pattern far away). fb_radius / fb_threshold: reverse-check window
    half-size (None: search_radius; 8 is as selective, as a wrong forward match moves the reverse
    window away from the keypoint, and 6x cheaper) and tolerance, px (fb_threshold <= 0 disables the check). min_score: peak similarity of
    a valid track (None: the kind's default). tau: softmax temperature (None: the kind's calibrated
    value). sigma_w, eig_min, eig_max: covariance window (px) and eigenvalue clamp (px^2). eig_min
    0.25 px^2 (0.5 px) is the floor of a match's localisation: below it the response shape says more
    about the patch than about the match error, and the VO weighted by the raw, over-confident
    covariances did worse than constant weights (eval/covariance_ablation.py; docs/experiments.md, "The
    eigenvalue floor").
    patch_radius: NCC patch half-size. weights: folder with trained weights, or the name of shipped ones
    (`learned.PACKAGED_WEIGHTS`, e.g. "separable"; None: the shipped default).
    threads: torch threads during each detect/prepare/track call (set on entry, restored on exit;
    1: with other jobs on the two cores, 2 OpenMP threads made a track step 8-12x slower, see
    benchmarks/bench_frontend.py). kernel_threads: threads of the compiled correlation kernel in each
    track call (`fastcorr.kernel_threads`: bands of maps at once, outputs bit-identical to one
    thread's; a thread that waits for a busy core delays the step; docs/frontend-and-training.md
    "Speed"). cache_size: prepared images kept. nms_radius, border, rel_threshold,
    min_texture: detector NMS radius (image px), border margin (px), minimum score as a
    fraction of the image's best, and the Shi-Tomasi level below which no keypoint is placed (a
    blank image gives none). fill_texture: in grid cells where that leaves no keypoint, Shi-Tomasi
    maxima above this lower level fill in (ORB-SLAM's per-cell lower FAST threshold; None: the
    kind's default, learned 3e-5, ncc off; math.inf: off).
    On the TartanAir hospital clip (frame 0 -> 2, learned), points with Shi-Tomasi 1e-5..1e-4
    stayed valid about as often as those above 1e-4 (16-33% vs 21%), points below 1e-5 almost
    never (2%).
    """

    search_radius: int = 20
    coarse_radius: int = 12
    #: half-size on the coarse levels below the coarsest, in that level's px (None: coarse_radius):
    #: they only correct the coarser level's centre, so a smaller window does less work. 6 cuts the
    #: level-1 maps from 25x25 to 13x13 cells; on synthetic pairs (room, hospital, office, frame gaps
    #: 1 and 4) the fractions within 1 / 3 px stay within 0.01, but there are 2-3% fewer valid tracks
    #: at gap 4 (docs/frontend-and-training.md, "Speed"), so it is not the default.
    inner_coarse_radius: int | None = None
    levels: int = 3
    coarse_margin: float = 0.1
    fb_radius: int | None = 8
    fb_threshold: float = 1.0
    min_score: float | None = None
    tau: float | None = None
    sigma_w: float = 15.0
    eig_min: float = 0.25
    eig_max: float = 100.0
    patch_radius: int = 4
    weights: str | None = None
    threads: int = 1
    kernel_threads: int = 1
    cache_size: int = 4
    nms_radius: int = 2
    border: int = 8
    rel_threshold: float = 0.002  # 0.01 keeps ~40% fewer tracks on the TartanAir hospital clip
    min_texture: float = 1e-4
    fill_texture: float | None = None  # None: DEFAULT_FILL_TEXTURE[kind]
    #: ratio test on the final map: a valid track's peak must be at least this many times as probable
    #: under softmax(C / tau) as the best other local maximum farther than 2.5 px, i.e. peak - second
    #: >= tau * ln(ratio) (ORB / SIFT's second-nearest-neighbour test; frontend.ambiguity). None: the
    #: kind's default (DEFAULT_PEAK_RATIO); 1: off.
    min_peak_ratio: float | None = None
    #: half-size (px) of a full-resolution NCC search (patch_radius patches) around each final match
    #: that refines its sub-pixel position; the covariance is then the moment covariance of the
    #: tracker's own map about the refined position. A refinement whose NCC peak lies on the border of
    #: that small window (the match is off by more) is not applied. None: the kind's default
    #: (DEFAULT_REFINE_RADIUS); 0: off.
    refine_radius: int | None = None
    #: weight of the coarse levels' ambiguity covariance added to the final one (0: off): on each
    #: coarse level that moved the search centre, the second moment (px^2), under softmax(C / tau), of
    #: the response mass farther than 2.5 cells from the cell it moved to (frontend.coarse_ambiguity),
    #: summed over the levels; the sum's eigenvalues are then clamped to [eig_min, eig_max] again. A
    #: level that keeps its centre (the prediction, or the keypoint) chose nothing among the map's
    #: modes and adds nothing. Applies to the anisotropic and isotropic covariances (isotropic: its
    #: trace / 2 * I). Off by default: learned 0.25 ranks the errors of held-out real pairs far better
    #: (DAC Spearman 0.44-0.92 -> 0.93-1.00 over five seeds) with the VO unchanged on the synthetic
    #: scenes, but the shared TartanAir clip's learned anisotropic r_rel left its spread (with the VO's
    #: former size^0.30 calibration; docs/covariance.md "A wrong coarse choice")
    coarse_ambiguity: float = 0.0

    def __post_init__(self):
        for name in ("search_radius", "coarse_radius", "inner_coarse_radius", "levels", "fb_radius", "patch_radius",
                     "threads", "kernel_threads", "cache_size"):
            value = getattr(self, name)
            if name in ("fb_radius", "inner_coarse_radius") and value is None:
                continue
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
                raise ConfigError(f"SimilarityTracker option {name}: expected an integer >= 1, got {value!r}")
        for name in ("rel_threshold", "min_texture", "fill_texture", "min_peak_ratio", "coarse_ambiguity"):
            value = getattr(self, name)
            if name in ("fill_texture", "min_peak_ratio") and value is None:
                continue
            if isinstance(value, bool) or not isinstance(value, (int, float, np.number)) or not value >= 0:
                raise ConfigError(f"SimilarityTracker option {name}: expected a number >= 0, got {value!r}")
        r = self.refine_radius
        if r is not None and (isinstance(r, bool) or not isinstance(r, (int, np.integer)) or r < 0):
            raise ConfigError(f"SimilarityTracker option refine_radius: expected an integer >= 0, got {r!r}")


@dataclass
class PreparedImage:
    """Per-image work of a tracker: the grey image and the backend's pyramid/features."""

    grey: np.ndarray
    features: object
    kind: str
    ncc: object = None  #: full-resolution NccImage for the sub-pixel refinement (made by `prepare`)


class SimilarityTracker:
    """See the module docstring. kind: 'learned' | 'ncc'; covariance: 'anisotropic' | 'isotropic' |
    'constant' | 'structure'; options: `TrackerOptions` fields."""

    def __init__(self, kind: str = "learned", num_features: int = 1000, covariance: str = "anisotropic", **options):
        if kind not in KINDS:
            raise ConfigError(f"SimilarityTracker kind {kind!r}: expected one of {', '.join(KINDS)} (ORB: OrbFrontend)")
        known = {f.name for f in fields(TrackerOptions)}
        unknown = sorted(set(options) - known)
        if unknown:
            raise ConfigError(f"SimilarityTracker: unknown option(s) {', '.join(unknown)}; known: {', '.join(sorted(known))}")
        self.kind = kind
        self.options = opt = TrackerOptions(**options)
        if kind == "ncc":
            from momentba_plugin.frontend.ncc import NccSimilarity
            self.backend = NccSimilarity(opt.patch_radius)
        else:
            from momentba_plugin.frontend.learned import LearnedSimilarity
            self.backend = LearnedSimilarity(opt.weights)
        self.tau = float(self.backend.default_tau if opt.tau is None else opt.tau)
        self.min_score = float(self.backend.default_min_score if opt.min_score is None else opt.min_score)
        self.fill_texture = float(DEFAULT_FILL_TEXTURE[kind] if opt.fill_texture is None else opt.fill_texture)
        self.refine_radius = int(DEFAULT_REFINE_RADIUS[kind] if opt.refine_radius is None else opt.refine_radius)
        if kind == "ncc" and self.refine_radius:
            raise ConfigError("SimilarityTracker option refine_radius: the ncc tracker's final map already is a "
                              "full-resolution NCC search; use 0")
        self.covariance = make_covariance(covariance, tau=self.tau, sigma_w=opt.sigma_w,
                                          eig_min=opt.eig_min, eig_max=opt.eig_max)
        self.detector_options = DetectorOptions(num_features=num_features, nms_radius=opt.nms_radius,
                                                border=opt.border, rel_threshold=opt.rel_threshold)
        self._cache: OrderedDict = OrderedDict()
        self._cache_lock = threading.Lock()  # prepare() may run on another thread (see the module docstring)
        #: seconds spent per stage by the last `track` call: prepare (pyramid + network or NCC patch
        #: norms of uncached images), coarse (coarse-level searches), correlation (final maps), covariance, fb (reverse
        #: check), finish (validity gates and output arrays)
        self.last_timings: dict = {}

    # --- per-image work -------------------------------------------------------------------------
    def prepare(self, image, name: str = "image") -> PreparedImage:
        """Grey conversion, pyramid/network features and, with the learned refinement, its full-resolution
        NCC patch norms of `image` (cached; see the module docstring)."""
        if isinstance(image, PreparedImage):
            if image.kind != self.kind:
                raise ConfigError(f"{name}: prepared by a {image.kind!r} tracker, this one is {self.kind!r}")
            return image
        key = id(image)
        with self._cache_lock:
            hit = self._cache.get(key)
            if hit is not None and hit[0] is image:
                self._cache.move_to_end(key)
                return hit[1]
        grey = to_grey_float32(image, name)
        with _torch_threads(self.options.threads):
            prepared = PreparedImage(grey, self.backend.prepare(grey, self.options.levels), self.kind)
        if self.refine_radius:  # the refinement's patch norms too: per-image work, done where prepare runs
            prepared.ncc = NccImage(grey, self.options.patch_radius, precompute=True)
        with self._cache_lock:
            self._cache[key] = (image, prepared)
            while len(self._cache) > self.options.cache_size:
                self._cache.popitem(last=False)
        return prepared

    # --- detection ------------------------------------------------------------------------------
    def detect(self, image, mask=None) -> np.ndarray:
        """Up to num_features keypoints (N, 2) float64 (u, v), spread over the image; (0, 2) on a blank image.
        mask: optional (H, W) bool, True where keypoints are allowed."""
        with _torch_threads(self.options.threads):
            return self._detect(image, mask)

    def _detect(self, image, mask):
        prep = self.prepare(image)
        texture = shi_tomasi_score(prep.grey)
        score, stride = self.backend.detection_score(prep.features, texture)
        textured = texture[::stride, ::stride][: score.shape[0], : score.shape[1]] > self.options.min_texture
        score = np.where(textured, score, 0.0).astype(np.float32)
        floor = self.fill_texture
        fill = None if np.isinf(floor) else np.where(texture > floor, texture, 0.0).astype(np.float32)
        return select_keypoints(score, prep.grey.shape, self.detector_options, mask=mask, stride=stride, fill=fill)

    # --- tracking -------------------------------------------------------------------------------
    def track(self, ref_image, cur_image, ref_kps, predicted=None) -> TrackResult:
        """Track ref_kps (N, 2) px from ref_image into cur_image; predicted: optional (N, 2) search centres.

        A wrong dtype or shape is a ConfigError. A row whose keypoint or search centre is NaN, inf or
        beyond +-MAX_COORDINATE px is not tracked and comes back with valid False, kps NaN, flags
        CovFlag.INPUT (the other rows are unaffected)."""
        with _torch_threads(self.options.threads), fastcorr.kernel_threads(self.options.kernel_threads):
            return self._track(ref_image, cur_image, ref_kps, predicted)

    def _track(self, ref_image, cur_image, ref_kps, predicted):
        keep_freed_memory()  # once per process: big temporaries stop page-faulting (frontend/memory.py)
        opt = self.options
        clock = [time.perf_counter()]
        timings = self.last_timings = {}

        def lap(stage):
            now = time.perf_counter()
            timings[stage] = timings.get(stage, 0.0) + now - clock[0]
            clock[0] = now

        ref = self.prepare(ref_image, "ref_image")
        cur = self.prepare(cur_image, "cur_image")
        lap("prepare")
        kps = check_points("ref_kps", ref_kps, finite=False)
        centres = kps.copy() if predicted is None else check_points("predicted", predicted, len(kps), finite=False)
        size = 2 * opt.search_radius + 1
        if len(kps) == 0:
            return TrackResult.empty(size)
        bad_input = ~((np.abs(kps) <= MAX_COORDINATE) & (np.abs(centres) <= MAX_COORDINATE)).all(axis=1)  # NaN too
        if bad_input.any():  # tracked from a harmless stand-in position, then marked (see _mark_bad_input)
            kps = np.where(bad_input[:, None], 0.0, kps)
            centres = np.where(bad_input[:, None], 0.0, centres)
        levels = min(self.backend.num_levels(ref.features), self.backend.num_levels(cur.features))
        with_ambiguity = opt.coarse_ambiguity > 0 and self.covariance.kind in ("anisotropic", "isotropic")
        ambiguity = torch.zeros(len(kps), 2, 2, dtype=torch.float64) if with_ambiguity else None
        for level in range(levels - 1, 0, -1):
            inner = level < levels - 1 and opt.inner_coarse_radius is not None
            R = opt.inner_coarse_radius if inner else opt.coarse_radius
            centres = self._refine_centres(ref, cur, level, kps, centres, R, ambiguity)
        lap("coarse")
        resp, valid = self.backend.responses(ref.features, cur.features, 0, kps, centres, opt.search_radius)
        lap("correlation")
        origin = np.rint(centres).astype(np.int64)
        if self.refine_radius:
            peaks = locate_peaks(resp, valid)
            lap("covariance")
            mu = self._refine_subpixel(ref, cur, kps, origin, peaks.mu.double().numpy())
            peaks = replace(peaks, mu=torch.from_numpy(mu).to(peaks.mu.dtype))
            lap("refine")
            cov = self.covariance.covariance_at(peaks)
        else:
            cov = self.covariance.from_response(resp, valid)
        lap("covariance")
        Sigma = cov.Sigma if ambiguity is None else self._with_ambiguity(cov.Sigma, ambiguity)
        matched = origin + cov.mu.double().numpy() - opt.search_radius
        score = cov.peak.numpy().astype(np.float32)
        flags = cov.flags.numpy().astype(np.int32)
        H, W = cur.grey.shape
        ok = ((flags & int(CovFlag.UNINFORMATIVE | CovFlag.BORDER_PEAK)) == 0) & (score >= self.min_score)
        ok &= (matched[:, 0] >= 0) & (matched[:, 0] <= W - 1) & (matched[:, 1] >= 0) & (matched[:, 1] <= H - 1)
        ok &= _patch_std(ref.grey, kps, opt.patch_radius) > _MIN_PATCH_STD
        lap("finish")
        fb_error = np.full(len(kps), np.inf)  # the reverse check only where the other gates pass
        checked = np.flatnonzero(ok)
        if len(checked):
            fb_error[checked] = self._forward_backward(ref, cur, kps[checked], matched[checked], centres[checked])
        lap("fb")
        if opt.fb_threshold > 0:
            ok &= fb_error <= opt.fb_threshold
        ratio = DEFAULT_PEAK_RATIO[self.kind] if opt.min_peak_ratio is None else opt.min_peak_ratio
        if ratio > 1:  # only on the tracks still valid
            sel = np.flatnonzero(ok)
            ok[sel] = ~ambiguous(resp, valid, self.tau * math.log(ratio), rows=sel)
        score = np.nan_to_num(score, nan=-1.0, posinf=-1.0, neginf=-1.0)
        response, inside = resp.numpy(), valid.numpy()  # resp is this call's own tensor
        cut = np.flatnonzero(~inside.all(axis=(1, 2)))  # maps with cells outside valid (few): those set to 0
        response[cut] = np.where(inside[cut], response[cut], 0.0)
        result = TrackResult(matched, ok, Sigma.double().numpy(), response, score, origin, flags, fb_error)
        if bad_input.any():
            _mark_bad_input(result, bad_input, self.options.eig_max)
        lap("finish")
        return result

    def _refine_subpixel(self, ref, cur, kps, origin, mu):
        """Final-map peaks mu (N, 2) (map cells, maps centred on `origin` (N, 2) px) refined by a
        full-resolution NCC search of half-size refine_radius around each; returns the new mu in map
        cells (the old one where the NCC peak lies on that window's border or is not finite)."""
        R, r = self.options.search_radius, self.refine_radius
        matched = origin + mu - R
        resp, valid = ncc_maps(self._ncc_image(ref), self._ncc_image(cur), kps, matched, r)
        fine, peak, border = subpixel_peak(resp, valid)
        refined = np.rint(matched) + fine.double().numpy() - r
        use = (border.numpy() == 0) & np.isfinite(peak.numpy()) & np.isfinite(refined).all(1)
        return np.where(use[:, None], refined - origin + R, mu)

    def _ncc_image(self, prep: PreparedImage) -> NccImage:
        """The full-resolution NCC image of a prepared image (made once, kept with it: by `prepare`
        where the refinement is on, here for a handle made without it)."""
        if prep.ncc is None:
            prep.ncc = NccImage(prep.grey, self.options.patch_radius)
        return prep.ncc

    def _with_ambiguity(self, Sigma: torch.Tensor, ambiguity: torch.Tensor) -> torch.Tensor:
        """The final covariances (N, 2, 2) px^2 plus coarse_ambiguity times the coarse levels' ambiguity
        covariance (isotropic: as trace / 2 * I), eigenvalues clamped to [eig_min, eig_max]."""
        extra = self.options.coarse_ambiguity * ambiguity
        if self.covariance.kind == "isotropic":
            extra = 0.5 * extra.diagonal(dim1=-2, dim2=-1).sum(-1)[:, None, None] * torch.eye(2, dtype=extra.dtype)
        return clamp_eigenvalues(Sigma.double() + extra, self.options.eig_min, self.options.eig_max)[0]

    def _refine_centres(self, ref, cur, level, kps, centres, R, ambiguity=None):
        """One coarse level: search +-R cells around centres/2^l; return the new full-resolution centres
        (the old ones where the peak does not beat the centre's response by coarse_margin). With
        `ambiguity` (N, 2, 2) px^2, adds this level's `ambiguity_covariance` about the peak it moved to,
        where it moved the centre.

        Only the displacement matters here, so a keypoint too close to the border for a patch at this
        level is represented by the nearest point that is far enough inside (same displacement)."""
        s = 2.0 ** level
        q = kps / s
        h, w = ref.grey.shape[0] / s, ref.grey.shape[1] / s
        m = self.options.patch_radius + 1
        q_in = np.clip(q, m, np.maximum([w - 1 - m, h - 1 - m], m))
        start = centres / s + (q_in - q)
        resp, valid = self.backend.responses(ref.features, cur.features, level, q_in, start, R)
        mu, peak, _ = subpixel_peak(resp, valid)  # over the valid cells; peak -inf where there are none
        found = (np.rint(start) + mu.double().numpy() - R - (q_in - q)) * s
        at_centre = torch.where(valid[:, R, R], resp[:, R, R], torch.full_like(peak, -torch.inf))
        better = (peak - at_centre > self.options.coarse_margin).numpy()  # False where peak is -inf
        usable = better & np.isfinite(peak.numpy()) & np.isfinite(found).all(1)
        if ambiguity is not None and usable.any():
            moved = np.flatnonzero(usable)
            ambiguity[moved] += ambiguity_covariance(resp[moved], valid[moved], mu[moved], tau=self.tau, cell_px=s)
        return np.where(usable[:, None], found, centres)

    def _forward_backward(self, ref, cur, kps, matched, centres):
        """Distance (N,) px between each keypoint and the reverse match of its forward match.

        The reverse search is a window of (2*fb_radius+1)^2 cells centred where the coarse-to-fine
        displacement points back to (matched - (centres - kps)), so it is a mutual-best check: a
        wrong forward match moves that window off the keypoint. (A window centred on the keypoint
        would pass almost any forward peak: NCC and descriptor correlation are symmetric.)"""
        R = self.options.search_radius if self.options.fb_radius is None else self.options.fb_radius
        if self.options.fb_threshold <= 0:
            return np.full(len(kps), np.inf)
        start = matched - (centres - kps)
        resp, valid = self.backend.responses(cur.features, ref.features, 0, matched, start, R)
        mu, peak, _ = subpixel_peak(resp, valid)  # over the valid cells; peak -inf where there are none
        back = np.rint(start) + mu.double().numpy() - R
        err = np.linalg.norm(back - kps, axis=1)
        return np.where(np.isfinite(err) & np.isfinite(peak.numpy()), err, np.inf)

#: |coordinate| (px) beyond which a keypoint or search centre counts as bad input (no image is that
#: large, and rounding it to a pixel index would overflow)
MAX_COORDINATE = 1e6


def _mark_bad_input(result: TrackResult, bad: np.ndarray, eig_max: float) -> None:
    """Rows whose ref_kps or predicted entry was not finite (or beyond MAX_COORDINATE): not tracked.
    valid False, kps NaN, cov eig_max * I, response 0, score -1, origin 0, fb_error inf, CovFlag.INPUT."""
    result.valid[bad] = False
    result.kps[bad] = np.nan
    result.cov[bad] = eig_max * np.eye(2)
    result.response[bad] = 0.0
    result.score[bad] = -1.0
    result.origin[bad] = 0
    result.fb_error[bad] = np.inf
    result.flags[bad] = int(CovFlag.INPUT)


@contextmanager
def _torch_threads(n: int):
    """torch's intra-op thread count set to n inside the block, restored after (about 10 us). The
    count is the calling thread's own (OpenMP's per-thread setting; a new thread starts from the
    last count set anywhere), so blocks on several threads at once do not disturb each other (the
    VO runner prepares frames on background threads while the main one tracks)."""
    before = torch.get_num_threads()
    if before != n:
        torch.set_num_threads(n)
    try:
        yield
    finally:
        if before != n:
            torch.set_num_threads(before)


#: grey-level std (image in [0, 1]) below which a reference patch counts as blank (untrackable)
_MIN_PATCH_STD = 2e-3


def _patch_std(grey, pts, radius) -> np.ndarray:
    """Std (N,) of the (2r+1)^2 grey patch at the rounded points (clamped at the border)."""
    H, W = grey.shape
    k = np.arange(-radius, radius + 1)
    c = np.rint(pts).astype(np.int64)
    rows = np.clip(c[:, 1:2] + k, 0, H - 1)[:, :, None]
    cols = np.clip(c[:, 0:1] + k, 0, W - 1)[:, None, :]
    return grey[rows, cols].reshape(len(pts), -1).std(axis=1)


