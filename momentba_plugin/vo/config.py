"""VO settings: dataclasses with defaults for every threshold, loaded from YAML.

A YAML file has one mapping per section (``frontend``, ``initializer``, ``tracking``, ``mapping``,
``relocalisation``, ``output``); any key it leaves out keeps its default. An unknown section or
key, or a value of the wrong type, is a ConfigError naming the key and the file.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path

from momentba_plugin.errors import ConfigError

FRONTENDS = ("learned", "ncc", "orb")
COVARIANCES = ("anisotropic", "isotropic", "constant", "structure")
CALIBRATION_KEYS = ("magnitude_exponent", "anisotropy_exponent", "reference_px2")
#: per similarity-tracker kind; the identity (1, 1, 1 px²) for both: the VO weighs with the moments as
#: the tracker gives them. learned had size^0.30 with reference 0.44 px² (fitted with `python
#: eval/vo_diagnostics.py synthetic:hospital:60:0 synthetic:room:60:0 synthetic:corridor:60:0 --frontend
#: learned --features 300 --fit` at weights 9a8d2da, before the learned sub-pixel refinement); with
#: the refinement that compression cost accuracy: without it learned anisotropic mean r_rel fell
#: 0.0251 -> 0.0212 on the choice scenes (seeds 0, 1), 0.0273 -> 0.0231 on the held-out suite, and
#: on the shared clips KITTI 0.0435 -> 0.0427, TartanAir 0.0886 -> 0.0736 deg/frame
#: (docs/experiments.md "The VO-side calibration"). ncc: off since its fit (0.30, 0.30, 0.56 px²)
#: raised TartanAir ncc anisotropic r_rel from 0.198 to 0.219 and the suite's from 0.0234 to 0.0285
CALIBRATION = {
    "learned": {"magnitude_exponent": 1.0, "anisotropy_exponent": 1.0, "reference_px2": 1.0},
    "ncc": {"magnitude_exponent": 1.0, "anisotropy_exponent": 1.0, "reference_px2": 1.0},
}


@dataclass
class FrontendConfig:
    """The similarity tracker. ``options`` go to the tracker's constructor unchanged."""

    kind: str = "ncc"
    covariance: str = "anisotropic"
    num_features: int = 1000
    #: new features closer than this (px) to a live track are not added at a keyframe
    min_distance_px: float = 10.0
    options: dict = field(default_factory=dict)
    #: moment-covariance calibration for the anisotropic and isotropic modes
    #: (`measurements.calibrated_covariance`): keys magnitude_exponent, anisotropy_exponent,
    #: reference_px2; keys left out take the kind's default (CALIBRATION: 1 for every kind); all three 1: off
    calibration: dict = field(default_factory=dict)
    #: frames the runner reads and prepares (grey, pyramid, network: `VisualOdometry.prepare`) ahead
    #: of the frame being processed, each on a background thread of its own (vo/frame_source.py);
    #: 0: each frame in line; None: `frames_ahead`'s choice. The output is the same for every
    #: value; only the time per frame changes
    prepare_ahead: int | None = None

    def frames_ahead(self) -> int:
        """`prepare_ahead`, or where it is None the measured choice (docs/vo.md "Speed"): the learned
        network two frames ahead (two threads: two frames' networks use the time the main thread
        leaves a core idle); the ncc pyramid in line, as a third busy thread beside the tracker and
        the pipelined BA's worker costs more than its 3 ms."""
        if self.prepare_ahead is not None:
            return self.prepare_ahead
        return 2 if self.kind == "learned" else 0

    def calibration_parameters(self) -> tuple | None:
        """(magnitude_exponent, anisotropy_exponent, reference_px2) applied to this front-end's
        covariances, or None where they are used as the tracker gives them (constant, structure, orb,
        and the identity (1, 1, 1), ncc's default)."""
        if self.covariance not in ("anisotropic", "isotropic") or self.kind not in CALIBRATION:
            return None
        values = {**CALIBRATION[self.kind], **self.calibration}
        params = tuple(float(values[k]) for k in CALIBRATION_KEYS)
        return None if params == (1.0, 1.0, 1.0) else params


@dataclass
class InitializerConfig:
    """Two-view initialisation as ORB-SLAM's: H and F scored in parallel, chosen by R_H."""

    min_matches: int = 60
    ransac_iterations: int = 200
    ransac_seed: int = 0
    #: R_H = S_H / (S_H + S_F) above this chooses the homography
    homography_ratio: float = 0.45
    #: chi^2 thresholds: 2 dof (homography transfer, reprojection) and 1 dof (epipolar distance)
    chi2_2dof: float = 5.991
    chi2_1dof: float = 3.841
    min_parallax_deg: float = 1.0
    #: the parallax tested is that of the k-th most parallax-rich point (ORB-SLAM uses k = 50)
    parallax_rank: int = 50
    min_triangulated: int = 50
    #: ORB-SLAM's 0.9 refused good reconstructions on TartanAir hospital for 40+ frames
    min_good_fraction: float = 0.75
    #: px² added (times I) to the match covariances in the two-view checks (0: the tracker's own)
    min_variance_px2: float = 1.0
    #: px² added (times I) to the match covariances in the initial two-view BA: a tracker's
    #: approximate covariances tipped that low-parallax BA into the rotation/translation ambiguity
    #: (odometry._build_map); 0 for covariances known to be exact (the simulation's oracle)
    ba_min_variance_px2: float = 1.0
    #: the initial two-view BA weighs each match by the size of its covariance only (tr/2 * I, then
    #: the floor above); the checks before it, pose-only and local BA use the full ellipses. At ~1 deg
    #: of parallax the ellipses' directions pushed that one BA into the rotation/translation
    #: ambiguity: TartanAir P000 anisotropic r_rel learned 0.128 -> 0.094, ncc 0.198 -> 0.162
    #: deg/frame with it; synthetic suite ncc 0.0234 either way, learned 0.0258 -> 0.0275.
    #: False for covariances known to be exact (the simulation's oracle)
    ba_isotropic: bool = True
    #: the reference frame is replaced when this many frames passed without success ...
    max_frames: int = 40
    #: ... or when fewer than this fraction of its features (or than min_matches) are still tracked
    min_track_fraction: float = 0.1


@dataclass
class TrackingConfig:
    """Frame-to-frame tracking and pose-only optimisation."""

    #: what the tracker matches each frame against: "previous" (the last frame: the motion and
    #: appearance change of one frame; positions may drift along a track) or "keyframe" (the newest
    #: keyframe, or the initialisation's reference frame: no drift, but on TartanAir hospital the
    #: growing motion lost the map; 78 vs 184 of 189 frames tracked with ncc)
    match_against: str = "previous"
    min_inliers: int = 25
    huber: float = 5.991
    pose_rounds: int = 4
    pose_iterations: int = 10
    #: tracks closer than this to the image border (px) are dropped
    border_px: float = 4.0
    #: a mapped track whose chi^2 after pose optimisation exceeds this ends (gross error); milder
    #: outliers are only left out of that frame's pose
    drop_chi2: float = 25.0


@dataclass
class MappingConfig:
    """Keyframes, new points, local BA, culling and the memory bound."""

    window: int = 10
    ba_iterations: int = 15
    huber: float = 5.991
    min_fixed_keyframes: int = 2
    #: the keyframe decision (local_mapping.need_keyframe, docs/vo.md "Keyframes"): no keyframe
    #: before this many frames since the last one (frames) ...
    keyframe_min_frames: int = 1
    #: ... and one at the latest after this many (frames; urgent: inserted even while busy)
    keyframe_max_frames: int = 10
    #: a keyframe when the live tracks with a map point fall below this fraction of the reference
    #: keyframe's count (ORB-SLAM's thRefRatio, 0.9 monocular)
    keyframe_tracked_ratio: float = 0.9
    #: fewer live tracks than this (tracks): urgent
    keyframe_min_tracks: int = 150
    #: camera displacement since the last keyframe over the median scene depth
    keyframe_baseline_ratio: float = 0.08
    #: the count the ratio compares with: "last" (the live tracks with a map point right after the
    #: last keyframe) or "covisible" (ORB-SLAM: the map points, observed by at least
    #: keyframe_reference_observations keyframes, of the keyframe that observes the most of the
    #: live tracks' points; ties go to the newest)
    keyframe_reference: str = "last"
    #: observing keyframes a "covisible" reference's point needs to count (ORB-SLAM 3; at most the
    #: number of keyframes in the map)
    keyframe_reference_observations: int = 3
    #: tracking is weak, so a keyframe is urgent, when the live tracks with a map point fall below
    #: this fraction of the reference's count (ORB-SLAM 0.25); 0: never
    keyframe_weak_ratio: float = 0.0
    #: local mapping counts as busy for this many frames after each keyframe (frames; a fixed count,
    #: so the output does not depend on timing): only urgent keyframes (max frames, too few tracks,
    #: weak tracking) are inserted then; 0: never busy
    keyframe_busy_frames: int = 0
    #: ORB-SLAM's KeyFrameCulling after each local BA: a keyframe (not the newest, not the oldest in
    #: the map) whose map points are at least this fraction seen by keyframe_cull_observers other
    #: keyframes leaves the map (its pose is written as it is); 0: off (ORB-SLAM 0.9)
    keyframe_cull_redundancy: float = 0.0
    #: other keyframes (still in the map) that must see a point for it to count as redundant
    keyframe_cull_observers: int = 3
    new_point_min_parallax_deg: float = 1.0
    #: px² added (times I) to the covariances in the new-point reprojection checks (0: none)
    new_point_min_variance_px2: float = 1.0
    cull_found_ratio: float = 0.25
    #: keyframes kept with their observations; older ones keep only their pose (in the outputs)
    max_keyframes: int = 30
    #: solve each keyframe's local BA in a worker while the next frame runs its tracker step; the
    #: result is applied at a fixed point of that frame (after the tracker, before pose-only), so
    #: the output does not depend on the worker's timing; the keyframe frame's pose is written one
    #: frame later (odometry.py). TartanAir P000 ncc 15-16 -> 22.5-23.9 fps on a quiet machine, accuracy within the
    #: run-to-run spread (docs/vo.md "Speed"). False: the BA runs inside the keyframe step
    pipelined_ba: bool = False
    #: where a pipelined BA runs: "process" (a child process, no GIL shared with the tracker) or
    #: "thread" (vo/mapping_worker.py)
    ba_worker: str = "process"


@dataclass
class RelocalisationConfig:
    """After a loss (fewer than tracking.min_inliers pose inliers) the map is kept and each new
    frame is matched against the newest keyframes (vo/relocalisation.py): tracker from the
    keyframe's keypoints, PnP + RANSAC on their map points, pose-only on the matches. The
    initialisation of a new map runs beside it (vo/odometry.py) and may replace the map only after
    ``max_lost_frames`` frames failed to relocalise."""

    #: frames that failed to relocalise before a new map may replace the lost one (placed from the
    #: last good poses at their median speed; the frames waited are back-filled while the new
    #: map's reference keeps its tracks); 0: a new map at once, without relocalisation
    max_lost_frames: int = 10
    #: newest keyframes (still in the map) tried per frame, newest first
    keyframes: int = 3
    #: PnP inliers and then pose-only inliers (chi^2 2 dof <= tracking.huber) that accept a
    #: relocalised pose (tracking itself needs tracking.min_inliers)
    min_inliers: int = 30
    #: px² added (times I) to the match covariances in the relocalisation's pose-only step
    min_variance_px2: float = 4.0
    #: PnP + RANSAC (AP3P on minimal sets of 4, vo/relocalisation.py): reprojection threshold
    #: (undistorted px), most iterations, confidence (stops earlier), and the seed of the draws
    ransac_threshold_px: float = 4.0
    ransac_iterations: int = 200
    ransac_confidence: float = 0.99
    ransac_seed: int = 0
    #: a third hypothesis of search centres from ORB features matched over the whole frame (for
    #: motions beyond the tracker's reach), with this many ORB features per image
    descriptor_matching: bool = True
    orb_features: int = 2000


@dataclass
class OutputConfig:
    """Run outputs: run.json is rewritten every ``json_every`` frames and at the end."""

    json_every: int = 100


@dataclass
class VOConfig:
    frontend: FrontendConfig = field(default_factory=FrontendConfig)
    initializer: InitializerConfig = field(default_factory=InitializerConfig)
    tracking: TrackingConfig = field(default_factory=TrackingConfig)
    mapping: MappingConfig = field(default_factory=MappingConfig)
    relocalisation: RelocalisationConfig = field(default_factory=RelocalisationConfig)
    output: OutputConfig = field(default_factory=OutputConfig)

    def __post_init__(self):
        validate(self, "VOConfig")

    def to_dict(self) -> dict:
        return asdict(self)

    def with_frontend(self, kind=None, covariance=None) -> "VOConfig":
        """A copy with the front-end kind and/or covariance mode replaced (None keeps the value)."""
        fe = replace(self.frontend, kind=kind or self.frontend.kind,
                     covariance=covariance or self.frontend.covariance)
        return replace(self, frontend=fe)


def validate(cfg: VOConfig, source: str) -> None:
    """ConfigError naming `source` and the field for values outside their domain."""
    fe, m = cfg.frontend, cfg.mapping
    if fe.kind not in FRONTENDS:
        raise ConfigError(f"{source}: frontend.kind must be one of {', '.join(FRONTENDS)}, got {fe.kind!r}")
    if fe.covariance not in COVARIANCES:
        raise ConfigError(f"{source}: frontend.covariance must be one of {', '.join(COVARIANCES)}, "
                          f"got {fe.covariance!r}")
    unknown = sorted(set(fe.calibration) - set(CALIBRATION_KEYS))
    if unknown:
        raise ConfigError(f"{source}: unknown key(s) frontend.calibration.{', '.join(unknown)}; known: "
                          f"{', '.join(CALIBRATION_KEYS)}")
    for key, value in fe.calibration.items():
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not value >= 0 or \
                (key == "reference_px2" and not value > 0):
            raise ConfigError(f"{source}: frontend.calibration.{key} must be a number "
                              f"{'> 0' if key == 'reference_px2' else '>= 0'}, got {value!r}")
    if cfg.tracking.match_against not in ("keyframe", "previous"):
        raise ConfigError(f"{source}: tracking.match_against must be 'keyframe' or 'previous', "
                          f"got {cfg.tracking.match_against!r}")
    if m.keyframe_reference not in ("last", "covisible"):
        raise ConfigError(f"{source}: mapping.keyframe_reference must be 'last' or 'covisible', "
                          f"got {m.keyframe_reference!r}")
    fractions = {"mapping.keyframe_tracked_ratio": m.keyframe_tracked_ratio,
                 "mapping.keyframe_weak_ratio": m.keyframe_weak_ratio,
                 "mapping.keyframe_cull_redundancy": m.keyframe_cull_redundancy}
    for name, value in fractions.items():
        if not 0 <= value <= 1:
            raise ConfigError(f"{source}: {name} must be in [0, 1], got {value}")
    counts = {"frontend.prepare_ahead": 0 if fe.prepare_ahead is None else fe.prepare_ahead,
              "mapping.keyframe_min_frames": m.keyframe_min_frames,
              "mapping.keyframe_min_tracks": m.keyframe_min_tracks, "mapping.keyframe_busy_frames": m.keyframe_busy_frames}
    for name, value in counts.items():
        if value < 0:
            raise ConfigError(f"{source}: {name} must be >= 0, got {value}")
    if m.keyframe_max_frames < max(m.keyframe_min_frames, 1):
        raise ConfigError(f"{source}: mapping.keyframe_max_frames ({m.keyframe_max_frames}) must be >= 1 and >= "
                          f"mapping.keyframe_min_frames ({m.keyframe_min_frames})")
    if m.ba_worker not in ("process", "thread"):
        raise ConfigError(f"{source}: mapping.ba_worker must be 'process' or 'thread', got {m.ba_worker!r}")
    positive = {"frontend.num_features": fe.num_features, "mapping.window": m.window,
                "mapping.max_keyframes": m.max_keyframes,
                "mapping.keyframe_reference_observations": m.keyframe_reference_observations,
                "mapping.keyframe_cull_observers": m.keyframe_cull_observers, "tracking.min_inliers": cfg.tracking.min_inliers,
                "initializer.ransac_iterations": cfg.initializer.ransac_iterations,
                "output.json_every": cfg.output.json_every,
                "relocalisation.keyframes": cfg.relocalisation.keyframes,
                "relocalisation.min_inliers": cfg.relocalisation.min_inliers,
                "relocalisation.ransac_iterations": cfg.relocalisation.ransac_iterations,
                "relocalisation.orb_features": cfg.relocalisation.orb_features}
    for name, value in positive.items():
        if value < 1:
            raise ConfigError(f"{source}: {name} must be >= 1, got {value}")
    rl = cfg.relocalisation
    if rl.max_lost_frames < 0:
        raise ConfigError(f"{source}: relocalisation.max_lost_frames must be >= 0, got {rl.max_lost_frames}")
    if not rl.min_variance_px2 >= 0:
        raise ConfigError(f"{source}: relocalisation.min_variance_px2 must be >= 0, got {rl.min_variance_px2}")
    if not rl.ransac_threshold_px > 0:
        raise ConfigError(f"{source}: relocalisation.ransac_threshold_px must be > 0, got {rl.ransac_threshold_px}")
    if not 0 < rl.ransac_confidence < 1:
        raise ConfigError(f"{source}: relocalisation.ransac_confidence must be in (0, 1), got {rl.ransac_confidence}")
    if m.max_keyframes < m.window + 2:
        raise ConfigError(f"{source}: mapping.max_keyframes ({m.max_keyframes}) must be at least "
                          f"mapping.window + 2 ({m.window + 2})")
    if m.min_fixed_keyframes < 1:
        raise ConfigError(f"{source}: mapping.min_fixed_keyframes must be >= 1 (monocular gauge), "
                          f"got {m.min_fixed_keyframes}")


def _coerce(value, default, key: str, source: str):
    """`value` converted to the type of `default`; ConfigError naming `key` in `source` otherwise."""
    if isinstance(default, bool):
        if isinstance(value, bool):
            return value
    elif isinstance(default, int):
        if isinstance(value, int) and not isinstance(value, bool):
            return value
    elif isinstance(default, float):
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
    elif isinstance(default, str):
        if isinstance(value, str):
            return value
    elif isinstance(default, dict):
        if isinstance(value, dict):
            return dict(value)
    elif default is None:  # an optional count (frontend.prepare_ahead): null or an integer
        if value is None or (isinstance(value, int) and not isinstance(value, bool)):
            return value
        raise ConfigError(f"{source}: key '{key}' expects an integer or null, got {value!r}")
    raise ConfigError(f"{source}: key '{key}' expects a {type(default).__name__}, got {value!r}")


def config_from_dict(data: dict, source: str = "<dict>") -> VOConfig:
    """VOConfig from nested mappings {section: {key: value}}; unknown keys raise ConfigError."""
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(f"{source}: expected a mapping of sections, got {type(data).__name__}")
    base = VOConfig()
    sections = {f.name: getattr(base, f.name) for f in fields(VOConfig)}
    built = {}
    for name, values in data.items():
        if name not in sections:
            raise ConfigError(f"{source}: unknown section '{name}'; known: {', '.join(sections)}")
        if not isinstance(values, dict):
            raise ConfigError(f"{source}: section '{name}' must be a mapping, got {values!r}")
        defaults = sections[name]
        known = {f.name for f in fields(defaults)}
        updates = {}
        for key, value in values.items():
            if key not in known:
                raise ConfigError(f"{source}: unknown key '{name}.{key}'; known keys of '{name}': "
                                  f"{', '.join(sorted(known))}")
            updates[key] = _coerce(value, getattr(defaults, key), f"{name}.{key}", source)
        built[name] = replace(defaults, **updates)
    try:
        return replace(base, **built)  # VOConfig validates itself on construction ...
    except ConfigError as exc:  # ... as "VOConfig": say which file (or dict) the values came from
        raise ConfigError(str(exc).replace("VOConfig: ", f"{source}: ", 1)) from None


def load_config(path) -> VOConfig:
    """VOConfig from a YAML file (see the module docstring)."""
    from momentba_plugin.yamlfile import read_yaml

    return config_from_dict(read_yaml(path, "config file"), str(Path(path)))
