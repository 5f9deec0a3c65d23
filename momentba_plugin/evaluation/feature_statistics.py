"""Covariance statistics per feature type, as the paper reports them, from the VO's own tracker.

For consecutive frame pairs of a sequence, the keypoints the VO's detector finds in frame i are
tracked into frame i+1 by the VO's tracker with the VO's settings (`tracker_samples.make_vo_tracker`
on a VOConfig: learned by default, ncc selectable; zero-motion search centres, the coarse-to-fine
search finds the motion). For every valid track (the tracker's own gates) it records

- ``trace``: tr Σ (px²) of the tracker's anisotropic moment covariance (the paper's Σ_i),
- ``trace_ba``: tr Σ (px²) after the VO's covariance calibration (`vo.measurements.calibrated_covariance`,
  what the BA weighs with; equal to ``trace`` where the calibration is off, e.g. ncc),
- ``anisotropy``: λmax / λmin of Σ (the calibration keeps it for both kinds' defaults),
- ``entropy``: H(P) (nats) of the windowed response softmax P the moments are taken over,
- ``error``: match error (px, tracker match - true position from depth + poses; NaN where unknown),

grouped by the texture class under the keypoint (synthetic labels: corner, edge, repetitive, flat;
a keypoint whose 9x9 patch mixes classes is left out and counted; sequences without labels: "all").

The paper's values: the only one this project knows is the range of the anisotropy-ratio medians,
1.6-3.6 (issue 16's text); the other cells say "n/a" rather than invent numbers.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from momentba_plugin.evaluation.tracker_samples import CLASS_NAMES, MIXED, make_vo_tracker, pair_samples

STATISTICS = ("trace", "trace_ba", "anisotropy", "entropy")
#: the paper's medians per statistic (a range over the feature types), None where unknown here
PAPER_MEDIANS = {"trace": None, "trace_ba": None, "anisotropy": (1.6, 3.6), "entropy": None}
#: column titles (units) of the Markdown table
TITLES = {"trace": "median tr Σ (px²)", "trace_ba": "median tr Σ, BA weights (px²)",
          "anisotropy": "median λmax/λmin", "entropy": "median H(P) (nats)"}


@dataclass
class FeatureSamples:
    """Per valid track (M of them): label (M,) int8 texture class (-1 no labels, MIXED), sigma and
    sigma_ba (M, 2, 2) px² (tracker's moments / as the BA weighs them), error (M, 2) px (NaN where
    no truth), and the STATISTICS as (M,) arrays in ``stats``; ``settings``: the tracker's."""

    label: np.ndarray
    sigma: np.ndarray
    sigma_ba: np.ndarray
    error: np.ndarray
    stats: dict
    settings: dict

    def __len__(self) -> int:
        return len(self.label)


def stats_config(config=None, frontend: str | None = None):
    """The VOConfig whose tracker the statistics use: `config` (default VOConfig()) with the front-end
    kind replaced by `frontend` (None: learned without a config, else the config's) and the anisotropic
    covariance (the statistics are of the moment covariance). ConfigError for a non-similarity kind."""
    from momentba_plugin.errors import ConfigError
    from momentba_plugin.vo.config import VOConfig

    kind = frontend or (config.frontend.kind if config is not None else "learned")
    if kind not in ("learned", "ncc"):
        raise ConfigError(f"--frontend: covariance statistics need a similarity tracker (learned or ncc), got {kind!r}")
    return (config or VOConfig()).with_frontend(kind, "anisotropic")


def collect_feature_samples(sequence, config, *, pairs: int = 3, start: int = 0, progress: bool = False) -> FeatureSamples:
    """`FeatureSamples` of the frame pairs (start, start+1), ... (`pairs` of them) of `sequence` with
    the tracker of VOConfig `config` (see `stats_config`)."""
    import torch
    from tqdm import tqdm

    from momentba_plugin.covariance import covariance_statistics
    from momentba_plugin.covariance.calibration import Samples, match_errors, sample_peaks
    from momentba_plugin.errors import ConfigError, DatasetError
    from momentba_plugin.vo.measurements import calibrated_covariance

    if int(pairs) < 1 or int(start) < 0:
        raise ConfigError(f"frame pairs: expected pairs >= 1 and start >= 0, got pairs {pairs}, start {start}")
    stop = min(len(sequence) - 1, int(start) + int(pairs))
    if stop <= start:
        raise DatasetError(f"sequence '{sequence.name}': no frame pair from frame {start} ({len(sequence)} frames)")
    tracker, calibration = make_vo_tracker(config)
    parts = []
    for i in tqdm(range(start, stop), desc=f"tracking {sequence.name}", disable=not progress, leave=False):
        s, _, _ = pair_samples(sequence, tracker, i, i + 1)
        parts.append(s.select(s.meta["tracker_valid"]))
    s = Samples.concat(parts)
    if len(s) == 0:
        raise DatasetError(f"sequence '{sequence.name}': no valid track in {stop - start} frame pairs")
    peaks = sample_peaks(s)
    with torch.inference_mode():
        res = tracker.covariance.covariance_at(peaks, return_entropy=True)
        st = covariance_statistics(res.Sigma)
    sigma = res.Sigma.double().numpy()
    sigma_ba = sigma if calibration is None else calibrated_covariance(sigma, *calibration)
    stats = {"trace": st["trace"].double().numpy(), "trace_ba": np.trace(sigma_ba, axis1=1, axis2=2),
             "anisotropy": st["anisotropy"].double().numpy(), "entropy": res.entropy.double().numpy()}
    settings = {"frontend": tracker.kind, "num_features": config.frontend.num_features, "tau": tracker.tau,
                **{k: getattr(tracker.options, k) for k in ("sigma_w", "eig_min", "eig_max", "search_radius")},
                "calibration": None if calibration is None else list(calibration), "pairs": stop - start}
    return FeatureSamples(np.asarray(s.meta["label"], np.int8), sigma, sigma_ba, match_errors(s, peaks), stats, settings)


def concat(parts) -> FeatureSamples:
    parts = list(parts)
    return FeatureSamples(np.concatenate([p.label for p in parts]), np.concatenate([p.sigma for p in parts]),
                          np.concatenate([p.sigma_ba for p in parts]), np.concatenate([p.error for p in parts]),
                          {k: np.concatenate([p.stats[k] for p in parts]) for k in STATISTICS}, parts[0].settings)


def quartiles(values) -> dict:
    """{median, q1, q3} of a 1-D array (None each when empty)."""
    v = np.asarray(values, dtype=np.float64)
    if v.size == 0:
        return {"median": None, "q1": None, "q3": None}
    q1, med, q3 = np.percentile(v, [25, 50, 75])
    return {"median": float(med), "q1": float(q1), "q3": float(q3)}


def class_groups(label) -> dict:
    """{class name: (M,) bool}: the texture classes where any sample has a label, else {"all": ...};
    MIXED samples are in no class."""
    label = np.asarray(label)
    if (label >= 0).any():
        return {name: label == k for k, name in enumerate(CLASS_NAMES)}
    return {"all": label != MIXED}


def statistics_by_class(samples: FeatureSamples) -> dict:
    """{class: {statistic: quartiles, "count"}} of the samples' STATISTICS."""
    return {name: {**{s: quartiles(samples.stats[s][m]) for s in STATISTICS}, "count": int(m.sum())}
            for name, m in class_groups(samples.label).items()}


def mixed_count(samples: FeatureSamples) -> int:
    return int(np.count_nonzero(samples.label == MIXED))


def paper_cell(statistic: str) -> str:
    value = PAPER_MEDIANS[statistic]
    return "n/a" if value is None else f"{value[0]:g}–{value[1]:g}"


def markdown_table(table: dict) -> str:
    """The per-class table as a Markdown pipe table, each statistic's median [q1, q3] with the paper's
    value beside it (for trace, anisotropy and entropy)."""
    head = ["feature type", "matches"]
    for s in STATISTICS:
        head.append(TITLES[s])
        if s != "trace_ba":
            head.append("paper")
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name, row in table.items():
        cells = [name, str(row["count"])]
        for s in STATISTICS:
            q = row[s]
            cells.append("–" if q["median"] is None else f"{q['median']:.3g} [{q['q1']:.3g}, {q['q3']:.3g}]")
            if s != "trace_ba":
                cells.append(paper_cell(s))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def feature_statistics(sequences, config=None, frontend: str | None = None, pairs: int = 2) -> dict:
    """Cheap per-feature-type statistics over `sequences` (specs or Sequence objects; the labelled
    synthetic scenes of an experiment) for the report: {"table": statistics_by_class, "markdown",
    "samples": FeatureSamples (all sequences), "mixed": int, "sequences": names, "settings"}."""
    from momentba_plugin.io import load_sequence

    cfg = stats_config(config, frontend)
    seqs = [load_sequence(s) if isinstance(s, str) else s for s in sequences]
    samples = concat(collect_feature_samples(seq, cfg, pairs=pairs) for seq in seqs)
    table = statistics_by_class(samples)
    return {"table": table, "markdown": markdown_table(table), "samples": samples, "mixed": mixed_count(samples),
            "sequences": [s.name for s in seqs], "settings": samples.settings}
